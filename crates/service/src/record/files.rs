//! The recording's configuration: `bench.toml` made self-contained (the files it names copied
//! into `files/`), and read back for a replay.

use std::path::{Path, PathBuf};

use super::rec_err;
use crate::error::ServiceError;

/// The configuration keys that name files, as paths of tables: each is resolved against the
/// configuration's folder.
pub(crate) const FILE_KEYS: [&[&str]; 6] = [
    &["channels", "gyro", "calibration"],
    &["channels", "tangential", "calibration"],
    &["channels", "centripetal", "calibration"],
    &["channels", "encoder", "calibration"],
    &["channels", "encoder", "systematic_table"],
    &["service", "profile"],
];

/// The folder of a recording that holds the files its configuration names.
pub(crate) const FILES_DIR: &str = "files";

/// The value at `key` (a path of tables) in `t`.
fn lookup<'a>(t: &'a mut toml::Table, key: &[&str]) -> Option<&'a mut toml::Value> {
    let (first, rest) = key.split_first()?;
    let v = t.get_mut(*first)?;
    if rest.is_empty() {
        Some(v)
    } else {
        lookup(v.as_table_mut()?, rest)
    }
}

/// `config_text` with every file it names ([`FILE_KEYS`], resolved against `base`) copied into
/// `dir/files/` and named there, relative to `dir`: so the recording replays from its own
/// folder once the one it was recorded from is gone. A named file that cannot be read is an
/// error naming the key and the path (the recording would not replay).
pub(super) fn self_contained(
    config_text: &str,
    base: &Path,
    dir: &Path,
) -> Result<String, ServiceError> {
    let mut table: toml::Table = config_text
        .parse()
        .map_err(|e: toml::de::Error| rec_err(&dir.join("bench.toml"), e))?;
    // (name in files/, source) of the files copied so far.
    let mut copied: Vec<(String, PathBuf)> = Vec::new();
    for key in FILE_KEYS {
        let Some(value) = lookup(&mut table, key) else {
            continue;
        };
        let Some(name) = value.as_str() else {
            // Not a string: the config's own validation names it; leave it as it is.
            continue;
        };
        let src = base.join(name);
        let stored = match copied.iter().find(|(_, s)| *s == src) {
            Some((n, _)) => n.clone(),
            None => {
                let file_name = src
                    .file_name()
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "file".into());
                let mut n = file_name.clone();
                let mut i = 1;
                while copied.iter().any(|(c, _)| *c == n) {
                    i += 1;
                    n = format!("{i}-{file_name}");
                }
                let files = dir.join(FILES_DIR);
                std::fs::create_dir_all(&files).map_err(|e| rec_err(&files, e))?;
                std::fs::copy(&src, files.join(&n)).map_err(|e| {
                    rec_err(
                        &src,
                        format!(
                            "`{}` names this file, which the recording must hold: {e}",
                            key.join(".")
                        ),
                    )
                })?;
                copied.push((n.clone(), src));
                n
            }
        };
        *value = toml::Value::String(format!("{FILES_DIR}/{stored}"));
    }
    toml::to_string(&table).map_err(|e| rec_err(&dir.join("bench.toml"), e))
}

/// The settings of a recording: its `bench.toml`, and the folder its relative paths resolve
/// against: the recording's own for a self-contained recording (`self_contained = true` in
/// `meta.toml`: the files it names were copied into `files/`), else (an older recording) the
/// folder of the configuration it was recorded from (`meta.toml`'s `source`), or the
/// recording's own folder when that is gone.
pub fn recording_config(dir: &Path) -> Result<(String, PathBuf), ServiceError> {
    let bench = dir.join("bench.toml");
    let text = std::fs::read_to_string(&bench).map_err(|e| rec_err(&bench, e))?;
    let meta = dir.join("meta.toml");
    let meta = std::fs::read_to_string(&meta)
        .ok()
        .and_then(|m| m.parse::<toml::Table>().ok());
    let self_contained = meta
        .as_ref()
        .and_then(|t| t.get("self_contained"))
        .and_then(toml::Value::as_bool)
        .unwrap_or(false);
    if self_contained {
        return Ok((text, dir.to_path_buf()));
    }
    let source = meta
        .as_ref()
        .and_then(|t| t.get("source").and_then(|s| s.as_str()).map(PathBuf::from));
    let base = source
        .as_ref()
        .and_then(|s| s.parent())
        .filter(|p| p.is_dir())
        .map(Path::to_path_buf)
        .unwrap_or_else(|| dir.to_path_buf());
    Ok((text, base))
}
