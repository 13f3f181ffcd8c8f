//! Standard output for the commands: one locked handle, and a closed pipe (`ratebench allan … |
//! head`) taken as the reader having seen enough, not as a failure.
//!
//! Rust ignores SIGPIPE, so a write to a closed pipe returns `ErrorKind::BrokenPipe`; `println!`
//! and `eprintln!` would panic on it. The commands write their results through [`report`], and
//! their remarks to standard error through [`note!`].

use std::io::{self, Write};

/// A remark for the human at standard error (`eprintln!` that cannot panic): a closed or full
/// stderr loses the remark, never the command's result.
macro_rules! note {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr().lock(), $($arg)*);
    }};
}
pub(crate) use note;

/// Whether `e` (or an error it wraps) is a write to a closed pipe.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<io::Error>()
            .is_some_and(|io| io.kind() == io::ErrorKind::BrokenPipe)
    })
}

/// Runs `body` on `w`, then flushes it; a broken pipe on the way ends it cleanly (`Ok`), any
/// other error is returned.
pub fn report_to<W: Write>(
    w: &mut W,
    body: impl FnOnce(&mut W) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    match body(w).and_then(|()| w.flush().map_err(anyhow::Error::from)) {
        Err(e) if is_broken_pipe(&e) => Ok(()),
        r => r,
    }
}

/// [`report_to`] on the locked standard output.
pub fn report(
    body: impl FnOnce(&mut io::StdoutLock<'static>) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    report_to(&mut io::stdout().lock(), body)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Takes `room` bytes, then fails every write with `kind`.
    struct Closing {
        room: usize,
        kind: io::ErrorKind,
        got: Vec<u8>,
    }

    impl Write for Closing {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            if self.room == 0 {
                return Err(io::Error::from(self.kind));
            }
            let n = buf.len().min(self.room);
            self.room -= n;
            self.got.extend_from_slice(&buf[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn closing(room: usize, kind: io::ErrorKind) -> Closing {
        Closing {
            room,
            kind,
            got: vec![],
        }
    }

    #[test]
    fn a_closed_pipe_is_a_clean_end_and_stops_the_body() {
        let mut w = closing(6, io::ErrorKind::BrokenPipe);
        let mut after = false;
        report_to(&mut w, |w| {
            writeln!(w, "first")?;
            writeln!(w, "second")?;
            after = true;
            Ok(())
        })
        .unwrap();
        assert_eq!(w.got, b"first\n");
        assert!(!after, "the body went on writing after the pipe closed");
    }

    #[test]
    fn other_write_errors_are_returned() {
        let mut w = closing(0, io::ErrorKind::StorageFull);
        let e = report_to(&mut w, |w| Ok(writeln!(w, "x")?)).unwrap_err();
        assert!(!is_broken_pipe(&e));
        assert!(
            e.to_string().contains("storage full") || e.to_string().contains("space"),
            "{e}"
        );
    }

    #[test]
    fn errors_of_the_body_are_returned_even_with_context() {
        let e = report_to(&mut Vec::new(), |_| anyhow::bail!("bad input")).unwrap_err();
        assert_eq!(e.to_string(), "bad input");
        let wrapped = anyhow::Error::from(io::Error::from(io::ErrorKind::BrokenPipe))
            .context("writing the table");
        assert!(is_broken_pipe(&wrapped));
    }
}
