//! Rate-test sequences started over SCPI (`SEQuence:RUN`, `SEQuence:STATus?`,
//! `SEQuence:ABORt`, `SEQuence:RESult?`): the seam between the SCPI server and whatever runs
//! a sequence.
//!
//! The service does not run sequences itself (the runner, the DUT's link and the analysis
//! live in the `ratebench` command, `ratebench sequence run`): the command that hosts the
//! service passes a [`SequenceJobs`] to [`crate::run_with`], and the SCPI sessions call it.
//! Without one, `SEQuence:RUN` is refused (-200).
//!
//! The paths a client names are resolved here, before the runner sees them
//! ([`resolve_paths`]): under `[service.scpi] sequence_root` when it is set, else as given and
//! only from a loopback client.

use std::path::{Component, Path, PathBuf};

/// What runs the sequences: one at a time. Its methods are called from the SCPI sessions'
/// blocking threads; `start` checks everything that can be checked before anything moves and
/// returns at once, the sequence then running on its own.
pub trait SequenceJobs: Send + Sync {
    /// Starts the sequence of the file `sequence`, its records and results written into
    /// `output` (both resolved by [`resolve_paths`]). Refused while one runs
    /// ([`JobErrorKind::Busy`]), and for a file that cannot be read, does not check, or asks
    /// beyond the service's limits: then nothing moves.
    fn start(&self, sequence: &Path, output: &Path) -> Result<(), JobError>;

    /// The current (or the last) sequence's state.
    fn status(&self) -> JobStatus;

    /// Ends the running sequence: the table is brought to rest under the acceleration limit
    /// and held (a controlled stop, as `STOP`), the records of the steps completed are
    /// written, and the state becomes [`JobState::Aborted`]. Refused when none runs.
    fn abort(&self) -> Result<(), JobError>;
}

/// The state of the sequence job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum JobState {
    /// No sequence was started since the service started.
    #[default]
    Idle,
    /// A sequence is running (waiting for the service to be ready, or on the table).
    Running,
    /// The last sequence finished and was analysed.
    Done,
    /// The last sequence did not finish (a quick stop, a stop, a replaced profile, a lost
    /// DUT, a failed analysis): [`JobStatus::reason`] says why.
    Failed,
    /// The last sequence was ended by [`SequenceJobs::abort`].
    Aborted,
}

impl JobState {
    /// The word `SEQuence:STATus?` answers.
    pub fn word(self) -> &'static str {
        match self {
            JobState::Idle => "IDLE",
            JobState::Running => "RUNNING",
            JobState::Done => "DONE",
            JobState::Failed => "FAILED",
            JobState::Aborted => "ABORTED",
        }
    }
}

/// The key figures of a finished sequence's `results.json`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JobResults {
    /// Fitted scale factor, the DUT's output unit per input unit.
    pub scale_factor: f64,
    /// Its standard uncertainty.
    pub scale_factor_u: f64,
    /// Fitted bias, the DUT's output unit.
    pub bias: f64,
    /// Its standard uncertainty.
    pub bias_u: f64,
    /// Largest |residual|, ppm of full-scale output.
    pub nonlinearity_ppm: f64,
    /// `(SF₊ − SF₋)/SF`, ppm (absent without steps of both signs).
    pub asymmetry_ppm: Option<f64>,
    /// Its standard uncertainty, ppm.
    pub asymmetry_u_ppm: Option<f64>,
}

/// What `SEQuence:STATus?` and its companions report.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JobStatus {
    /// The state.
    pub state: JobState,
    /// The step running (1-based over all runs), 0 before the first starts.
    pub step: usize,
    /// The steps over all runs.
    pub steps: usize,
    /// Time left, s (`None` when not running).
    pub left_s: Option<f64>,
    /// Why the last sequence failed or was aborted (empty otherwise).
    pub reason: String,
    /// Its output folder.
    pub output: Option<PathBuf>,
    /// Its results, once done.
    pub results: Option<JobResults>,
}

/// Why a job request was refused; [`JobErrorKind`] sets the SCPI error number.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobError {
    /// What kind of refusal.
    pub kind: JobErrorKind,
    /// What exactly: the file, the key, the value, the allowed range.
    pub message: String,
}

impl JobError {
    /// A refusal of `kind`.
    pub fn new(kind: JobErrorKind, message: impl Into<String>) -> Self {
        JobError {
            kind,
            message: message.into(),
        }
    }
}

impl std::fmt::Display for JobError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for JobError {}

/// The kinds of refusal, each with its SCPI error number (`docs/scpi.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobErrorKind {
    /// A sequence already runs (-213 "Init ignored").
    Busy,
    /// No sequence runs (-221 "Settings conflict", for `SEQuence:ABORt`).
    NotRunning,
    /// The sequence file does not exist or cannot be read (-256 "File name not found").
    NotFound,
    /// A path that is not allowed, or an output folder that is not empty (-257 "File name
    /// error").
    BadPath,
    /// The sequence file does not check: a bad key or value, named (-224 "Illegal parameter
    /// value").
    BadSequence,
    /// A rate or acceleration beyond the service's limits (-222 "Data out of range").
    Limits,
    /// Anything else: the DUT's port cannot be opened, ... (-200 "Execution error").
    Other,
}

/// The sequence file and the output folder a client named, as the runner gets them.
///
/// - With `root` (`[service.scpi] sequence_root`): both must be relative, without `..`, and
///   stay inside `root` once symbolic links are followed (the sequence file, and the nearest
///   existing ancestor of the output folder, are canonicalised and compared with the
///   canonical root).
/// - Without: taken as given, and only from a loopback client.
///
/// An empty path is refused either way. The error is `BadPath` (-257), naming the path and
/// the rule; a sequence file that does not exist is `NotFound` (-256).
pub fn resolve_paths(
    root: Option<&Path>,
    loopback: bool,
    sequence: &str,
    output: &str,
) -> Result<(PathBuf, PathBuf), JobError> {
    let bad = |m: String| JobError::new(JobErrorKind::BadPath, m);
    for (what, p) in [
        ("the sequence file", sequence),
        ("the output folder", output),
    ] {
        if p.trim().is_empty() {
            return Err(bad(format!("{what} is an empty path")));
        }
    }
    let Some(root) = root else {
        if !loopback {
            return Err(bad(
                "paths are taken from loopback clients only, unless [service.scpi] \
                 sequence_root is set (then relative to it)"
                    .into(),
            ));
        }
        let seq = PathBuf::from(sequence);
        if !seq.is_file() {
            return Err(JobError::new(
                JobErrorKind::NotFound,
                format!("the sequence file {sequence:?} is not a readable file"),
            ));
        }
        return Ok((seq, PathBuf::from(output)));
    };
    let croot = root.canonicalize().map_err(|e| {
        bad(format!(
            "service.scpi.sequence_root = {}: {e}",
            root.display()
        ))
    })?;
    let relative = |what: &str, p: &str| -> Result<PathBuf, JobError> {
        let path = Path::new(p);
        let ok = path
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
        if !ok {
            return Err(bad(format!(
                "{what} {p:?}: only a path relative to service.scpi.sequence_root, \
                 without `..`, is taken"
            )));
        }
        Ok(croot.join(path))
    };
    let outside = |what: &str, p: &str| {
        bad(format!(
            "{what} {p:?} leads out of service.scpi.sequence_root = {}",
            root.display()
        ))
    };
    let seq = relative("the sequence file", sequence)?;
    let cseq = seq.canonicalize().map_err(|e| {
        JobError::new(
            JobErrorKind::NotFound,
            format!("the sequence file {sequence:?} under the sequence root: {e}"),
        )
    })?;
    if !cseq.starts_with(&croot) {
        return Err(outside("the sequence file", sequence));
    }
    let out = relative("the output folder", output)?;
    // The output folder may not exist yet: its nearest existing ancestor must be inside.
    let mut existing = out.as_path();
    while !existing.exists() {
        match existing.parent() {
            Some(p) => existing = p,
            None => break,
        }
    }
    let within = existing.canonicalize().is_ok_and(|c| c.starts_with(&croot));
    if !within {
        return Err(outside("the output folder", output));
    }
    Ok((cseq, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_a_root_paths_are_taken_from_loopback_only() {
        let d = tempfile::tempdir().unwrap();
        let seq = d.path().join("seq.toml");
        std::fs::write(&seq, "").unwrap();
        let s = seq.to_str().unwrap();
        let out = d.path().join("out");
        let o = out.to_str().unwrap();
        assert_eq!(
            resolve_paths(None, true, s, o).unwrap(),
            (seq.clone(), out.clone())
        );
        let e = resolve_paths(None, false, s, o).unwrap_err();
        assert_eq!(e.kind, JobErrorKind::BadPath);
        assert!(e.message.contains("sequence_root"), "{e}");
        let e = resolve_paths(None, true, "/nonexistent/seq.toml", o).unwrap_err();
        assert_eq!(e.kind, JobErrorKind::NotFound);
        assert!(e.message.contains("/nonexistent/seq.toml"), "{e}");
        let e = resolve_paths(None, true, s, " ").unwrap_err();
        assert_eq!(e.kind, JobErrorKind::BadPath);
    }

    #[test]
    fn under_a_root_only_relative_paths_inside_it_are_taken() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("root");
        std::fs::create_dir_all(root.join("seqs")).unwrap();
        std::fs::write(root.join("seqs/a.toml"), "").unwrap();
        std::fs::write(d.path().join("secret.toml"), "").unwrap();
        std::os::unix::fs::symlink(d.path(), root.join("escape")).unwrap();
        let croot = root.canonicalize().unwrap();
        // From off loopback too.
        let (s, o) = resolve_paths(Some(&root), false, "seqs/a.toml", "runs/1").unwrap();
        assert_eq!(s, croot.join("seqs/a.toml"));
        assert_eq!(o, croot.join("runs/1"));
        for (seq, out, want) in [
            ("/etc/passwd", "runs/1", "relative"),
            ("../secret.toml", "runs/1", "relative"),
            ("seqs/a.toml", "/tmp/x", "relative"),
            ("seqs/a.toml", "runs/../../x", "relative"),
            ("escape/secret.toml", "runs/1", "leads out"),
            ("seqs/a.toml", "escape/out", "leads out"),
        ] {
            let e = resolve_paths(Some(&root), false, seq, out).unwrap_err();
            assert_eq!(e.kind, JobErrorKind::BadPath, "{seq} {out}: {e}");
            assert!(e.message.contains(want), "{seq} {out}: {e}");
        }
        let e = resolve_paths(Some(&root), true, "seqs/none.toml", "runs/1").unwrap_err();
        assert_eq!(e.kind, JobErrorKind::NotFound, "{e}");
    }
}
