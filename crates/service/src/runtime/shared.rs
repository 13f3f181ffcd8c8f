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
use tokio::sync::watch;
use tokio::time::Instant;

use crate::metrics::Metrics;
use crate::record::Recorder;
use crate::safety::{ChannelState, QuickStopReason};
use crate::samples::SampleStore;

/// A request from the HTTP API to the control loop.
#[derive(Debug, Clone)]
pub(crate) enum ControlRequest {
    /// Run this profile (refused while stopping or while a quick stop is latched).
    Profile(Arc<ProfileDoc>),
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
    /// The drive is in fault: no profile until `POST /reset` has taken it out.
    #[error(
        "the drive is in fault{}: remove the cause, then POST /reset sends the fault reset",
        error_text(.0)
    )]
    DriveFault(Option<DriveError>),
    /// `POST /reset` sent the fault reset, and the drive stayed in fault.
    #[error(
        "the drive stays in fault after the fault reset ({:.1} s){}: its cause still holds \
         (remove it at the drive, then POST /reset again)",
        .waited_s,
        error_text(.error)
    )]
    FaultStays {
        /// How long the fault reset was sent, s.
        waited_s: f64,
        /// The drive's error.
        error: Option<DriveError>,
    },
}

/// The drive's error (see `drive_error.rs`): the code of its last EMCY with a non-zero code,
/// with its error register and manufacturer-specific bytes, or the code its 0x603F gave when
/// read on a fault (no register, no vendor bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct DriveError {
    pub(crate) code: u16,
    pub(crate) register: Option<u8>,
    pub(crate) vendor: Option<[u8; 5]>,
    /// Where it was read: `emcy` or `0x603F`.
    pub(crate) source: &'static str,
}

impl DriveError {
    /// The error an EMCY reports.
    pub(crate) fn of(e: &Emcy) -> DriveError {
        DriveError {
            code: e.error_code,
            register: Some(e.error_register),
            vendor: Some(e.vendor),
            source: "emcy",
        }
    }

    /// The error the drive's error code object 0x603F holds.
    pub(crate) fn of_error_code(code: u16) -> DriveError {
        DriveError {
            code,
            register: None,
            vendor: None,
            source: "0x603F",
        }
    }

    /// What `/status` shows of it.
    pub(crate) fn view(&self) -> DriveErrorView {
        DriveErrorView {
            code: format!("{:#06x}", self.code),
            description: ratebench_canopen::emcy::describe_error_code(self.code),
            register: self.register.map(|r| format!("{r:#04x}")),
            vendor: self
                .vendor
                .map(|v| v.iter().map(|b| format!("{b:02x}")).collect()),
            source: self.source,
        }
    }
}

impl std::fmt::Display for DriveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let v = self.view();
        write!(f, "error code {} ({})", v.code, v.description)?;
        match (v.register, v.vendor) {
            (Some(r), Some(b)) => write!(f, ", error register {r}, vendor bytes {b}"),
            _ => write!(f, ", read from 0x603F"),
        }
    }
}

/// The drive's last error in `/status`.
#[derive(Debug, Clone, Serialize)]
pub struct DriveErrorView {
    /// The CiA 301 emergency error code, hex (`0x2310`).
    pub code: String,
    /// What the code means (its CiA 301 class).
    pub description: &'static str,
    /// The error register (0x1001), hex (`null` when read from 0x603F).
    pub register: Option<String>,
    /// The manufacturer-specific bytes, hex (`null` when read from 0x603F).
    pub vendor: Option<String>,
    /// Where it was read: `emcy` (the drive's last EMCY) or `0x603F` (its error code object,
    /// read by SDO when the fault bit rose, with no EMCY of that code).
    pub source: &'static str,
}

fn error_text(e: &Option<DriveError>) -> String {
    e.map_or_else(
        || " (no EMCY received, 0x603F not read)".to_string(),
        |e| format!(": {e}"),
    )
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

/// Why [`Shared::submit`] got no `Ok`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum Unanswered {
    /// The control loop refused it (409).
    #[error("{0}")]
    Refused(Refusal),
    /// The control loop did not answer in time (503).
    #[error("the control loop did not answer within {} s", .0.as_secs_f64())]
    Timeout(std::time::Duration),
}

/// The control loop no longer takes requests: the service is stopping.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the service is stopping")]
pub(crate) struct Stopping;

/// A profile as the service serves it: the profile, its JSON (the body of `GET /profile`,
/// serialised once, when it is made, never by the control loop) and the JSON's SHA-256.
#[derive(Debug)]
pub(crate) struct ProfileDoc {
    /// The profile (validated: in rad).
    pub(crate) profile: Profile,
    /// Its JSON.
    pub(crate) json: axum::body::Bytes,
    /// SHA-256 of `json`, lower-case hex.
    pub(crate) sha256: Arc<str>,
}

impl ProfileDoc {
    /// Serialises and hashes `profile` (a few ms for a profile at the size limit: do it off
    /// the control loop).
    pub(crate) fn new(profile: Profile) -> ProfileDoc {
        use sha2::Digest as _;
        // A profile is numbers and names: serialising it cannot fail (a NaN would be `null`).
        let json = serde_json::to_vec(&profile).unwrap_or_else(|_| b"null".to_vec());
        let digest = sha2::Sha256::digest(&json);
        let sha256: String = digest.iter().map(|b| format!("{b:02x}")).collect();
        ProfileDoc {
            profile,
            json: json.into(),
            sha256: sha256.into(),
        }
    }

    /// A request to run this profile.
    pub(crate) fn request(profile: Profile) -> ControlRequest {
        ControlRequest::Profile(Arc::new(ProfileDoc::new(profile)))
    }
}

impl PartialEq for ProfileDoc {
    fn eq(&self, other: &Self) -> bool {
        self.sha256 == other.sha256
    }
}

/// The profile in `/status`: a summary of a few numbers, whatever the profile's size (the
/// profile itself is `GET /profile`).
#[derive(Debug, Clone, Serialize)]
pub struct ProfileSummary {
    /// Its segments.
    pub segments: usize,
    /// Whether it starts again after the last segment.
    pub repeat: bool,
    /// The size of its JSON (`GET /profile`), bytes.
    pub bytes: usize,
    /// SHA-256 of its JSON (`GET /profile`), hex.
    #[serde(serialize_with = "serialize_str")]
    pub sha256: Arc<str>,
    /// Index of the running segment, `None` once finished.
    pub segment: Option<usize>,
    /// The running segment's kind (`hold`, `constant`, `ramp`, `sinusoid`, `move-to`),
    /// `None` once finished.
    pub kind: Option<&'static str>,
    /// Time left in the running segment, s (`None`: it runs until the next profile, or the
    /// profile is finished).
    pub segment_time_left_s: Option<f64>,
}

fn serialize_str<S: serde::Serializer>(v: &Arc<str>, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(v)
}

impl ProfileSummary {
    /// `doc` before it started: its first segment running.
    pub(crate) fn of(doc: &ProfileDoc) -> ProfileSummary {
        ProfileSummary {
            segments: doc.profile.segments.len(),
            repeat: doc.profile.repeat,
            bytes: doc.json.len(),
            sha256: doc.sha256.clone(),
            segment: Some(0),
            kind: doc.profile.segments.first().map(segment_kind),
            segment_time_left_s: None,
        }
    }
}

/// The kind of a segment, as in the profile's JSON.
pub(crate) fn segment_kind(s: &ratebench_core::profile::Segment) -> &'static str {
    use ratebench_core::profile::Segment;
    match s {
        Segment::Hold { .. } => "hold",
        Segment::Constant { .. } => "constant",
        Segment::Ramp { .. } => "ramp",
        Segment::Sinusoid { .. } => "sinusoid",
        Segment::MoveTo { .. } => "move-to",
    }
}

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
    /// The control window's rate the controller acts on when no fresh rate is in force (cut at
    /// now, not certified; see `runtime::control_window`), rad/s; `None` otherwise.
    pub control_rate_rad_s: Option<f64>,
    /// What the controller acted on in the last cycle: `fresh`, `control_window`, `certified`
    /// (`rate_rad_s`) or `none` (the labels of `ratebench_control_cycles_by_source_total`).
    pub rate_source: &'static str,
    /// The controller's reference rate, rad/s.
    pub reference_rad_s: f64,
    /// The table's angle, rad: the encoder's reading unwrapped over turns (the frame of a
    /// move-to's angles), carried forward by the fused rate; `None` before the first cycle.
    pub angle_rad: Option<f64>,
    /// Per channel.
    pub channels: BTreeMap<&'static str, ChannelStatusView>,
    /// Drive state label.
    pub drive_state: &'static str,
    /// Commanded torque, N·m.
    pub torque_commanded_nm: f64,
    /// The profile being run, summarised (`GET /profile` gives the whole of it).
    pub profile: ProfileSummary,
    /// The latched quick stop, if any.
    pub quick_stop: Option<QuickStopReason>,
    /// The drive's last error (its last EMCY with a non-zero code), until the drive is out of
    /// fault and has sent the error reset (EMCY 0x0000).
    pub drive_error: Option<DriveErrorView>,
    /// The EMCYs of the device under test (no quick stop; see `runtime::can`).
    pub dut_emcy: super::can::EmcyTally,
    /// The EMCYs of nodes that are none of the bench's nor the DUT's (each a quick stop).
    pub unknown_node_emcy: super::can::EmcyTally,
    /// A fault reset is being sent (`POST /reset` with the drive in fault).
    pub fault_reset: bool,
    /// Waiting for every trigger to clear before enabling the drive.
    pub armed: bool,
    /// Shutting down.
    pub stopping: bool,
    /// The boot-up of the CANopen nodes (`[[service.can.node]]`): the drive is not enabled
    /// until `ready`.
    pub boot: super::boot::BootView,
    /// The serial links kept out by a failed start check (`verify`): link name → the error.
    pub link_errors: BTreeMap<String, String>,
    /// The virtual bench's truth at the end of the newest window (`run --virtual` only, else
    /// `null`): see [`crate::truth`].
    pub virtual_truth: Option<crate::truth::VirtualTruth>,
}

impl Status {
    /// The status before the first window and the first cycle: every channel missing.
    pub(crate) fn initial(profile: &ProfileDoc) -> Status {
        Status {
            rate_rad_s: None,
            uncertainty_rad_s: None,
            estimate_age_s: None,
            fresh_rate_rad_s: None,
            fresh_uncertainty_rad_s: None,
            control_rate_rad_s: None,
            rate_source: "none",
            reference_rad_s: 0.0,
            angle_rad: None,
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
            profile: ProfileSummary::of(profile),
            quick_stop: None,
            drive_error: None,
            dut_emcy: Default::default(),
            unknown_node_emcy: Default::default(),
            fault_reset: false,
            armed: false,
            stopping: false,
            boot: super::boot::BootView::initial(&[]),
            link_errors: BTreeMap::new(),
            virtual_truth: None,
        }
    }
}

/// The newest window with a fused rate, as the estimator published it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Published {
    pub(crate) t_start_us: u64,
    pub(crate) t_end_us: u64,
    /// When the window was cut, µs: its end plus `[service.estimator] window_lag_s` (the
    /// estimate's age for the safety checks counts from here).
    pub(crate) cut_us: u64,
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
    /// The drive's 0x603F as the boot-up task last read it (asked by
    /// [`Shared::read_error_code`]), until the control loop takes it.
    pub(crate) error_code: Option<u16>,
    pub(crate) status: Status,
    /// The profile at the start (the control loop publishes the later ones in [`Shared`]).
    pub(crate) profile: Arc<ProfileDoc>,
    /// The control window (`super::control_window`): wanted by the control loop, estimated
    /// by the estimator task.
    pub(crate) control_window: super::control_window::ControlWindow,
}

impl Live {
    pub(crate) fn new(heartbeat: HeartbeatConsumer, profile: Profile) -> Live {
        let profile = Arc::new(ProfileDoc::new(profile));
        Live {
            estimate: None,
            feedback: None,
            feedback_us: None,
            heartbeat,
            nmt: BTreeMap::new(),
            emcy: Vec::new(),
            error_code: None,
            status: Status::initial(&profile),
            profile,
            control_window: Default::default(),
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
    /// The latest certified windows, for `GET /estimates` (the estimator pushes each one).
    pub(crate) history: Mutex<super::history::History>,
    requests: Mutex<Option<std_mpsc::Sender<Envelope>>>,
    /// Set by the control loop when the drive's fault bit changed: the boot-up task then
    /// reads the drive's 0x603F into [`Live::error_code`].
    pub(crate) read_error_code: std::sync::atomic::AtomicBool,
    /// The status the control loop publishes each cycle, for `GET /status`: a reader holds
    /// the channel's lock for the copy of a pointer, and takes no lock the control loop or
    /// a link reader holds.
    view: watch::Sender<Arc<Status>>,
    /// The profile in force, for `GET /profile` (published by the control loop when it
    /// changes).
    profile: watch::Sender<Arc<ProfileDoc>>,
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
        let view = watch::Sender::new(Arc::new(live.status.clone()));
        let profile = watch::Sender::new(live.profile.clone());
        Shared {
            view,
            profile,
            epoch: Instant::now(),
            store: Mutex::new(store),
            live: Mutex::new(live),
            metrics,
            registry,
            recorder,
            history: Mutex::new(super::history::History::default()),
            requests: Mutex::new(Some(requests)),
            read_error_code: std::sync::atomic::AtomicBool::new(false),
        }
    }

    /// µs since the run's epoch, now.
    pub(crate) fn now_us(&self) -> u64 {
        self.us_since_epoch(Instant::now())
    }

    /// The host instant `t_us` µs after the run's epoch (for the virtual bench's truth).
    pub(crate) fn instant_at(&self, t_us: u64) -> std::time::Instant {
        (self.epoch + std::time::Duration::from_micros(t_us)).into_std()
    }

    /// µs since the run's epoch at `at` (0 before it).
    pub(crate) fn us_since_epoch(&self, at: Instant) -> u64 {
        at.saturating_duration_since(self.epoch).as_micros() as u64
    }

    /// The status last published, for `GET /status` (a pointer copied under the channel's
    /// lock, which the control loop holds only to swap the pointer).
    pub(crate) fn status(&self) -> Arc<Status> {
        self.view.borrow().clone()
    }

    /// Publishes `status` (the control loop, each cycle).
    pub(crate) fn publish_status(&self, status: Status) {
        // The one replaced is freed here, unless a reader still holds it.
        drop(self.view.send_replace(Arc::new(status)));
    }

    /// The profile in force, for `GET /profile`.
    pub(crate) fn profile(&self) -> Arc<ProfileDoc> {
        self.profile.borrow().clone()
    }

    /// Publishes the profile in force (the control loop, when it changes).
    pub(crate) fn publish_profile(&self, doc: Arc<ProfileDoc>) {
        drop(self.profile.send_replace(doc));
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

    /// Sends `r` to the control loop and waits up to `timeout` for its answer: the one path
    /// by which the HTTP API (and any other front end) changes the motion.
    pub(crate) async fn submit(
        &self,
        r: ControlRequest,
        timeout: std::time::Duration,
    ) -> Result<(), Unanswered> {
        let answer = self
            .request(r)
            .map_err(|Stopping| Unanswered::Refused(Refusal::Stopping))?;
        match tokio::time::timeout(timeout, answer).await {
            Ok(Ok(Ok(()))) => Ok(()),
            Ok(Ok(Err(refused))) => Err(Unanswered::Refused(refused)),
            // The control loop ended without taking it.
            Ok(Err(_)) => Err(Unanswered::Refused(Refusal::Stopping)),
            Err(_) => Err(Unanswered::Timeout(timeout)),
        }
    }

    /// Refuses every later request (the control loop has ended).
    pub(crate) fn close_requests(&self) {
        *lock(&self.requests) = None;
    }
}
