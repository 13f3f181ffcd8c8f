//! `ratebench sequence run --config bench.toml --sequence seq.toml --output DIR` (or
//! `--virtual`): the steps of a sequence run on the table by the service, the DUT and the
//! table's fused rate recorded on one time base, then the analysis.
//!
//! 1. Before anything starts: the sequence file is checked (a bad key or value is refused,
//!    naming it), its rates and acceleration against the service's limits, the output folder
//!    (refused when not empty, unless `--force`), and the DUT's link is opened.
//! 2. The service starts in this process (every safety rule of `ratebench run` in force) with
//!    its API on a loopback port chosen by the OS, holding the table at rest. Once it is armed
//!    (every safety check clear, the drive enabled) and the DUT's lines arrive, the sequence's
//!    profile ([`Sequence::to_profile`]) is posted to `POST /profile`, the path every client
//!    takes: the service checks it against its limits as any other.
//! 3. While it runs: the DUT's lines are read and stamped, `GET /status` is polled every
//!    [`POLL`] for a quick stop, a stop, a replaced profile or the end, and `GET /estimates`
//!    as often for every fused window since the last (rate, u, window; a window the service
//!    dropped before it was read is counted in `run.json`, and the analysis sees the gap);
//!    "step k of n, time left" goes to stderr.
//! 4. Then the service stops (ramp to rest, drive disabled), the records are written
//!    (`sequence.toml`, `steps.csv`, `dut.csv`, `reference.csv`, `run.json`) and analysed
//!    (`results.json`, `report.md`, the plots). A run that did not finish writes the steps it
//!    completed, flags `run.json` with `"complete": false` and the reason, and fails.
//!
//! Steps 1 and 3 and the records are [`run_sequence`] and its helpers, which the sequences
//! started over SCPI (`SEQuence:RUN` in `ratebench run`, [`super::job`]) run too, against
//! the service already running: one code path for both.
//!
//! The time base: seconds since this command's epoch, on the host's monotonic clock. A DUT line
//! `t,rate` is placed through its own time stamp, mapped to host time by the offset-and-drift
//! estimator of the service ([`ratebench_service::clock::DeviceClock`]); a line `rate` by its
//! receipt. A fused window's start and end are on the service's clock: they are placed through
//! the offset of that clock on this one, from the `GET /estimates` answer with the shortest
//! round trip (its `now_us` taken at the middle of the exchange). The profile
//! starts between the sending of `POST /profile` and its answer (the control loop takes it in
//! its next cycle); the dwells are placed from the sending, so they can only start early (into
//! the settle time), never late (into the next ramp).

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, bail};
use ratebench_core::profile::Profile;
use ratebench_devices::{CanBusChoice, DutConfig, VirtualDut};
use ratebench_sequence::config::AsciiColumns;
use ratebench_sequence::{Sequence, StepTiming};
use ratebench_service::config::{ControlConfig, Settings};
use ratebench_service::links::Links;
use ratebench_service::prometheus::Registry;
use ratebench_service::{JobError, JobErrorKind, RunOptions, RunReport, ServiceError};
use tokio::time::Instant;

use super::client::{Api, Posted, Shows};
pub(super) use super::dut::open_dut_port;
use super::dut::{DutInput, DutLog, DutPort, VirtualDevice};
use super::reference::{Reference, ReferenceStats, Window, gaps};

/// How often `GET /status` is polled.
pub const POLL: Duration = Duration::from_millis(50);
/// How long the service may take to arm (boot-up, first estimates, drive enabled).
const READY_TIMEOUT: Duration = Duration::from_secs(60);
/// The most start-up quick stops `--reset-start-quick-stops` clears.
const MAX_START_RESETS: u32 = 3;
/// How long the service must stay armed, without a quick stop, before the profile is posted.
const READY_STEADY: Duration = Duration::from_secs(2);
/// How long after its expected end a sequence may still be running before it is abandoned.
const OVERRUN: Duration = Duration::from_secs(60);
/// The files a run writes (removed first with `--force`).
const OUTPUTS: [&str; 10] = [
    "sequence.toml",
    "steps.csv",
    "dut.csv",
    "reference.csv",
    "run.json",
    "results.json",
    "report.md",
    "output_vs_rate.png",
    "residuals_ppm.png",
    "dut_allan.png",
];

/// Flags of `ratebench sequence run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Bench configuration (TOML) with its `[service]` section (with `--virtual`: only the
    /// `[service]` settings are taken).
    #[arg(long, required_unless_present = "virtual_bench")]
    pub config: Option<PathBuf>,
    /// The sequence file (TOML, `docs/sequence.md`).
    #[arg(long)]
    pub sequence: PathBuf,
    /// Folder for the records and the results (must be empty or absent, unless `--force`).
    #[arg(long)]
    pub output: PathBuf,
    /// Run on the virtual bench in this process, with a virtual DUT in place of the
    /// sequence's DUT link (its path is replaced by the virtual DUT's pty).
    #[arg(long = "virtual")]
    pub virtual_bench: bool,
    /// The virtual bench's profile (with `--virtual`; default: the embedded one).
    #[arg(long)]
    pub virtual_config: Option<PathBuf>,
    /// The virtual DUT's true parameters (TOML, with `--virtual`; default: SF 1.0005, 50 ppm
    /// asymmetry, 0.02 °/s bias, 0.02 °/s white noise at 100 Hz, 0.002 °/s bias instability
    /// over 1 s).
    #[arg(long)]
    pub virtual_dut: Option<PathBuf>,
    /// Clear a quick stop that latches before the sequence starts (the table held at rest):
    /// `POST /reset`, which the service grants only at rest with no trigger holding; at most
    /// 3 times. A quick stop once the sequence runs always ends it.
    #[arg(long)]
    pub reset_start_quick_stops: bool,
    /// Write into a folder that is not empty (the run's own files in it are replaced).
    #[arg(long)]
    pub force: bool,
}

/// One time base: seconds since the command's epoch.
#[derive(Debug, Clone, Copy)]
pub(super) struct Clock {
    epoch: Instant,
}

impl Clock {
    /// A time base starting now.
    pub(super) fn now() -> Self {
        Clock {
            epoch: Instant::now(),
        }
    }
    pub(super) fn s(&self) -> f64 {
        self.epoch.elapsed().as_secs_f64()
    }
    /// Microseconds since the epoch.
    pub(super) fn us(&self) -> u64 {
        self.epoch.elapsed().as_micros() as u64
    }
    /// Microseconds from the epoch to the host instant `at` (0 before it).
    pub(super) fn us_at(&self, at: std::time::Instant) -> u64 {
        Instant::from_std(at)
            .saturating_duration_since(self.epoch)
            .as_micros() as u64
    }
}

/// How the run went.
#[derive(Debug, Default)]
pub(super) struct Outcome {
    /// When `POST /profile` was sent and answered, s.
    start: Option<(f64, f64)>,
    /// When the run ended (finished or abandoned), s.
    end_s: f64,
    /// Why it did not finish.
    pub error: Option<String>,
    /// It was ended by its caller (`SEQuence:ABORt`), not by what happened on the table.
    pub aborted: bool,
    windows: Vec<Window>,
    /// What reading the windows met: those missed, the clock offset's round trip, failures.
    reference: ReferenceStats,
}

/// Where a running sequence is, for "step k of n, time left" (and `SEQuence:STATus?`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Progress {
    /// The step running, 1-based over all runs; 0 before the profile starts.
    pub step: usize,
    /// The steps over all runs.
    pub steps: usize,
    /// Time left, s.
    pub left_s: f64,
}

/// Why the caller ends a run early.
#[derive(Debug, Clone)]
pub(super) struct Interrupt {
    /// The reason recorded (`run.json`'s `error`).
    pub reason: String,
    /// Bring the table to rest (`POST /stop`): the service keeps running after the sequence.
    pub stop_table: bool,
}

/// A sequence file read and checked, and its DUT's link.
#[derive(Debug, Clone)]
pub(super) struct Checked {
    /// The file's text (copied into the records).
    pub text: String,
    /// The sequence.
    pub seq: Sequence,
    /// The file's name as given, for errors.
    pub file: String,
    /// The DUT's link.
    pub link: DutPort,
}

/// Reads and checks the sequence file `path`: a file that cannot be read is
/// [`JobErrorKind::NotFound`]; a bad key or value, or a DUT link this runner does not open,
/// [`JobErrorKind::BadSequence`], naming the key.
pub(super) fn load_sequence(path: &Path) -> Result<Checked, JobError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        JobError::new(
            JobErrorKind::NotFound,
            format!("reading {}: {e}", path.display()),
        )
    })?;
    let file = path.display().to_string();
    let seq = Sequence::from_toml(&text, &file)
        .map_err(|e| JobError::new(JobErrorKind::BadSequence, e.to_string()))?;
    let link = DutPort::from_link(&seq.dut.link, &file)?;
    Ok(Checked {
        text,
        seq,
        file,
        link,
    })
}

/// Runs the command.
pub fn run(args: RunArgs) -> anyhow::Result<()> {
    let checked = load_sequence(&args.sequence)?;
    let dut = match (&args.virtual_dut, args.virtual_bench) {
        (Some(_), false) => bail!("--virtual-dut needs --virtual"),
        (Some(p), true) => {
            let t =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            Some(DutConfig::from_toml(&t, &p.display().to_string())?)
        }
        // The default virtual DUT writes what the sequence's link reads.
        (None, true) => Some(DutConfig {
            format: checked.link.virtual_format(),
            columns: match &checked.link {
                DutPort::Ascii {
                    columns: AsciiColumns::Rate,
                    ..
                } => ratebench_devices::DutColumns::Rate,
                _ => ratebench_devices::DutColumns::TimeRate,
            },
            ..DutConfig::default()
        }),
        (None, false) => None,
    };
    if let Some(d) = &dut {
        checked.link.check_virtual(&checked.file, d)?;
    }
    prepare_output(&args.output, args.force)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let outcome = runtime.block_on(run_on_bench(&args, &checked, dut))?;
    let (outcome, dut_log, dut_cfg) = outcome;
    write_records(
        &args.output,
        &checked.text,
        &checked.seq,
        &outcome,
        &dut_log,
        dut_cfg.as_ref(),
    )?;
    if let Some(e) = outcome.error {
        bail!(
            "the sequence did not finish: {e}; the steps completed before are in {} \
             (run.json: \"complete\": false)",
            args.output.display()
        );
    }
    super::analyse_dir(&args.output, &args.output)
}

/// Analyses the records in `dir` into `dir` (`results.json`, `report.md`, the plots).
pub(super) fn analyse_records(dir: &Path) -> anyhow::Result<ratebench_sequence::Results> {
    let (seq, records) = super::load_records(dir)?;
    let results = ratebench_sequence::analyse(&seq, &records)
        .with_context(|| format!("analysing {}", dir.display()))?;
    ratebench_sequence::write_outputs(&results, dir)?;
    Ok(results)
}

/// Refuses a folder that is not empty unless `force` (then removes the run's own files).
pub(super) fn prepare_output(dir: &Path, force: bool) -> anyhow::Result<()> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir)
            .with_context(|| format!("reading the output folder {}", dir.display()))?;
        if entries.next().is_some() {
            if !force {
                bail!(
                    "the output folder {} is not empty: choose another, or --force to write \
                     into it",
                    dir.display()
                );
            }
            for f in OUTPUTS {
                let p = dir.join(f);
                if p.exists() {
                    std::fs::remove_file(&p)
                        .with_context(|| format!("removing {}", p.display()))?;
                }
            }
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
}

/// The service's settings and links, and the virtual bench behind them if any.
struct Bench {
    settings: Settings,
    links: Links,
    bench: Option<ratebench_devices::VirtualBench>,
    _embedded: Option<ratebench_virtual::embedded::Materialized>,
}

async fn start_bench(args: &RunArgs) -> anyhow::Result<Bench> {
    if args.virtual_bench {
        let service = match &args.config {
            Some(p) => ratebench_core::BenchConfig::load(p)?.service,
            None => None,
        };
        let (v, embedded) = match &args.virtual_config {
            Some(p) => (
                ratebench_virtual::start_virtual(p, service, CanBusChoice::FromConfig)
                    .await
                    .with_context(|| format!("starting the virtual bench of {}", p.display()))?,
                None,
            ),
            None => {
                let (v, files) =
                    ratebench_virtual::start_embedded(service, CanBusChoice::FromConfig)
                        .await
                        .context("starting the embedded virtual bench")?;
                (v, Some(files))
            }
        };
        return Ok(Bench {
            settings: v.settings,
            links: v.links,
            bench: Some(v.bench),
            _embedded: embedded,
        });
    }
    let path = args
        .config
        .clone()
        .context("--config is required without --virtual")?;
    let settings = Settings::from_bench(ratebench_estimator::load_config(&path)?)?;
    if settings
        .service
        .can
        .as_ref()
        .is_some_and(|c| c.link.is_none())
    {
        bail!("{}: [service.can] has no `link`", path.display());
    }
    let links = Links::from_settings(&settings);
    Ok(Bench {
        settings,
        links,
        bench: None,
        _embedded: None,
    })
}

/// Refuses a sequence beyond the service's rate or acceleration limit, naming the step
/// ([`JobErrorKind::Limits`]).
pub(super) fn check_limits(seq: &Sequence, c: &ControlConfig, file: &str) -> Result<(), JobError> {
    let limits = |m: String| Err(JobError::new(JobErrorKind::Limits, m));
    for (i, s) in seq.steps.iter().enumerate() {
        if s.rate_rad_s.abs() > c.max_rate_rad_s {
            return limits(format!(
                "{file}: sequence step {}: rate = {} {} ({:.4} rad/s) is beyond the service's \
                 control.max_rate_rad_s = {}",
                i + 1,
                s.rate,
                seq.unit.name(),
                s.rate_rad_s,
                c.max_rate_rad_s
            ));
        }
    }
    if seq.accel_rad_s2 > c.max_accel_rad_s2 {
        return limits(format!(
            "{file}: sequence: accel = {:.4} rad/s² is beyond the service's \
             control.max_accel_rad_s2 = {}",
            seq.accel_rad_s2, c.max_accel_rad_s2
        ));
    }
    Ok(())
}

type RunResult = (Outcome, DutLog, Option<DutConfig>);

/// Starts the bench, the DUT and the service, runs the sequence, stops them all.
async fn run_on_bench(
    args: &RunArgs,
    checked: &Checked,
    dut_cfg: Option<DutConfig>,
) -> anyhow::Result<RunResult> {
    let clock = Clock::now();
    let seq = &checked.seq;
    let mut b = start_bench(args).await?;
    let prepared = prepare(&mut b, seq, &checked.file, dut_cfg.clone(), &checked.link).await;
    let (dut, port) = match prepared {
        Ok(p) => p,
        Err(e) => {
            if let Some(bench) = b.bench {
                bench.shutdown().await;
            }
            return Err(e);
        }
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .context("binding the API's loopback port")?;
    let api = Api {
        addr: listener.local_addr()?,
        token: b.settings.service.token.clone(),
    };
    let window_s = b.settings.window_us() as f64 * 1e-6;
    let estimator =
        ratebench_estimator::build(b.settings.service.estimator.method, &b.settings.bench)?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let service = tokio::spawn(ratebench_service::run(
        b.settings,
        b.links,
        estimator,
        Registry::new(),
        RunOptions {
            listener: Some(listener),
            record: None,
        },
        async move {
            let _ = stop_rx.await;
        },
    ));
    let interrupt = async {
        let _ = tokio::signal::ctrl_c().await;
        Interrupt {
            reason: "interrupted (SIGINT)".into(),
            stop_table: false,
        }
    };
    let progress = Mutex::new(Progress::default());
    let (outcome, log) = run_sequence(
        &api,
        window_s,
        seq,
        (port, &checked.link),
        clock,
        args.reset_start_quick_stops,
        &progress,
        interrupt,
    )
    .await;
    let _ = stop_tx.send(());
    let report = service.await;
    if let Some(d) = dut {
        d.shutdown();
    }
    if let Some(bench) = b.bench {
        bench.shutdown().await;
    }
    let mut outcome = outcome;
    if let Some(e) = service_problem(report) {
        outcome.error.get_or_insert(e);
    }
    Ok((outcome, log, dut_cfg))
}

/// The sequence run on a service already running, whose API is `api`: the DUT's lines read
/// from `port`, the profile posted once the service is ready, followed to its end, to the
/// first reason it cannot finish, or to `interrupt`. What `sequence run` and `SEQuence:RUN`
/// both run.
#[allow(clippy::too_many_arguments)]
pub(super) async fn run_sequence(
    api: &Api,
    window_s: f64,
    seq: &Sequence,
    (port, link): (DutInput, &DutPort),
    clock: Clock,
    allow_reset: bool,
    progress: &Mutex<Progress>,
    interrupt: impl std::future::Future<Output = Interrupt>,
) -> (Outcome, DutLog) {
    let log = Arc::new(Mutex::new(DutLog::default()));
    let reader = super::dut::start_reader(port, link, clock, log.clone());
    let outcome = follow(
        api,
        allow_reset,
        seq,
        clock,
        &log,
        window_s,
        progress,
        interrupt,
    )
    .await;
    reader.abort();
    let log = std::mem::take(&mut *log.lock().unwrap_or_else(|e| e.into_inner()));
    (outcome, log)
}

/// What went wrong with the service itself, if anything.
fn service_problem(
    r: Result<Result<RunReport, ServiceError>, tokio::task::JoinError>,
) -> Option<String> {
    match r {
        Err(e) => Some(format!("the service's task failed: {e}")),
        Ok(Err(e)) => Some(format!("the service stopped with an error: {e}")),
        Ok(Ok(rep)) if !rep.drive_disabled => Some(
            "the service stopped, but the drive could NOT be confirmed disabled: check the \
             drive before approaching the table"
                .into(),
        ),
        Ok(Ok(_)) => None,
    }
}

/// The checks before anything moves, the virtual DUT, and the DUT's port opened.
async fn prepare(
    b: &mut Bench,
    seq: &Sequence,
    file: &str,
    dut_cfg: Option<DutConfig>,
    link: &DutPort,
) -> anyhow::Result<(Option<VirtualDevice>, DutInput)> {
    let (path, baud) = (link.path().to_string(), link.baud());
    check_limits(seq, &b.settings.service.control, file)?;
    link.check_bus(file, &b.settings)?;
    // Held at rest until the sequence's profile is posted.
    b.settings.profile = Profile::hold();
    if let DutPort::Can { .. } = link {
        return super::dut::prepare_can(link, file, &mut b.links, b.bench.as_ref(), dut_cfg);
    }
    let (dut, path) = match (dut_cfg, &b.bench) {
        (Some(cfg), Some(bench)) => {
            let d = VirtualDut::start(cfg, bench.truth(), &bench.link_dir().join("dut"))
                .context("starting the virtual DUT")?;
            let p = d.path().display().to_string();
            (Some(VirtualDevice::Pty(d)), p)
        }
        _ => (None, path),
    };
    let port = open_dut_port(&path, baud)
        .with_context(|| format!("{file}: dut.link.path = {path:?}: opening the DUT's port"))?;
    Ok((dut, DutInput::Serial(port)))
}

/// Waits until the service is armed and the DUT speaks, posts the profile, and follows it to
/// its end, to the first reason it cannot finish, or to `interrupt`.
#[allow(clippy::too_many_arguments)]
async fn follow(
    api: &Api,
    allow_reset: bool,
    seq: &Sequence,
    clock: Clock,
    log: &Mutex<DutLog>,
    window_s: f64,
    progress: &Mutex<Progress>,
    interrupt: impl std::future::Future<Output = Interrupt>,
) -> Outcome {
    let mut out = Outcome::default();
    set_progress(
        progress,
        0,
        seq.steps.len() * seq.runs as usize,
        seq.expected_duration_s(),
    );
    let mut reference = Reference::default();
    let r = async {
        wait_ready(api, allow_reset, clock, log, &mut reference).await?;
        let (profile, _) = seq.to_profile();
        let body = serde_json::to_string(&profile).context("the profile as JSON")?;
        let sent = clock.s();
        let (code, answer) = api.post("/profile", &body).await?;
        let answered = clock.s();
        if code != 202 {
            bail!(
                "the service refused the sequence's profile ({code}): {}",
                answer.trim()
            );
        }
        let ours = Posted::new(&answer)?;
        out.start = Some((sent, answered));
        eprintln!(
            "sequence started: {} steps, about {:.0} s",
            seq.steps.len() * seq.runs as usize,
            seq.expected_duration_s()
        );
        let posted = PostedAt { ours, at_s: sent };
        watch(api, seq, posted, clock, &mut reference, progress).await
    };
    let result = tokio::select! {
        r = r => r.map_err(|e| (format!("{e:#}"), false)),
        i = interrupt => Err((interrupted(api, i).await, true)),
    };
    out.end_s = clock.s();
    // The windows up to the end (the last dwell's last ones).
    reference.poll(api, clock).await;
    out.windows = reference.placed();
    out.reference = reference.stats;
    (out.reference.gaps, out.reference.gap_s) = gaps(&out.windows, window_s);
    if let Err((e, aborted)) = result {
        out.aborted = aborted;
        out.error = Some(e);
    }
    out
}

/// The reason of `i`, after the table was stopped if it asks for it.
async fn interrupted(api: &Api, i: Interrupt) -> String {
    if !i.stop_table {
        return i.reason;
    }
    match api.post("/stop", "{}").await {
        Ok((200..=299, _)) => format!("{}: the table brought to rest (POST /stop)", i.reason),
        Ok((code, body)) => format!("{}: POST /stop answered {code}: {}", i.reason, body.trim()),
        Err(e) => format!("{}: POST /stop failed: {e:#}", i.reason),
    }
}

fn set_progress(p: &Mutex<Progress>, step: usize, steps: usize, left_s: f64) {
    *p.lock().unwrap_or_else(|e| e.into_inner()) = Progress {
        step,
        steps,
        left_s,
    };
}

/// Waits until the service is armed with its drive enabled and the DUT's lines arrive.
async fn wait_ready(
    api: &Api,
    allow_reset: bool,
    clock: Clock,
    log: &Mutex<DutLog>,
    reference: &mut Reference,
) -> anyhow::Result<()> {
    let until = Instant::now() + READY_TIMEOUT;
    let mut last = None;
    let mut ready_since: Option<Instant> = None;
    let mut resets = if allow_reset { 0 } else { MAX_START_RESETS };
    let mut next_reset = Instant::now();
    loop {
        // The service may not be listening for the first few milliseconds.
        if let Ok(s) = api.status().await {
            reference.poll(api, clock).await;
            if let Some(q) = &s.quick_stop {
                if resets >= MAX_START_RESETS {
                    bail!(
                        "a quick stop ({q}) latched before the sequence started{}",
                        if allow_reset {
                            format!(" ({resets} cleared before)")
                        } else {
                            " (--reset-start-quick-stops clears one latched before the start)"
                                .into()
                        }
                    );
                }
                ready_since = None;
                if Instant::now() >= next_reset {
                    resets += 1;
                    next_reset = Instant::now() + Duration::from_millis(500);
                    let (code, why) = api.post("/reset", "{}").await?;
                    eprintln!(
                        "a quick stop ({q}) latched before the sequence started, the table held \
                         at rest: POST /reset ({resets} of {MAX_START_RESETS}): {code} {}",
                        why.trim()
                    );
                }
                tokio::time::sleep(POLL).await;
                continue;
            }
            let drive_ok = s.drive_state == "operation_enabled" || s.drive_state == "unknown";
            let dut_lines = log.lock().unwrap_or_else(|e| e.into_inner()).accepted;
            if s.armed && drive_ok && dut_lines >= 10 {
                // Steady for a while: the estimator's first windows are settled.
                let since = *ready_since.get_or_insert_with(Instant::now);
                if since.elapsed() >= READY_STEADY {
                    return Ok(());
                }
            } else {
                ready_since = None;
            }
            last = Some((s.armed, s.drive_state.clone(), dut_lines));
        }
        if Instant::now() > until {
            let (armed, drive, lines) = last.unwrap_or((false, "(no status)".into(), 0));
            bail!(
                "not ready within {READY_TIMEOUT:?}: armed = {armed}, drive {drive}, \
                 {lines} DUT lines"
            );
        }
        tokio::time::sleep(POLL).await;
    }
}

/// The profile `sequence run` posted, and when (s on the run's clock) it was sent.
struct PostedAt {
    ours: Posted,
    at_s: f64,
}

/// Follows the running profile `posted`: the windows, progress, the end.
async fn watch(
    api: &Api,
    seq: &Sequence,
    posted: PostedAt,
    clock: Clock,
    reference: &mut Reference,
    progress: &Mutex<Progress>,
) -> anyhow::Result<()> {
    let PostedAt {
        mut ours,
        at_s: start_s,
    } = posted;
    let total = seq.expected_duration_s();
    let deadline = total + OVERRUN.as_secs_f64();
    let mut shown = (0, f64::NEG_INFINITY);
    let mut failing_since: Option<f64> = None;
    loop {
        let s = match api.status().await {
            Ok(s) => {
                failing_since = None;
                s
            }
            // A poll lost on a loaded machine is not the end; two seconds of them are.
            Err(e) => {
                let since = *failing_since.get_or_insert(clock.s());
                if clock.s() - since > 2.0 {
                    return Err(e.context("GET /status failing for 2 s"));
                }
                tokio::time::sleep(POLL).await;
                continue;
            }
        };
        reference.poll(api, clock).await;
        let now = clock.s();
        let elapsed = now - start_s;
        let (k, n, left) = seq.progress(elapsed);
        set_progress(progress, k, n, left);
        if let Some(q) = &s.quick_stop {
            bail!("quick stop ({q}) during step {k} of {n}");
        }
        if s.stopping {
            bail!("the service is shutting down (step {k} of {n})");
        }
        let shows = ours.check(&s.profile);
        match shows {
            // The answer to the POST may come before the status shows the new profile.
            Shows::NotYet if elapsed > 1.0 => bail!("the service does not show the posted profile"),
            Shows::NotYet | Shows::Ours => {}
            Shows::Replaced => bail!(
                "the profile was stopped or replaced (POST /stop or /profile) during step {k} \
                 of {n}"
            ),
        }
        if shows == Shows::Ours && s.profile.segment.is_none() {
            set_progress(progress, n, n, 0.0);
            eprintln!("sequence finished after {elapsed:.1} s");
            return Ok(());
        }
        if elapsed > deadline {
            bail!("still running {elapsed:.0} s after the start, {total:.0} s expected");
        }
        if k != shown.0 || elapsed - shown.1 >= 5.0 {
            shown = (k, elapsed);
            let step = seq.steps[(k - 1) % seq.steps.len()];
            eprintln!(
                "step {k} of {n}: {} {}, {:.0} s left",
                step.rate,
                seq.unit.name(),
                left
            );
        }
        tokio::time::sleep(POLL).await;
    }
}

/// The steps whose dwell ended before `end_s` (all, for a finished run), placed at `start_s`.
fn placed_steps(timings: &[StepTiming], start_s: f64, end_s: f64, complete: bool) -> Vec<String> {
    timings
        .iter()
        .filter(|t| complete || start_s + t.dwell_end_s <= end_s)
        .map(|t| {
            format!(
                "{},{},{:.6},{:.6}",
                t.run,
                t.step,
                start_s + t.dwell_start_s,
                start_s + t.dwell_end_s
            )
        })
        .collect()
}

/// Writes the records of the run into `dir`.
pub(super) fn write_records(
    dir: &Path,
    text: &str,
    seq: &Sequence,
    o: &Outcome,
    log: &DutLog,
    dut: Option<&DutConfig>,
) -> anyhow::Result<()> {
    let write = |name: &str, body: String| {
        let p = dir.join(name);
        std::fs::write(&p, body).with_context(|| format!("writing {}", p.display()))
    };
    write("sequence.toml", text.to_string())?;
    let (_, timings) = seq.to_profile();
    let complete = o.error.is_none();
    let steps = match o.start {
        Some((start, _)) => placed_steps(&timings, start, o.end_s, complete),
        None => Vec::new(),
    };
    let mut s = String::from("run,step,dwell_start_s,dwell_end_s\n");
    for l in &steps {
        s += l;
        s.push('\n');
    }
    write("steps.csv", s)?;
    let mut samples = log.samples.clone();
    samples.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut d = String::from("t,output\n");
    for (t, y) in &samples {
        d += &format!("{t:.6},{y:e}\n");
    }
    write("dut.csv", d)?;
    let mut r = String::from("t,window_s,rate,u\n");
    for w in &o.windows {
        r += &format!("{:.6},{},{:e},{:e}\n", w.t, w.window_s, w.rate, w.u);
    }
    write("reference.csv", r)?;
    let run = serde_json::json!({
        "complete": complete,
        "error": o.error,
        "profile_start_s": o.start.map(|s| s.0),
        "profile_start_answered_s": o.start.map(|s| s.1),
        "end_s": o.end_s,
        "steps_recorded": steps.len(),
        "steps_total": timings.len(),
        "dut_lines": log.accepted,
        "dut_lines_rejected": log.rejected,
        "dut_rejections": log.rejections,
        "dut_link_errors": log.errors,
        "dut_emcy": dut_emcy_json(&log.emcy, &timings, o.start.map(|s| s.0)),
        "reference_windows": o.windows.len(),
        "reference_windows_missed": o.reference.missed,
        "reference_clock_round_trip_s": o.reference.round_trip_s,
        "reference_read_failures": o.reference.failures,
        "reference_gaps": o.reference.gaps,
        "reference_gap_s": o.reference.gap_s,
        "poll_s": POLL.as_secs_f64(),
        "virtual_dut": dut.map(virtual_dut_json),
    });
    write("run.json", serde_json::to_string_pretty(&run)? + "\n")
}

/// The DUT's EMCYs, each with the step it fell in (`run`, `step` as in `steps.csv`, and
/// whether in the dwell), placed with the profile's start `start_s`; `null` steps before the
/// first step or after the last (or with no profile start).
fn dut_emcy_json(
    emcy: &[super::dut::DutEmcy],
    timings: &[StepTiming],
    start_s: Option<f64>,
) -> serde_json::Value {
    let rows = emcy.iter().map(|e| {
        let step = start_s.and_then(|s0| {
            timings
                .iter()
                .rev()
                .find(|t| s0 + t.start_s <= e.t)
                .filter(|t| e.t <= s0 + t.dwell_end_s)
        });
        serde_json::json!({
            "t": e.t,
            "code": format!("{:#06x}", e.code),
            "description": ratebench_canopen::emcy::describe_error_code(e.code),
            "register": format!("{:#04x}", e.register),
            "vendor": e.vendor.iter().map(|b| format!("{b:02x}")).collect::<String>(),
            "run": step.map(|t| t.run),
            "step": step.map(|t| t.step),
            "in_dwell": step.map(|t| start_s.is_some_and(|s0| e.t >= s0 + t.dwell_start_s)),
        })
    });
    serde_json::Value::Array(rows.collect())
}

fn virtual_dut_json(c: &DutConfig) -> serde_json::Value {
    serde_json::json!({
        "scale_factor": c.scale_factor,
        "asymmetry": c.asymmetry,
        "quadratic": c.quadratic,
        "cubic": c.cubic,
        "bias": c.bias,
        "white_noise": c.white_noise,
        "bias_instability": c.bias_instability,
        "bias_correlation_s": c.bias_correlation_s,
        "quantization": c.quantization,
        "rate_hz": c.rate_hz,
        "clock_error_ppm": c.clock_error_ppm,
        "seed": c.seed,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partial_run_keeps_only_the_completed_dwells() {
        let timings: Vec<StepTiming> = (0..3)
            .map(|k| StepTiming {
                run: 0,
                step: k,
                segment: k,
                start_s: 10.0 * k as f64,
                dwell_start_s: 10.0 * k as f64 + 2.0,
                dwell_end_s: 10.0 * k as f64 + 9.0,
            })
            .collect();
        let p = placed_steps(&timings, 5.0, 25.0, false);
        assert_eq!(p, vec!["0,0,7.000000,14.000000", "0,1,17.000000,24.000000"]);
        assert_eq!(placed_steps(&timings, 5.0, 25.0, true).len(), 3);
    }

    const SEQ: &str = "accel = 10.0\nsettle_s = 1.0\n[dut]\nscale_factor = 1.0\n\
        full_scale = 100.0\nlink = { kind = \"ascii\", path = \"/dev/null\", columns = \"rate\" }\n\
        [[step]]\nrate = 10.0\ndwell_s = 2.0\n[[step]]\nrate = -10.0\ndwell_s = 2.0\n";

    /// What `sequence run` writes is what `sequence analyse` reads: the dwells placed from the
    /// profile's start, the samples and windows on the same time base; a partial run keeps
    /// the completed steps and says so.
    #[test]
    fn the_records_written_are_the_records_analyse_reads() {
        let seq = Sequence::from_toml(SEQ, "seq.toml").unwrap();
        let (_, timings) = seq.to_profile();
        let start = 3.0;
        let end = start + timings[1].dwell_end_s + 1.0;
        let rate_at = |t: f64| {
            let k = timings
                .iter()
                .rposition(|s| start + s.start_s <= t)
                .unwrap_or(0);
            seq.steps[k].rate
        };
        let mut o = Outcome {
            start: Some((start, start + 0.002)),
            end_s: end,
            ..Outcome::default()
        };
        let mut log = DutLog::default();
        for i in 0..((end * 100.0) as usize) {
            let t = i as f64 * 0.01 + 0.005;
            log.samples.push((t, 2.0 * rate_at(t)));
            o.windows.push(Window {
                t,
                window_s: 0.01,
                rate: rate_at(t).to_radians(),
                u: 1e-5,
            });
        }
        // The DUT's EMCYs: one before the profile, one in step 2's settle, one in its dwell.
        for t in [
            start - 0.5,
            start + timings[1].start_s + 0.01,
            start + timings[1].dwell_start_s + 0.1,
        ] {
            log.emcy.push(super::super::dut::DutEmcy {
                t,
                code: 0x5000,
                register: 0x01,
                vendor: [0, 0, 0, 0, 0x2a],
            });
        }
        let dir = tempfile::tempdir().unwrap();
        write_records(dir.path(), SEQ, &seq, &o, &log, None).unwrap();
        let (read, records) = super::super::load_records(dir.path()).unwrap();
        assert_eq!(read, seq);
        assert_eq!(records.len(), 2);
        for (r, t) in records.iter().zip(&timings) {
            assert!((r.dwell_start_s - (start + t.dwell_start_s)).abs() < 1e-6);
            assert!((r.dwell_end_s - (start + t.dwell_end_s)).abs() < 1e-6);
            // 2 s at 100 Hz, every one at the step's rate.
            assert!((199..=201).contains(&r.dut.len()), "{}", r.dut.len());
            let want = 2.0 * seq.steps[r.step].rate;
            assert!(r.dut.iter().all(|(_, y)| *y == want));
            assert!(r.reference.len() >= 199);
        }
        let run: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("run.json")).unwrap())
                .unwrap();
        assert_eq!(run["complete"], true);
        assert_eq!(run["steps_recorded"], 2);
        let e = run["dut_emcy"].as_array().unwrap();
        assert_eq!(e.len(), 3);
        assert_eq!(
            (&e[0]["step"], &e[1]["step"], &e[2]["step"]),
            (&serde_json::Value::Null, &1.into(), &1.into())
        );
        assert_eq!(
            (&e[1]["in_dwell"], &e[2]["in_dwell"]),
            (&false.into(), &true.into())
        );
        assert_eq!(e[2]["code"], "0x5000");
        assert_eq!(e[2]["register"], "0x01");
        assert_eq!(e[2]["vendor"], "000000002a");
        assert_eq!(e[2]["description"], "device hardware");

        // Stopped during the second dwell: only the first step, flagged.
        o.end_s = start + timings[1].dwell_start_s + 0.5;
        o.error = Some("quick stop (\"emcy\") during step 2 of 2".into());
        let dir = tempfile::tempdir().unwrap();
        write_records(dir.path(), SEQ, &seq, &o, &log, None).unwrap();
        let (_, records) = super::super::load_records(dir.path()).unwrap();
        assert_eq!(records.len(), 1);
        assert_eq!(records[0].step, 0);
        let run: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("run.json")).unwrap())
                .unwrap();
        assert_eq!(run["complete"], false);
        assert_eq!(run["steps_recorded"], 1);
        assert!(run["error"].as_str().unwrap().contains("emcy"));
    }

    #[test]
    fn a_non_empty_output_folder_is_refused_without_force() {
        let d = tempfile::tempdir().unwrap();
        prepare_output(&d.path().join("new"), false).unwrap();
        std::fs::write(d.path().join("new/results.json"), "{}").unwrap();
        std::fs::write(d.path().join("new/notes.txt"), "mine").unwrap();
        let e = prepare_output(&d.path().join("new"), false).unwrap_err();
        assert!(e.to_string().contains("--force"), "{e}");
        prepare_output(&d.path().join("new"), true).unwrap();
        assert!(!d.path().join("new/results.json").exists());
        assert!(d.path().join("new/notes.txt").exists());
    }
}
