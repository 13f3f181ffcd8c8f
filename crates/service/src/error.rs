//! The service's error type.

use ratebench_core::ConfigError;

/// What stopped the service from starting, or ended it with an error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServiceError {
    /// The configuration is not valid (names the key, the value and what is allowed).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The listen address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Listen {
        /// The address.
        addr: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A link could not be opened at start.
    #[error(transparent)]
    Link(#[from] ratebench_link::LinkError),
    /// A metric could not be registered (e.g. twice in one registry).
    #[error("metrics: {0}")]
    Metrics(#[from] prometheus::Error),
    /// The recording folder could not be written, or a recording could not be read.
    #[error("recording {path}: {source}")]
    Record {
        /// The file.
        path: String,
        /// What went wrong.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A CANopen value could not be encoded (a configuration that the drive cannot take).
    #[error("CANopen: {0}")]
    CanOpen(#[from] ratebench_canopen::Error),
    /// What the service runs on (the virtual bench, in `ratebench-virtual`) could not be set
    /// up.
    #[error("{what}: {source}")]
    Bench {
        /// What could not be set up.
        what: &'static str,
        /// Why.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The links given do not match the configuration.
    #[error("{0}")]
    Links(String),
    /// The control loop could not run.
    #[error("control loop: {0}")]
    Control(#[from] ControlError),
    /// A task of the service ended abnormally (it panicked or was cancelled).
    #[error("{task}: {source}")]
    Join {
        /// Which task.
        task: &'static str,
        /// How it ended.
        source: tokio::task::JoinError,
    },
}

/// Why the control loop could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ControlError {
    /// The control thread's timer slack could not be set.
    #[error("cannot set the control thread's timer slack: {0}")]
    TimerSlack(#[source] std::io::Error),
    /// `service.control.realtime_priority` is not a priority the platform takes.
    #[error("realtime_priority {priority}: {message}")]
    PriorityValue {
        /// The priority.
        priority: u8,
        /// Why it is not one.
        message: String,
    },
    /// The control thread may not run in `SCHED_FIFO` at the priority.
    #[error(
        "cannot run the control thread in SCHED_FIFO at priority {priority} ({source:?}): it needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at least {priority}; set service.control.realtime_priority = 0 for ordinary scheduling"
    )]
    Priority {
        /// The priority.
        priority: u8,
        /// The platform's refusal.
        source: thread_priority::Error,
    },
    /// The control thread could not be started.
    #[error("cannot start the control thread: {0}")]
    Spawn(#[source] std::io::Error),
    /// The control thread ended without a report (it panicked).
    #[error("the control thread ended without a report")]
    Ended,
}
