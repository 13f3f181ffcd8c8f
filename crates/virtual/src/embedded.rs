//! The default virtual bench, embedded in the binary: `devices/virtual-bench.toml`, the bench
//! it names (`devices/bench.toml`), that bench's encoder table (`devices/encoder_sys.csv`) and
//! the service settings (`devices/virtual-service.toml`). An installed `ratebench` runs its
//! virtual bench from any folder with these; files are only needed to override them.
//!
//! The loaders of the bench read files (and resolve the bench's relative names against the
//! profile's folder), so [`Materialized`] writes the embedded files into a private temporary
//! folder that lives as long as the value, and the path-based entry points run on it.

use std::path::{Path, PathBuf};

use ratebench_devices::CanBusChoice;
use toml::Table;

use ratebench_service::ServiceError;

use crate::VirtualRun;

/// The name of the embedded virtual bench profile among [`FILES`].
pub const PROFILE: &str = "virtual-bench.toml";

/// The embedded files: (file name, contents).
pub const FILES: [(&str, &str); 4] = [
    (PROFILE, include_str!("../../../devices/virtual-bench.toml")),
    ("bench.toml", include_str!("../../../devices/bench.toml")),
    (
        "encoder_sys.csv",
        include_str!("../../../devices/encoder_sys.csv"),
    ),
    (
        "virtual-service.toml",
        include_str!("../../../devices/virtual-service.toml"),
    ),
];

fn io_err(what: String) -> impl FnOnce(std::io::Error) -> ServiceError {
    move |e| ServiceError::Bench {
        what: "embedded virtual bench",
        source: format!("{what}: {e}").into(),
    }
}

/// Writes the embedded files into `dir` (created if missing), for editing; refuses, before
/// writing anything, when any of them already exists there. Returns the paths written.
pub fn write_files(dir: &Path) -> Result<Vec<PathBuf>, ServiceError> {
    let existing: Vec<String> = FILES
        .iter()
        .map(|(name, _)| dir.join(name))
        .filter(|p| p.exists())
        .map(|p| p.display().to_string())
        .collect();
    if !existing.is_empty() {
        return Err(ServiceError::Bench {
            what: "embedded virtual bench",
            source: format!(
                "refusing to overwrite {} (move it away or choose another folder)",
                existing.join(", ")
            )
            .into(),
        });
    }
    std::fs::create_dir_all(dir).map_err(io_err(format!("creating {}", dir.display())))?;
    let mut written = Vec::new();
    for (name, text) in FILES {
        let p = dir.join(name);
        // create_new: a file that appeared since the check above is not overwritten either.
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&p)
            .map_err(io_err(format!("creating {}", p.display())))?;
        std::io::Write::write_all(&mut f, text.as_bytes())
            .map_err(io_err(format!("writing {}", p.display())))?;
        written.push(p);
    }
    Ok(written)
}

/// The folder `ratebench virtual-bench --service-config PATH` runs the embedded bench from:
/// `<PATH without its extension>-bench/` beside PATH (`/x/svc.toml`: `/x/svc-bench/`), so that
/// the files the written service configuration names (the encoder's `systematic_table`) stay
/// where it says after the bench has stopped.
pub fn beside(service_config: &Path) -> PathBuf {
    let stem = service_config
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "service".into());
    service_config.with_file_name(format!("{stem}-bench"))
}

/// Writes the embedded files into `dir` (created if missing), replacing earlier copies, and
/// returns the profile's path: the folder is the one [`beside`] names, which this command
/// owns (written again at every start, as the service configuration beside it is).
pub fn write_files_over(dir: &Path) -> Result<PathBuf, ServiceError> {
    std::fs::create_dir_all(dir).map_err(io_err(format!("creating {}", dir.display())))?;
    for (name, text) in FILES {
        let p = dir.join(name);
        std::fs::write(&p, text).map_err(io_err(format!("writing {}", p.display())))?;
    }
    Ok(dir.join(PROFILE))
}

/// The embedded files written into a private temporary folder, removed on drop.
#[derive(Debug)]
pub struct Materialized {
    dir: PathBuf,
}

impl Materialized {
    /// Writes the embedded files into a new folder under the system's temporary folder.
    pub fn new() -> Result<Self, ServiceError> {
        let base = std::env::temp_dir();
        let pid = std::process::id();
        let mut n = 0u32;
        loop {
            let dir = base.join(format!("ratebench-embedded-{pid}-{n}"));
            match std::fs::create_dir(&dir) {
                Ok(()) => {
                    let m = Materialized { dir };
                    for (name, text) in FILES {
                        let p = m.dir.join(name);
                        std::fs::write(&p, text)
                            .map_err(io_err(format!("writing {}", p.display())))?;
                    }
                    return Ok(m);
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
                Err(e) => return Err(io_err(format!("creating {}", dir.display()))(e)),
            }
        }
    }

    /// The embedded profile's path (valid while `self` lives).
    pub fn profile(&self) -> PathBuf {
        self.dir.join(PROFILE)
    }

    /// The folder holding the files.
    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

impl Drop for Materialized {
    fn drop(&mut self) {
        if let Err(e) = std::fs::remove_dir_all(&self.dir) {
            tracing::warn!("removing {}: {e}", self.dir.display());
        }
    }
}

/// [`crate::start_virtual`] on the embedded virtual bench: keep the returned
/// [`Materialized`] for as long as the run (a recording reads the bench's folder).
pub async fn start_embedded(
    service: Option<Table>,
    can: CanBusChoice,
) -> Result<(VirtualRun, Materialized), ServiceError> {
    let files = Materialized::new()?;
    let run = crate::start_virtual(&files.profile(), service, can).await?;
    Ok((run, files))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_files_are_the_devices_files() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../devices");
        for (name, text) in FILES {
            let on_disk = std::fs::read_to_string(root.join(name)).unwrap();
            assert_eq!(on_disk, text, "{name}");
        }
        assert_eq!(FILES[3].1, crate::DEFAULT_SERVICE);
    }

    #[test]
    fn write_files_refuses_to_overwrite() {
        let dir =
            std::env::temp_dir().join(format!("ratebench-embedded-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let written = write_files(&dir).unwrap();
        assert_eq!(written.len(), 4);
        std::fs::write(dir.join("bench.toml"), "edited").unwrap();
        let e = write_files(&dir).unwrap_err().to_string();
        assert!(e.contains("refusing to overwrite"), "{e}");
        assert_eq!(
            std::fs::read_to_string(dir.join("bench.toml")).unwrap(),
            "edited"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn write_files_over_replaces_and_beside_names_the_folder() {
        let tmp =
            std::env::temp_dir().join(format!("ratebench-embedded-over-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir(&tmp).unwrap();
        let svc = tmp.join("svc.toml");
        let dir = beside(&svc);
        assert_eq!(dir, tmp.join("svc-bench"));
        let profile = write_files_over(&dir).unwrap();
        std::fs::write(dir.join("encoder_sys.csv"), "stale").unwrap();
        assert_eq!(write_files_over(&dir).unwrap(), profile);
        assert_eq!(
            std::fs::read_to_string(dir.join("encoder_sys.csv")).unwrap(),
            FILES[2].1
        );
        let c = ratebench_devices::VirtualBenchConfig::load(&profile).unwrap();
        assert!(c.bench.file.ends_with("bench.toml"));
        std::fs::remove_dir_all(&tmp).unwrap();
    }

    #[test]
    fn materialized_loads_and_is_removed() {
        let m = Materialized::new().unwrap();
        let dir = m.dir().to_path_buf();
        let c = ratebench_devices::VirtualBenchConfig::load(&m.profile()).unwrap();
        assert!(c.bench.file.ends_with("bench.toml"));
        drop(m);
        assert!(!dir.exists());
    }
}
