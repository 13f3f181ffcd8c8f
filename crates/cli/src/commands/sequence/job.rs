//! Sequences started over SCPI (`SEQuence:RUN`) in `ratebench run`: [`Jobs`], the
//! [`SequenceJobs`] the command passes to the service, runs them with the code of
//! `ratebench sequence run` ([`super::run::run_sequence`], the same records and analysis)
//! against the service's own HTTP API, one at a time, on the service's runtime.
//!
//! What `start` checks before anything moves, each refusal an SCPI error in the client's
//! queue: another sequence running (-213), the file (-256 unreadable, -224 a bad key or value,
//! named), the service's rate and acceleration limits (-222), the output folder (-257 when not
//! empty: a run never writes over another), the DUT's port (-200 when it cannot be opened).
//! Then the sequence runs as `sequence run` runs it: wait until the service is armed and the
//! DUT speaks, `POST /profile`, follow `/status`; at the end the records are written and
//! analysed into the output folder. A quick stop, a stop or a replaced profile during the run
//! ends it as failed (and a quick stop stays latched, as always); `SEQuence:ABORt` ends it
//! with `POST /stop` (the table ramps to rest and holds).
//!
//! With `ratebench run --virtual`, a serial DUT link is the virtual DUT's pty (as with
//! `sequence run --virtual`), whatever `dut.link.path` says.
//!
//! A `canopen-tpdo` DUT is read through the tap on the service's CAN link ([`CanDutSide`],
//! put into its links before it starts), as `sequence run` reads it and with its code: its
//! node-ID and COB-ID checked against the bench's nodes (-224 naming the key), then the tap
//! subscribed to its TPDO for the run (one sequence at a time: the next one subscribes
//! afresh, the last one's subscription ended with its run). With `--virtual`, a virtual CAN
//! DUT node joins the embedded bench's bus for the run, with the true parameters of the
//! virtual DUT (`--virtual-dut` or the default one) in the `canopen` format; the serial
//! virtual DUT on its pty stays as it is, unread by that sequence.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use ratebench_devices::DutConfig;
use ratebench_service::config::{ControlConfig, Settings};
use ratebench_service::dut_tap::CanTap;
use ratebench_service::{JobError, JobErrorKind, JobResults, JobState, JobStatus, SequenceJobs};
use tokio::sync::oneshot;

use super::client::Api;
use super::dut::{DutInput, DutPort};
use super::run::{
    Checked, Clock, Interrupt, Progress, analyse_records, check_limits, load_sequence,
    prepare_output, run_sequence, write_records,
};

/// The virtual DUT a sequence reads in place of its configured link.
#[derive(Debug, Clone)]
pub struct VirtualDutLink {
    /// Its pty's stable path.
    pub path: PathBuf,
    /// Its true parameters (written into `run.json`).
    pub config: DutConfig,
}

/// The service's CAN link as a `canopen-tpdo` DUT sees it.
#[derive(Clone)]
pub struct CanDutSide {
    /// The tap in the service's links.
    tap: CanTap,
    /// The service's settings: the bench's nodes a DUT must not collide with.
    settings: Settings,
    /// With `--virtual`: the virtual bench's bus and truth, and the virtual DUT's parameters
    /// (its format made `canopen`).
    virtual_node: Option<(
        ratebench_link::MemoryBus,
        ratebench_devices::TruthHistory,
        DutConfig,
    )>,
}

impl CanDutSide {
    /// The side of the service with `settings` whose links carry `tap`; with `bench` and
    /// `config` (`--virtual`), a virtual CAN DUT node of `config`'s true parameters joins
    /// `bench`'s bus for each CAN sequence (`None` when the bus is not in this process).
    pub fn new(
        tap: CanTap,
        settings: Settings,
        bench: Option<&ratebench_devices::VirtualBench>,
        config: Option<DutConfig>,
    ) -> Self {
        let virtual_node = match (bench, config) {
            (Some(b), Some(cfg)) => super::dut::bench_bus(b).map(|bus| {
                (
                    bus,
                    b.truth(),
                    DutConfig {
                        format: ratebench_devices::DutFormat::Canopen,
                        ..cfg
                    },
                )
            }),
            _ => None,
        };
        CanDutSide {
            tap,
            settings,
            virtual_node,
        }
    }
}

/// What the runner needs to know of the service it drives.
#[derive(Debug, Clone)]
pub struct ServiceTarget {
    /// Its HTTP API, reached on loopback.
    pub addr: std::net::SocketAddr,
    /// The API's bearer token, if one is configured.
    pub token: Option<String>,
    /// Its control limits (checked before anything moves).
    pub control: ControlConfig,
    /// Its estimation window, s.
    pub window_s: f64,
}

/// The sequence runner of `ratebench run` (see the module's documentation).
pub struct Jobs {
    runtime: tokio::runtime::Handle,
    target: ServiceTarget,
    dut: Option<VirtualDutLink>,
    can: Option<CanDutSide>,
    slot: Arc<Mutex<Slot>>,
}

/// The current or last job.
#[derive(Default)]
struct Slot {
    status: JobStatus,
    progress: Option<Arc<Mutex<Progress>>>,
    abort: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Jobs {
    /// A runner for the service at `target`, its tasks on `runtime`, reading the serial
    /// virtual DUT `dut` in place of a serial link, and a CAN DUT through `can` (`None`: the
    /// service has no CAN link, a CAN DUT is refused).
    pub fn new(
        runtime: tokio::runtime::Handle,
        target: ServiceTarget,
        dut: Option<VirtualDutLink>,
        can: Option<CanDutSide>,
    ) -> Self {
        Jobs {
            runtime,
            target,
            dut,
            can,
            slot: Arc::new(Mutex::new(Slot::default())),
        }
    }

    /// Waits (at most `within`) for the running sequence, if any, to end and write its
    /// records: at shutdown, once the service has stopped (the run then fails, its status
    /// gone).
    pub async fn finish(&self, within: Duration) {
        let task = lock(&self.slot).task.take();
        if let Some(t) = task
            && tokio::time::timeout(within, t).await.is_err()
        {
            tracing::warn!(
                "the sequence started over SCPI did not end within {within:?} of the shutdown"
            );
        }
    }

    /// The DUT's input, the virtual CAN DUT node started for it if any, and the virtual
    /// DUT's parameters the records name.
    fn open_input(&self, checked: &Checked) -> Result<Opened, JobError> {
        if !matches!(checked.link, DutPort::Can { .. }) {
            return Ok(Opened {
                input: DutInput::Serial(self.open_dut(checked)?),
                can: CanRun::default(),
                config: self.dut.as_ref().map(|d| d.config.clone()),
            });
        }
        let Some(can) = &self.can else {
            return Err(JobError::new(
                JobErrorKind::BadSequence,
                format!(
                    "{}: dut.link.kind = \"canopen-tpdo\": the bench has no CAN bus \
                     ([service.can])",
                    checked.file
                ),
            ));
        };
        checked.link.check_bus(&checked.file, &can.settings)?;
        let virtual_node = can
            .virtual_node
            .as_ref()
            .map(|(bus, truth, cfg)| (cfg.clone(), bus, truth.clone()));
        let config = virtual_node.as_ref().map(|v| v.0.clone());
        let _in_runtime = self.runtime.enter();
        let opened =
            super::dut::open_can_dut(&checked.link, &can.tap, virtual_node).map_err(|e| {
                JobError::new(
                    JobErrorKind::Other,
                    format!("{}: starting the virtual CAN DUT: {e:#}", checked.file),
                )
            })?;
        let Some((node, rx)) = opened else {
            return Err(JobError::new(
                JobErrorKind::Other,
                format!("{}: dut.link is not a CAN link", checked.file),
            ));
        };
        Ok(Opened {
            input: DutInput::Can(rx),
            can: CanRun {
                node,
                tap: Some(can.tap.clone()),
            },
            config,
        })
    }

    fn open_dut(&self, checked: &Checked) -> Result<tokio_serial::SerialStream, JobError> {
        let path = match &self.dut {
            Some(d) => d.path.display().to_string(),
            None => checked.link.path().to_string(),
        };
        let _in_runtime = self.runtime.enter();
        super::run::open_dut_port(&path, checked.link.baud()).map_err(|e| {
            JobError::new(
                JobErrorKind::Other,
                format!(
                    "{}: dut.link.path = {path:?}: opening the DUT's port: {e}",
                    checked.file
                ),
            )
        })
    }
}

impl SequenceJobs for Jobs {
    fn start(&self, sequence: &Path, output: &Path) -> Result<(), JobError> {
        let mut slot = lock(&self.slot);
        if slot.status.state == JobState::Running {
            return Err(JobError::new(
                JobErrorKind::Busy,
                format!(
                    "a sequence is running (into {}): SEQuence:ABORt it, or wait for DONE",
                    slot.status
                        .output
                        .as_deref()
                        .map_or("?".into(), |p| p.display().to_string())
                ),
            ));
        }
        let checked = load_sequence(sequence)?;
        check_limits(&checked.seq, &self.target.control, &checked.file)?;
        // A CAN DUT's virtual node writes the `canopen` format whatever the pty DUT's is.
        if let Some(d) = &self.dut
            && !matches!(checked.link, DutPort::Can { .. })
        {
            checked.link.check_virtual(&checked.file, &d.config)?;
        }
        let not_empty = std::fs::read_dir(output).is_ok_and(|mut d| d.next().is_some());
        if not_empty {
            return Err(JobError::new(
                JobErrorKind::BadPath,
                format!(
                    "the output folder {} is not empty: name a new or empty one (a sequence \
                     never writes over another's records)",
                    output.display()
                ),
            ));
        }
        let opened = self.open_input(&checked)?;
        if let Err(e) = prepare_output(output, false) {
            opened.close();
            return Err(JobError::new(JobErrorKind::BadPath, format!("{e:#}")));
        }
        let (_, timings) = checked.seq.to_profile();
        let progress = Arc::new(Mutex::new(Progress {
            step: 0,
            steps: timings.len(),
            left_s: checked.seq.expected_duration_s(),
        }));
        let (abort_tx, abort_rx) = oneshot::channel();
        slot.status = JobStatus {
            state: JobState::Running,
            steps: timings.len(),
            output: Some(output.to_path_buf()),
            ..JobStatus::default()
        };
        slot.progress = Some(progress.clone());
        slot.abort = Some(abort_tx);
        tracing::info!(
            sequence = %sequence.display(),
            output = %output.display(),
            steps = timings.len(),
            "SCPI: sequence started"
        );
        let run = Run {
            target: self.target.clone(),
            checked,
            output: output.to_path_buf(),
            slot: self.slot.clone(),
        };
        slot.task = Some(self.runtime.spawn(run.go(opened, progress, abort_rx)));
        Ok(())
    }

    fn status(&self) -> JobStatus {
        let slot = lock(&self.slot);
        let mut st = slot.status.clone();
        if st.state == JobState::Running
            && let Some(p) = &slot.progress
        {
            let p = *lock(p);
            st.step = p.step;
            st.steps = p.steps;
            st.left_s = Some(p.left_s);
        }
        st
    }

    fn abort(&self) -> Result<(), JobError> {
        let mut slot = lock(&self.slot);
        match slot.abort.take() {
            Some(tx) if slot.status.state == JobState::Running => {
                let _ = tx.send(());
                tracing::info!("SCPI: sequence abort requested");
                Ok(())
            }
            _ => Err(JobError::new(
                JobErrorKind::NotRunning,
                format!(
                    "no sequence is running (SEQuence:STATus? {})",
                    slot.status.state.word()
                ),
            )),
        }
    }
}

/// A sequence's DUT input, opened.
struct Opened {
    input: DutInput,
    /// What ends with the run.
    can: CanRun,
    /// The virtual DUT's true parameters (written into `run.json`).
    config: Option<DutConfig>,
}

/// A CAN DUT's run: its virtual node and the tap's subscription.
#[derive(Default)]
struct CanRun {
    /// The virtual CAN DUT node started for the run.
    node: Option<ratebench_devices::dut::VirtualCanDut>,
    /// The tap subscribed to (ended with the run).
    tap: Option<CanTap>,
}

impl Opened {
    fn close(self) {
        self.can.close();
    }
}

impl CanRun {
    /// Stops the virtual CAN DUT node and ends the tap's subscription.
    fn close(self) {
        if let Some(n) = self.node {
            n.shutdown();
        }
        if let Some(t) = self.tap {
            t.unsubscribe();
        }
    }
}

/// One sequence's run, on its own task.
struct Run {
    target: ServiceTarget,
    checked: Checked,
    output: PathBuf,
    slot: Arc<Mutex<Slot>>,
}

impl Run {
    async fn go(
        self,
        opened: Opened,
        progress: Arc<Mutex<Progress>>,
        abort: oneshot::Receiver<()>,
    ) {
        let api = Api {
            addr: self.target.addr,
            token: self.target.token.clone(),
        };
        let interrupt = async {
            match abort.await {
                Ok(()) => Interrupt {
                    reason: "aborted (SEQuence:ABORt)".into(),
                    stop_table: true,
                },
                // The runner was dropped: the service is going away.
                Err(_) => std::future::pending().await,
            }
        };
        let Opened {
            input,
            can,
            config: dut,
        } = opened;
        let (outcome, log) = run_sequence(
            &api,
            self.target.window_s,
            &self.checked.seq,
            (input, &self.checked.link),
            Clock::now(),
            false,
            &progress,
            interrupt,
        )
        .await;
        can.close();
        let last = *lock(&progress);
        let aborted = outcome.aborted;
        let error = outcome.error.clone();
        // Writing the records and the analysis (plots) is file and CPU work.
        let (checked, output) = (self.checked, self.output);
        let finished = tokio::task::spawn_blocking(move || {
            write_records(
                &output,
                &checked.text,
                &checked.seq,
                &outcome,
                &log,
                dut.as_ref(),
            )?;
            match outcome.error {
                None => analyse_records(&output).map(Some),
                Some(_) => Ok(None),
            }
        })
        .await;
        let (state, reason, results) = match (finished, error) {
            (Err(e), _) => (
                JobState::Failed,
                format!("the records' task failed: {e}"),
                None,
            ),
            (Ok(Err(e)), _) => (JobState::Failed, format!("{e:#}"), None),
            (Ok(Ok(_)), Some(e)) if aborted => (JobState::Aborted, e, None),
            (Ok(Ok(_)), Some(e)) => (JobState::Failed, e, None),
            (Ok(Ok(r)), None) => (JobState::Done, String::new(), r.map(key_figures)),
        };
        match state {
            JobState::Done => tracing::info!("SCPI: sequence done"),
            _ => tracing::warn!(state = state.word(), "SCPI: sequence ended: {reason}"),
        }
        let mut slot = lock(&self.slot);
        slot.status.state = state;
        slot.status.step = last.step;
        slot.status.steps = last.steps;
        slot.status.left_s = None;
        slot.status.reason = reason;
        slot.status.results = results;
        slot.abort = None;
        slot.progress = None;
    }
}

fn key_figures(r: ratebench_sequence::Results) -> JobResults {
    JobResults {
        scale_factor: r.scale_factor,
        scale_factor_u: r.scale_factor_u,
        bias: r.bias,
        bias_u: r.bias_u,
        nonlinearity_ppm: r.nonlinearity_ppm,
        asymmetry_ppm: r.asymmetry_ppm,
        asymmetry_u_ppm: r.asymmetry_u_ppm,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SEQ: &str = "unit = \"deg/s\"\naccel = 10.0\nsettle_s = 1.0\n[dut]\nscale_factor = 1.0\n\
        full_scale = 6000.0\nlink = { kind = \"ascii\", path = \"DUT\", columns = \"rate\" }\n\
        [[step]]\nrate = RATE\ndwell_s = 2.0\n[[step]]\nrate = -10.0\ndwell_s = 2.0\n";

    fn jobs(rt: &tokio::runtime::Runtime) -> Jobs {
        let control = ratebench_service::config::ServiceConfig::default().control;
        Jobs::new(
            rt.handle().clone(),
            ServiceTarget {
                // Nothing listens there: no test here gets as far as the service.
                addr: "127.0.0.1:9".parse().unwrap(),
                token: None,
                control,
                window_s: 0.01,
            },
            None,
            None,
        )
    }

    /// Every refusal before anything starts, with its kind (its SCPI number) and the key,
    /// step or path named; the status stays IDLE and no output folder is made.
    #[test]
    fn refusals_before_anything_moves_name_what_is_wrong() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let j = jobs(&rt);
        let d = tempfile::tempdir().unwrap();
        let file = |name: &str, text: String| {
            let p = d.path().join(name);
            std::fs::write(&p, text).unwrap();
            p
        };
        let max = ratebench_service::config::ServiceConfig::default()
            .control
            .max_rate_rad_s
            .to_degrees();
        let good =
            |rate: f64, dut: &str| SEQ.replace("RATE", &rate.to_string()).replace("DUT", dut);
        let cases = [
            (
                file(
                    "bad.toml",
                    good(10.0, "/dev/null").replace("settle_s", "setle_s"),
                ),
                JobErrorKind::BadSequence,
                "setle_s",
            ),
            (
                file("fast.toml", good(max * 1.5, "/dev/null")),
                JobErrorKind::Limits,
                "sequence step 1",
            ),
            (
                file(
                    "tpdo.toml",
                    good(10.0, "/dev/null").replace(
                        "kind = \"ascii\", path = \"/dev/null\", columns = \"rate\"",
                        "kind = \"canopen-tpdo\", node = 9, rate = { byte_offset = 0, \
                         type = \"i16\", scale = 0.01 }",
                    ),
                ),
                JobErrorKind::BadSequence,
                "dut.link.kind",
            ),
            (
                file("nodut.toml", good(10.0, "/nonexistent/dut")),
                JobErrorKind::Other,
                "/nonexistent/dut",
            ),
            (
                d.path().join("none.toml"),
                JobErrorKind::NotFound,
                "none.toml",
            ),
        ];
        for (i, (seq, kind, named)) in cases.iter().enumerate() {
            let out = d.path().join(format!("out{i}"));
            let e = j.start(seq, &out).unwrap_err();
            assert_eq!(e.kind, *kind, "{}: {e}", seq.display());
            assert!(e.message.contains(named), "{}: {e}", seq.display());
            assert_eq!(j.status().state, JobState::Idle);
            // Refused before the output folder is made.
            assert!(!out.exists(), "{}", out.display());
        }
        // An output folder that is not empty.
        let seq = file("ok.toml", good(10.0, "/dev/null"));
        let e = j.start(&seq, d.path()).unwrap_err();
        assert_eq!(e.kind, JobErrorKind::BadPath, "{e}");
        assert!(e.message.contains("not empty"), "{e}");
        // Nothing to abort.
        let e = j.abort().unwrap_err();
        assert_eq!(e.kind, JobErrorKind::NotRunning, "{e}");
        assert!(e.message.contains("IDLE"), "{e}");
    }
}
