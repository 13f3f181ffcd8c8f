//! The rate table's SCPI command set: a [`Session`] (one per connection) is the handler, and
//! every command that moves the table ends in [`Session::submit`], the control loop's
//! request/answer path that `POST /profile`, `POST /stop` and `POST /reset` use, after the
//! profile has passed the same checks (`Profile::validate`, `controller::check_limits`).
//!
//! Units on the wire: degrees (angles °, rates °/s, accelerations °/s²), seconds, hertz; the
//! suffixes of [`Units`] convert others. The service works in rad.

use std::sync::Arc;

use ratebench_core::profile::{AngleUnit, Profile, Segment};
use ratebench_scpi::status::stb;
use ratebench_scpi::{Args, Code, Command, Error, Handler, Identity, Response, Table, Units};

use super::Context;
use super::jobs::{JobError, JobErrorKind, SequenceJobs, resolve_paths};
use crate::runtime::shared::{ControlRequest, ProfileDoc, Refusal, Unanswered};

const DEG: f64 = 180.0 / std::f64::consts::PI;

/// One client's session: the profile it is building and the server's context.
pub(crate) struct Session {
    ctx: Arc<Context>,
    steps: Vec<Segment>,
    repeat: bool,
    /// The client is on loopback (`SEQuence:RUN` takes any path from it when no
    /// `sequence_root` is set).
    loopback: bool,
}

impl Session {
    pub(crate) fn new(ctx: Arc<Context>, loopback: bool) -> Self {
        Session {
            ctx,
            steps: Vec::new(),
            repeat: false,
            loopback,
        }
    }

    /// The sequence runner, or -200 when the service was started without one.
    fn jobs(&self, header: &str) -> Result<&dyn SequenceJobs, Error> {
        self.ctx.sequences.as_deref().ok_or_else(|| {
            Error::new(
                Code::EXECUTION_ERROR,
                format!(
                    "{header}: this service runs no sequences (it was started without a \
                     sequence runner; `ratebench run` has one)"
                ),
            )
        })
    }

    /// The control limits, in the units on the wire.
    fn max_rate_deg(&self) -> f64 {
        self.ctx.control.max_rate_rad_s * DEG
    }

    fn max_accel_deg(&self) -> f64 {
        self.ctx.control.max_accel_rad_s2 * DEG
    }

    /// A profile in degrees, checked as `POST /profile` checks one: `Profile::validate`
    /// (-222 naming the segment and key) and `controller::check_limits` (-222 naming the
    /// limit's key). Returns it in rad.
    fn checked(
        &self,
        header: &str,
        segments: Vec<Segment>,
        repeat: bool,
    ) -> Result<Profile, Error> {
        if segments.len() > self.ctx.max_segments {
            return Err(Error::new(
                Code::TOO_MUCH_DATA,
                format!(
                    "{header}: {} steps, above service.max_profile_segments = {}",
                    segments.len(),
                    self.ctx.max_segments
                ),
            ));
        }
        let p = Profile {
            unit: AngleUnit::Deg,
            repeat,
            segments,
        };
        let p = p
            .validate(header)
            .map_err(|e| Error::new(Code::DATA_OUT_OF_RANGE, e.to_string()))?;
        crate::controller::check_limits(&self.ctx.control, &p)
            .map_err(|e| Error::new(Code::DATA_OUT_OF_RANGE, format!("{header}: {e}")))?;
        Ok(p)
    }

    /// Sends `request` to the control loop and waits for its answer (within a cycle): a
    /// refusal (a latched quick stop, shutdown) is -221 with the loop's reason; no answer
    /// within [`super::ANSWER_TIMEOUT`] is -200.
    fn submit(&self, header: &str, request: ControlRequest) -> Result<(), Error> {
        let refused = |r: Refusal| {
            let hint = match r {
                Refusal::Stopping => "",
                // The loop's reason names the HTTP API's reset.
                Refusal::Latched(_)
                | Refusal::Holding { .. }
                | Refusal::DriveFault(_)
                | Refusal::FaultStays { .. } => " (over SCPI: STOP:RESet)",
            };
            Error::new(
                Code::SETTINGS_CONFLICT,
                format!("{header} refused: {r}{hint}"),
            )
        };
        let shared = &self.ctx.shared;
        let got = self
            .ctx
            .runtime
            .block_on(shared.submit(request, super::ANSWER_TIMEOUT));
        match got {
            Ok(()) => Ok(()),
            Err(Unanswered::Refused(r)) => Err(refused(r)),
            Err(e @ Unanswered::Timeout(_)) => {
                Err(Error::new(Code::EXECUTION_ERROR, format!("{header}: {e}")))
            }
        }
    }

    /// Runs one segment now (the current profile is replaced).
    fn run_now(&self, header: &str, segment: Segment) -> Result<(), Error> {
        let p = self.checked(header, vec![segment], false)?;
        self.submit(header, ProfileDoc::request(p))
    }

    /// Adds a step to the session's profile, after checking it alone (so a step beyond a
    /// limit is refused where it is sent, not at `PROFile:RUN`).
    fn add_step(&mut self, header: &str, step: Segment) -> Result<(), Error> {
        if self.steps.len() >= self.ctx.max_segments {
            return Err(Error::new(
                Code::TOO_MUCH_DATA,
                format!(
                    "{header}: the profile already has service.max_profile_segments = {} steps",
                    self.ctx.max_segments
                ),
            ));
        }
        self.checked(header, vec![step.clone()], false)?;
        self.steps.push(step);
        Ok(())
    }
}

impl Handler for Session {
    fn identity(&self) -> Identity<'_> {
        Identity {
            manufacturer: "ratebench",
            model: &self.ctx.model,
            serial: &self.ctx.serial,
            firmware: env!("CARGO_PKG_VERSION"),
        }
    }

    /// `*RST`: the session's profile is cleared and the table ramps to rest under the
    /// acceleration limit (a controlled stop); a latched quick stop stays latched.
    fn reset(&mut self) -> Result<(), Error> {
        self.steps.clear();
        self.repeat = false;
        self.submit("*RST", ControlRequest::Stop { quick: false })
    }

    fn authenticate(&mut self, token: &str) -> bool {
        self.ctx.token_matches(token)
    }

    /// OPER while a profile step other than a hold runs, QUES while a quick stop is latched
    /// or no fused rate is known.
    fn status_bits(&self) -> u8 {
        let s = self.ctx.shared.status();
        let mut bits = 0;
        if state(&s) == "RUNNING" {
            bits |= stb::OPER;
        }
        if s.quick_stop.is_some() || s.rate_rad_s.is_none() {
            bits |= stb::QUES;
        }
        bits
    }
}

/// The table's state as one word (see `docs/scpi.md`).
fn state(s: &crate::Status) -> &'static str {
    if s.stopping {
        "SHUTDOWN"
    } else if s.quick_stop.is_some() {
        "QSTOP"
    } else if !s.armed {
        "ARMING"
    } else {
        match (s.profile.segment, s.profile.kind) {
            (None, _) | (_, Some("hold")) => "IDLE",
            _ => "RUNNING",
        }
    }
}

/// A response value in the wire's unit, SCPI's NaN (9.91E37) when unknown.
fn deg(v: Option<f64>) -> f64 {
    v.map_or(f64::NAN, |v| v * DEG)
}

fn optional_time(a: &Args<'_, '_>, i: usize) -> Result<Option<f64>, Error> {
    if a.len() > i {
        Ok(Some(a.number_in(i, &Units::TIME, 0.0..=1e9)?))
    } else {
        Ok(None)
    }
}

fn set_rate(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(1, 2)?;
    let max = s.max_rate_deg();
    let rate = a.number_in(0, &Units::RATE, -max..=max)?;
    let accel = if a.len() > 1 {
        a.number_in(1, &Units::ACCELERATION, 0.0..=s.max_accel_deg())?
    } else {
        s.max_accel_deg()
    };
    s.run_now(
        a.header(),
        Segment::Ramp {
            rate,
            accel,
            duration: None,
        },
    )
}

fn rate_reference(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.float(s.ctx.shared.status().reference_rad_s * DEG);
    Ok(())
}

fn measure_rate(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    let st = s.ctx.shared.status();
    r.float(deg(st.rate_rad_s)).float(deg(st.uncertainty_rad_s));
    Ok(())
}

fn measure_age(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.float(s.ctx.shared.status().estimate_age_s.unwrap_or(f64::NAN));
    Ok(())
}

fn position(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.float(deg(s.ctx.shared.status().angle_rad));
    Ok(())
}

/// `MOVE <angle>[,<rate>[,<accel>]]` and `PROFile:STEP:MOVE`'s parameters.
fn move_segment(s: &Session, a: &Args<'_, '_>) -> Result<Segment, Error> {
    a.count(1, 3)?;
    let limit = s.ctx.control.max_angle_rad * DEG;
    let angle = a.number_in(0, &Units::ANGLE, -limit..=limit)?;
    let max_rate = match a.len() {
        1 => s.max_rate_deg(),
        _ => a.number_in(1, &Units::RATE, 0.0..=s.max_rate_deg())?,
    };
    let accel = match a.len() {
        3 => a.number_in(2, &Units::ACCELERATION, 0.0..=s.max_accel_deg())?,
        _ => s.max_accel_deg(),
    };
    Ok(Segment::MoveTo {
        angle,
        max_rate,
        accel,
    })
}

fn move_to(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    let seg = move_segment(s, a)?;
    s.run_now(a.header(), seg)
}

fn step_move(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    let seg = move_segment(s, a)?;
    s.add_step(a.header(), seg)
}

fn step_hold(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 1)?;
    let duration = optional_time(a, 0)?;
    s.add_step(a.header(), Segment::Hold { duration })
}

fn step_constant(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(1, 2)?;
    let max = s.max_rate_deg();
    let rate = a.number_in(0, &Units::RATE, -max..=max)?;
    let duration = optional_time(a, 1)?;
    s.add_step(a.header(), Segment::Constant { rate, duration })
}

fn step_ramp(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(2, 3)?;
    let max = s.max_rate_deg();
    let rate = a.number_in(0, &Units::RATE, -max..=max)?;
    let accel = a.number_in(1, &Units::ACCELERATION, 0.0..=s.max_accel_deg())?;
    let duration = optional_time(a, 2)?;
    s.add_step(
        a.header(),
        Segment::Ramp {
            rate,
            accel,
            duration,
        },
    )
}

fn step_sinusoid(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(2, 4)?;
    let max = s.max_rate_deg();
    let amplitude = a.number_in(0, &Units::RATE, -max..=max)?;
    let frequency_hz = a.number_in(1, &Units::NONE, 0.0..=1e3)?;
    let offset = match a.len() {
        2 => 0.0,
        _ => a.number_in(2, &Units::RATE, -max..=max)?,
    };
    let duration = optional_time(a, 3)?;
    s.add_step(
        a.header(),
        Segment::Sinusoid {
            amplitude,
            frequency_hz,
            phase: 0.0,
            offset,
            duration,
        },
    )
}

fn step_count(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.int(s.steps.len() as i64);
    Ok(())
}

fn profile_clear(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    s.steps.clear();
    Ok(())
}

fn profile_repeat(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(1, 1)?;
    s.repeat = a.boolean(0)?;
    Ok(())
}

fn profile_repeat_query(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.boolean(s.repeat);
    Ok(())
}

fn profile_run(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    if s.steps.is_empty() {
        return Err(Error::new(
            Code::SETTINGS_CONFLICT,
            format!(
                "{}: the profile has no steps (PROFile:STEP:...)",
                a.header()
            ),
        ));
    }
    let p = s.checked(a.header(), s.steps.clone(), s.repeat)?;
    s.submit(a.header(), ProfileDoc::request(p))
}

fn profile_segment(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    let st = s.ctx.shared.status();
    let k = st.profile.segment.map_or(0, |i| i as i64 + 1);
    r.int(k).int(st.profile.segments as i64);
    Ok(())
}

fn stop(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    s.submit(a.header(), ControlRequest::Stop { quick: false })
}

fn quick_stop(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    s.submit(a.header(), ControlRequest::Stop { quick: true })
}

fn stop_reset(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    s.submit(a.header(), ControlRequest::Reset)
}

fn state_query(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.chars(state(&s.ctx.shared.status()));
    Ok(())
}

fn state_reason(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    let st = s.ctx.shared.status();
    r.string(st.quick_stop.map_or("", |q| q.label()));
    Ok(())
}

fn state_drive(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.string(s.ctx.shared.status().drive_state);
    Ok(())
}

/// A refusal of the sequence runner as an SCPI error (`docs/scpi.md`, "Sequences").
fn job_error(header: &str, e: JobError) -> Error {
    let code = match e.kind {
        JobErrorKind::Busy => Code::INIT_IGNORED,
        JobErrorKind::NotRunning => Code::SETTINGS_CONFLICT,
        JobErrorKind::NotFound => Code::FILE_NAME_NOT_FOUND,
        JobErrorKind::BadPath => Code::FILE_NAME_ERROR,
        JobErrorKind::BadSequence => Code::ILLEGAL_PARAMETER_VALUE,
        JobErrorKind::Limits => Code::DATA_OUT_OF_RANGE,
        JobErrorKind::Other => Code::EXECUTION_ERROR,
    };
    // One line, single-spaced (a TOML error's caret diagram spans several lines).
    let message = e.message.split_whitespace().collect::<Vec<_>>().join(" ");
    Error::new(code, format!("{header}: {message}"))
}

/// `SEQuence:RUN "<sequence file>","<output folder>"`.
fn sequence_run(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(2, 2)?;
    let header = a.header();
    let (seq, out) = (a.string(0)?, a.string(1)?);
    let jobs = s.jobs(header)?;
    let st = s.ctx.shared.status();
    if st.stopping || st.quick_stop.is_some() {
        return Err(Error::new(
            Code::SETTINGS_CONFLICT,
            format!(
                "{header} refused: {} (over SCPI: STOP:RESet)",
                match st.quick_stop {
                    Some(q) => format!("a quick stop ({}) is latched", q.label()),
                    None => "the service is shutting down".into(),
                }
            ),
        ));
    }
    let (seq, out) = resolve_paths(s.ctx.sequence_root.as_deref(), s.loopback, seq, out)
        .map_err(|e| job_error(header, e))?;
    jobs.start(&seq, &out).map_err(|e| job_error(header, e))
}

/// `SEQuence:STATus?`: `<state>,<step>,<steps>,<left s>,<SF>,<SF u>`.
fn sequence_status(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    let st = s.jobs(a.header())?.status();
    let res = st.results;
    r.chars(st.state.word())
        .int(st.step as i64)
        .int(st.steps as i64)
        .float(st.left_s.unwrap_or(f64::NAN))
        .float(res.map_or(f64::NAN, |x| x.scale_factor))
        .float(res.map_or(f64::NAN, |x| x.scale_factor_u));
    Ok(())
}

/// `SEQuence:STATus:REASon?`: why the last sequence failed or was aborted.
fn sequence_reason(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.string(&s.jobs(a.header())?.status().reason);
    Ok(())
}

/// `SEQuence:OUTPut?`: the output folder of the running or last sequence.
fn sequence_output(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    let out = s.jobs(a.header())?.status().output;
    r.string(&out.map(|p| p.display().to_string()).unwrap_or_default());
    Ok(())
}

/// `SEQuence:RESult?`: `<SF>,<SF u>,<bias>,<bias u>,<nonlinearity ppm>,<asymmetry ppm>,
/// <asymmetry u ppm>`, each 9.91E37 when unknown.
fn sequence_result(s: &mut Session, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    let res = s.jobs(a.header())?.status().results;
    let v = |o: Option<f64>| o.unwrap_or(f64::NAN);
    r.float(v(res.map(|x| x.scale_factor)))
        .float(v(res.map(|x| x.scale_factor_u)))
        .float(v(res.map(|x| x.bias)))
        .float(v(res.map(|x| x.bias_u)))
        .float(v(res.map(|x| x.nonlinearity_ppm)))
        .float(v(res.and_then(|x| x.asymmetry_ppm)))
        .float(v(res.and_then(|x| x.asymmetry_u_ppm)));
    Ok(())
}

/// `SEQuence:ABORt`: ends the running sequence (the table to rest and held).
fn sequence_abort(s: &mut Session, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    let header = a.header();
    s.jobs(header)?.abort().map_err(|e| job_error(header, e))
}

/// The command table (`docs/scpi.md` lists it).
pub(crate) fn table() -> Table<Session> {
    let mut t = Table::new();
    let commands = [
        Command::new("[SOURce]:RATE")
            .set(set_rate)
            .query(rate_reference)
            .protected(),
        Command::new("MEASure:RATE:AGE").query(measure_age),
        Command::new("MEASure:RATE").query(measure_rate),
        Command::new("MEASure:POSition").query(position),
        Command::new("POSition").query(position),
        Command::new("MOVE[:ABSolute]").set(move_to).protected(),
        Command::new("PROFile:STEP:HOLD").set(step_hold),
        Command::new("PROFile:STEP:CONStant").set(step_constant),
        Command::new("PROFile:STEP:RAMP").set(step_ramp),
        Command::new("PROFile:STEP:SINusoid").set(step_sinusoid),
        Command::new("PROFile:STEP:MOVE").set(step_move),
        Command::new("PROFile:STEP:COUNt").query(step_count),
        Command::new("PROFile:CLEar").set(profile_clear),
        Command::new("PROFile:REPeat")
            .set(profile_repeat)
            .query(profile_repeat_query),
        Command::new("PROFile:RUN").set(profile_run).protected(),
        Command::new("PROFile:SEGMent").query(profile_segment),
        Command::new("STOP:QUICk").set(quick_stop).protected(),
        Command::new("STOP:RESet").set(stop_reset).protected(),
        Command::new("STOP[:IMMediate]").set(stop).protected(),
        Command::new("STATe:REASon").query(state_reason),
        Command::new("STATe:DRIVe").query(state_drive),
        Command::new("STATe").query(state_query),
        Command::new("SEQuence:RUN").set(sequence_run).protected(),
        Command::new("SEQuence:ABORt")
            .set(sequence_abort)
            .protected(),
        Command::new("SEQuence:STATus:REASon").query(sequence_reason),
        Command::new("SEQuence:STATus").query(sequence_status),
        Command::new("SEQuence:OUTPut").query(sequence_output),
        Command::new("SEQuence:RESult").query(sequence_result),
    ];
    for c in commands {
        if let Err(e) = t.add(c) {
            // The patterns above are fixed; the unit test adds each and would fail first.
            tracing::error!("SCPI command table: {e}");
        }
    }
    t
}
