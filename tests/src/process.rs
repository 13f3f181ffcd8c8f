//! `ratebench` commands run as processes of their own (the virtual bench in one, the service in
//! another, as on a real bench): their log lines as the test read them, and a guard that kills
//! a process left running when the test ends.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// A child process, killed (SIGKILL) and reaped when dropped.
#[derive(Debug)]
pub struct Kill(pub Child);

impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts `cmd` in `dir`, its stdout discarded and its stderr read by [`log_lines`]: the
/// process (killed when dropped) and its log lines (keep them while it runs, so its stderr
/// stays read).
///
/// # Panics
/// If the process cannot be started.
pub fn spawn_logged(cmd: &mut Command, dir: &Path) -> (Kill, LogLines) {
    let child = cmd
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {cmd:?}: {e}"));
    let mut kill = Kill(child);
    let log = log_lines(&mut kill.0);
    (kill, log)
}

/// Writes `name` in `dir`: a profile that ramps to `rate_deg_s` °/s at 20 °/s² and holds it.
///
/// # Panics
/// If the file cannot be written.
pub fn ramp_profile(dir: &Path, name: &str, rate_deg_s: f64) -> PathBuf {
    let path = dir.join(name);
    let text = format!(
        "unit = \"deg\"\n[[segment]]\nkind = \"ramp\"\nrate = {rate_deg_s:?}\naccel = 20.0\n"
    );
    std::fs::write(&path, text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    path
}

/// A process's log lines (its stderr, ANSI colours removed), each with the time it was read.
pub type LogLines = mpsc::Receiver<(Instant, String)>;

/// Reads `child`'s stderr (which must be piped) line by line on a thread of its own.
///
/// # Panics
/// If the child's stderr was not piped.
pub fn log_lines(child: &mut Child) -> LogLines {
    let (tx, rx) = mpsc::channel();
    let err = child.stderr.take().expect("stderr piped");
    std::thread::spawn(move || {
        for l in BufReader::new(err).lines() {
            let Ok(l) = l else { return };
            if tx.send((Instant::now(), strip_ansi(&l))).is_err() {
                return;
            }
        }
    });
    rx
}

/// `line` without its ANSI colour sequences (`ESC ... m`).
pub fn strip_ansi(line: &str) -> String {
    let mut plain = String::with_capacity(line.len());
    let mut esc = false;
    for c in line.chars() {
        match (esc, c) {
            (false, '\u{1b}') => esc = true,
            (true, 'm') => esc = false,
            (true, _) => {}
            (false, c) => plain.push(c),
        }
    }
    plain
}

/// The first line containing every one of `words` within `timeout`; `Err` with the lines
/// passed over (the last 20) when none came.
pub fn next_line_with(
    rx: &LogLines,
    words: &[&str],
    timeout: Duration,
) -> Result<(Instant, String), String> {
    let end = Instant::now() + timeout;
    let mut seen: Vec<String> = Vec::new();
    loop {
        let left = end.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok((t, l)) if words.iter().all(|w| l.contains(w)) => return Ok((t, l)),
            Ok((_, l)) => {
                if seen.len() == 20 {
                    seen.remove(0);
                }
                seen.push(l);
            }
            Err(_) => {
                return Err(format!(
                    "no log line with {words:?} within {timeout:?}; the last lines before:\n{}",
                    seen.join("\n")
                ));
            }
        }
    }
}

/// [`next_line_with`], panicking when no such line came.
///
/// # Panics
/// When no line with every one of `words` came within `timeout`.
pub fn wait_for(rx: &LogLines, words: &[&str], timeout: Duration) -> (Instant, String) {
    next_line_with(rx, words, timeout).unwrap_or_else(|e| panic!("{e}"))
}

/// `key=value` in a log line, as a number (`None` when absent or not a number).
pub fn field(line: &str, key: &str) -> Option<f64> {
    let pat = format!("{key}=");
    let at = line.find(&pat)? + pat.len();
    let v: String = line[at..]
        .chars()
        .take_while(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | 'e'))
        .collect();
    v.parse().ok()
}

/// Every line that arrives within `span` (for counting what a process logged last).
pub fn drain_for(rx: &LogLines, span: Duration) -> Vec<String> {
    let end = Instant::now() + span;
    let mut out = Vec::new();
    while let Ok((_, l)) = rx.recv_timeout(end.saturating_duration_since(Instant::now())) {
        out.push(l);
    }
    out
}
