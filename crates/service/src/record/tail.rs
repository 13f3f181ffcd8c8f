//! A recorded file read up to its last newline: a run killed mid-write can leave a torn last
//! line (a partial write, without its newline), which replay drops with a note.

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use super::rec_err;
use crate::error::ServiceError;

/// A file's whole lines.
pub(super) struct Complete {
    /// The file up to and including its last newline.
    pub reader: BufReader<std::io::Take<File>>,
    /// Bytes after the last newline (a torn last line), 0 when the file ends with one.
    pub torn_bytes: u64,
}

/// Opens `path` for reading its whole lines.
pub(super) fn open_complete(path: &Path) -> Result<Complete, ServiceError> {
    let err = |e: std::io::Error| rec_err(path, e);
    let mut file = File::open(path).map_err(err)?;
    let len = file.metadata().map_err(err)?.len();
    let complete = complete_len(&mut file, len).map_err(err)?;
    file.seek(SeekFrom::Start(0)).map_err(err)?;
    Ok(Complete {
        reader: BufReader::new(file.take(complete)),
        torn_bytes: len - complete,
    })
}

/// The length of `file` (of `len` bytes) up to and including its last `\n`: it scans back
/// from the end in blocks.
fn complete_len(file: &mut File, len: u64) -> std::io::Result<u64> {
    const BLOCK: u64 = 4096;
    let mut end = len;
    let mut buf = vec![0u8; BLOCK as usize];
    while end > 0 {
        let start = end.saturating_sub(BLOCK);
        let n = (end - start) as usize;
        file.seek(SeekFrom::Start(start))?;
        let chunk = &mut buf[..n];
        file.read_exact(chunk)?;
        if let Some(i) = chunk.iter().rposition(|&b| b == b'\n') {
            return Ok(start + i as u64 + 1);
        }
        end = start;
    }
    Ok(0)
}

/// The note for a torn last line: the file (its name in the recording) and the line.
pub(super) fn torn_note(path: &Path, line: u64, bytes: u64) -> String {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    format!("{name} line {line}: torn last line ({bytes} bytes without a newline) dropped")
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::BufRead;

    fn lines_of(text: &[u8]) -> (Vec<String>, u64) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f");
        std::fs::write(&p, text).unwrap();
        let c = open_complete(&p).unwrap();
        let lines = c.reader.lines().map(|l| l.unwrap()).collect();
        (lines, c.torn_bytes)
    }

    #[test]
    fn a_torn_last_line_is_cut_off_and_measured() {
        assert_eq!(lines_of(b""), (vec![], 0));
        assert_eq!(lines_of(b"a\nb\n"), (vec!["a".into(), "b".into()], 0));
        assert_eq!(lines_of(b"a\nb\n12 ab"), (vec!["a".into(), "b".into()], 5));
        assert_eq!(lines_of(b"no newline"), (vec![], 10));
        // A long torn line spans several of the backward scan's blocks.
        let mut long = b"first\n".to_vec();
        long.extend(std::iter::repeat_n(b'x', 10_000));
        assert_eq!(lines_of(&long), (vec!["first".into()], 10_000));
        let mut exact = vec![b'y'; 4095];
        exact.push(b'\n');
        exact.extend_from_slice(b"z");
        let (l, t) = lines_of(&exact);
        assert_eq!((l.len(), l[0].len(), t), (1, 4095, 1));
    }

    #[test]
    fn the_note_names_the_file_and_the_line() {
        let n = torn_note(Path::new("/x/rec/serial-kvh.cap"), 12, 7);
        assert_eq!(
            n,
            "serial-kvh.cap line 12: torn last line (7 bytes without a newline) dropped"
        );
    }
}
