//! The state the tasks share: the sample store the links fill and the estimator reads, the
//! live state the control loop reads and the HTTP API shows, the recorder, and the queue of
//! requests from the HTTP API to the control loop.

use std::collections::BTreeMap;
use std::sync::mpsc as std_mpsc;
use std::sync::{Arc, Mutex, MutexGuard};

use prometheus::Registry;
use ratebench_canopen::cia402::DriveFeedback;
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::heartbeat::HeartbeatConsumer;
use ratebench_canopen::nmt::NmtState;
use ratebench_core::Channel;
use ratebench_core::profile::Profile;
use ratebench_estimator::Fused;
use serde::Serialize;
use tokio::time::Instant;

use crate::metrics::Metrics;
use crate::record::Recorder;
use crate::safety::{ChannelState, QuickStopReason};
use crate::samples::SampleStore;

/// A request from the HTTP API to the control loop.
#[derive(Debug, Clone)]
pub(crate) enum ControlRequest {
    /// Run this profile (refused while stopping or while a quick stop is latched).
    Profile(Box<Profile>),
    /// Ramp to rest (`quick`: latch an operator's quick stop).
    Stop { quick: bool },
    /// The operator clears a latched quick stop (refused while a trigger holds or the table
    /// is not at rest).
    Reset,
}

/// Why the control loop refused a request (answered 409 Conflict).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum Refusal {
    /// Shutdown (SIGTERM, SIGINT) is under way: nothing may start motion until it ends.
    #[error("the service is stopping (shutdown requested): no motion can start")]
    Stopping,
    /// A quick stop is latched: only `POST /reset` may clear it.
    #[error(
        "a quick stop ({}) is latched: POST /reset clears it once the table is at rest and no trigger holds",
        .0.label()
    )]
    Latched(QuickStopReason),
    /// `POST /reset` while the latch may not clear.
    #[error("the quick stop ({}) stays: {}", .latched.label(), holding_text(.holding, *.rate_rad_s))]
    Holding {
        /// The latched reason.
        latched: QuickStopReason,
        /// The triggers that hold now.
        holding: Vec<QuickStopReason>,
        /// The fused rate, when the table is not at rest.
        rate_rad_s: Option<f64>,
    },
}

fn holding_text(holding: &[QuickStopReason], rate: Option<f64>) -> String {
    let mut parts = Vec::new();
    if !holding.is_empty() {
        let names: Vec<&str> = holding.iter().map(|r| r.label()).collect();
        parts.push(format!("triggers still hold: {}", names.join(", ")));
    }
    if let Some(r) = rate {
        parts.push(format!("the table is not at rest ({r:.4} rad/s)"));
    }
    if parts.is_empty() {
        parts.push("the table is not at rest (no rate known)".into());
    }
    parts.join("; ")
}

/// The control loop's answer to a request.
pub(crate) type Answer = Result<(), Refusal>;

/// A request and where to send its answer.
pub(crate) struct Envelope {
    pub(crate) request: ControlRequest,
    pub(crate) reply: Option<tokio::sync::oneshot::Sender<Answer>>,
}

/// The control loop no longer takes requests: the service is stopping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the service is stopping")]
pub(crate) struct Stopping;

/// One channel in `/status`.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelStatusView {
    /// ok (used in the fusion), stale, rejected or missing.
    pub state: ChannelState,
    /// Why a channel that is not ok is not used (`null` when ok).
    pub reason: Option<String>,
    /// Latest estimate, rad/s.
    pub rate_rad_s: Option<f64>,
    /// Its uncertainty, rad/s.
    pub uncertainty_rad_s: Option<f64>,
    /// Its weight in the fusion, 0–1.
    pub weight: f64,
}

/// The body of `GET /status`.
#[derive(Debug, Clone, Serialize)]
pub struct Status {
    /// The fused rate in force (the last window that had one), rad/s.
    pub rate_rad_s: Option<f64>,
    /// Its uncertainty, rad/s.
    pub uncertainty_rad_s: Option<f64>,
    /// Its age (from the end of its window), s.
    pub estimate_age_s: Option<f64>,
    /// The fresh rate the controller acts on (the gyro's per-sample filter, not certified),
    /// rad/s; `None` when there is none in force (the controller then acts on `rate_rad_s`).
    pub fresh_rate_rad_s: Option<f64>,
    /// Its standard uncertainty, rad/s.
    pub fresh_uncertainty_rad_s: Option<f64>,
    /// The controller's reference rate, rad/s.
    pub reference_rad_s: f64,
    /// Per channel.
    pub channels: BTreeMap<&'static str, ChannelStatusView>,
    /// Drive state label.
    pub drive_state: &'static str,
    /// Commanded torque, N·m.
    pub torque_commanded_nm: f64,
    /// The profile being run: shared, so that a copy of the status (taken under the live
    /// state's lock, which the control loop also takes) copies a pointer, not the profile.
    #[serde(serialize_with = "serialize_profile")]
    pub profile: Arc<Profile>,
    /// Index of the running segment, `None` once finished.
    pub profile_segment: Option<usize>,
    /// The latched quick stop, if any.
    pub quick_stop: Option<QuickStopReason>,
    /// Waiting for every trigger to clear before enabling the drive.
    pub armed: bool,
    /// Shutting down.
    pub stopping: bool,
    /// The boot-up of the CANopen nodes (`[[service.can.node]]`): the drive is not enabled
    /// until `ready`.
    pub boot: super::boot::BootView,
    /// The serial links kept out by a failed start check (`verify`): link name → the error.
    pub link_errors: BTreeMap<String, String>,
}

fn serialize_profile<S: serde::Serializer>(p: &Arc<Profile>, s: S) -> Result<S::Ok, S::Error> {
    p.as_ref().serialize(s)
}

impl Status {
    /// The status before the first window and the first cycle: every channel missing.
    pub(crate) fn initial(profile: Profile) -> Status {
        Status {
            rate_rad_s: None,
            uncertainty_rad_s: None,
            estimate_age_s: None,
            fresh_rate_rad_s: None,
            fresh_uncertainty_rad_s: None,
            reference_rad_s: 0.0,
            channels: Channel::ALL
                .into_iter()
                .map(|c| {
                    (
                        c.name(),
                        ChannelStatusView {
                            state: ChannelState::Missing,
                            reason: Some("no sample yet".into()),
                            rate_rad_s: None,
                            uncertainty_rad_s: None,
                            weight: 0.0,
                        },
                    )
                })
                .collect(),
            drive_state: "unknown",
            torque_commanded_nm: 0.0,
            profile: Arc::new(profile),
            profile_segment: Some(0),
            quick_stop: None,
            armed: false,
            stopping: false,
            boot: super::boot::BootView::initial(&[]),
            link_errors: BTreeMap::new(),
        }
    }
}

/// The newest window with a fused rate, as the estimator published it.
pub(crate) struct Published {
    pub(crate) t_start_us: u64,
    pub(crate) t_end_us: u64,
    /// The newest receipt in the window, µs (for the frame-to-command latency).
    pub(crate) newest_frame_us: Option<u64>,
    pub(crate) fused: Option<Fused>,
    /// Counts the windows published, so the control loop sees a new one.
    pub(crate) seq: u64,
}

/// What the link readers and the estimator learn, for the control loop and `/status`.
pub(crate) struct Live {
    pub(crate) estimate: Option<Published>,
    pub(crate) feedback: Option<DriveFeedback>,
    /// When the drive's last TPDO came, µs since the epoch.
    pub(crate) feedback_us: Option<u64>,
    pub(crate) heartbeat: HeartbeatConsumer,
    /// NMT state of each node on the bus that sent a heartbeat (drive, encoder, accelerometer).
    pub(crate) nmt: BTreeMap<u8, NmtState>,
    /// EMCYs received since the control loop last took them.
    pub(crate) emcy: Vec<Emcy>,
    pub(crate) status: Status,
}

impl Live {
    pub(crate) fn new(heartbeat: HeartbeatConsumer, profile: Profile) -> Live {
        Live {
            estimate: None,
            feedback: None,
            feedback_us: None,
            heartbeat,
            nmt: BTreeMap::new(),
            emcy: Vec::new(),
            status: Status::initial(profile),
        }
    }
}

/// State shared by the tasks.
pub(crate) struct Shared {
    epoch: Instant,
    pub(crate) store: Mutex<SampleStore>,
    pub(crate) live: Mutex<Live>,
    pub(crate) metrics: Metrics,
    pub(crate) registry: Registry,
    pub(crate) recorder: Option<Recorder>,
    requests: Mutex<Option<std_mpsc::Sender<Envelope>>>,
}

/// Locks `m`, also when a task panicked while holding it: a panicking task must not take the
/// safety logic down with it.
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Shared {
    pub(crate) fn new(
        store: SampleStore,
        live: Live,
        metrics: Metrics,
        registry: Registry,
        recorder: Option<Recorder>,
        requests: std_mpsc::Sender<Envelope>,
    ) -> Shared {
        Shared {
            epoch: Instant::now(),
            store: Mutex::new(store),
            live: Mutex::new(live),
            metrics,
            registry,
            recorder,
            requests: Mutex::new(Some(requests)),
        }
    }

    /// µs since the run's epoch, now.
    pub(crate) fn now_us(&self) -> u64 {
        self.us_since_epoch(Instant::now())
    }

    /// µs since the run's epoch at `at` (0 before it).
    pub(crate) fn us_since_epoch(&self, at: Instant) -> u64 {
        at.saturating_duration_since(self.epoch).as_micros() as u64
    }

    /// A copy of the status, for `GET /status`: a few hundred bytes copied under the lock
    /// (the profile is behind an `Arc`); serialising happens after it is released.
    pub(crate) fn status(&self) -> Status {
        lock(&self.live).status.clone()
    }

    /// Queues `r` for the control loop, which answers it in its next cycle; refused once it
    /// has stopped taking requests.
    pub(crate) fn request(
        &self,
        r: ControlRequest,
    ) -> Result<tokio::sync::oneshot::Receiver<Answer>, Stopping> {
        let (reply, answer) = tokio::sync::oneshot::channel();
        let env = Envelope {
            request: r,
            reply: Some(reply),
        };
        match &*lock(&self.requests) {
            Some(tx) => tx.send(env).map_err(|_| Stopping)?,
            None => return Err(Stopping),
        }
        Ok(answer)
    }

    /// Refuses every later request (the control loop has ended).
    pub(crate) fn close_requests(&self) {
        *lock(&self.requests) = None;
    }
}
