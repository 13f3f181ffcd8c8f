//! An example command table: the shape of a rate table's SCPI commands, on a toy device
//! that only records what it is told. The service fills its own table the same way (this
//! one is what the tests and the docs run, not the service's command set).
//!
//! | Header | Form | Parameters | Protected |
//! |---|---|---|---|
//! | `[SOURce]:RATE` | set, query | rate (°/s; `DEG/S`, `MDEG/S`, `DEG/H`, `RAD/S`, `MRAD/S`, `RPM`), ±1000 | yes |
//! | `[SOURce]:RATE?` | → rate, its u (°/s) | | |
//! | `POSition?` | → angle (°) | | |
//! | `PROFile:STEP:RATE` | set | rate, ramp time (s), hold time (s) | yes |
//! | `PROFile:STEP:MOVE` | set | angle (°), rate | yes |
//! | `PROFile:STEP:COUNt?` | → steps | | |
//! | `PROFile:CLEar` | set | | yes |
//! | `PROFile:RUN` | set | | yes |
//! | `STOP[:IMMediate]` | set | | no: a stop is never refused |
//! | `STOP:QUICk` | set | | no |
//! | `STATe?` | → `IDLE`, `RUNNING`, `STOPPED`, `QUICKSTOP` | | |
//! | `SEQuence:RUN` | set | file name (string) | yes |
//! | `SEQuence:STATus?` | → step k, steps n, seconds left | | |
//!
//! The guards a real table needs show here as errors in the queue: a rate beyond the limit
//! is -222 "Data out of range"; after `STOP` or `STOP:QUICk`, motion commands are -221
//! "Settings conflict" until `*RST` (a stop cannot be cancelled by a new command).

use crate::args::{Args, Units};
use crate::error::{Code, Error};
use crate::interp::{Command, Handler, Identity, Table};
use crate::response::Response;
use crate::status::stb;

/// The rate limit of the example, °/s.
pub const RATE_LIMIT: f64 = 1000.0;

/// One profile step of the example.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Step {
    /// Ramp to a rate (°/s) in a time (s), hold it for a time (s).
    Rate {
        /// °/s.
        rate: f64,
        /// s.
        ramp: f64,
        /// s.
        hold: f64,
    },
    /// Move to an angle (°) at a rate (°/s).
    Move {
        /// °.
        angle: f64,
        /// °/s.
        rate: f64,
    },
}

/// The example device's state.
#[derive(Debug, Clone, PartialEq)]
pub struct Bench {
    /// The commanded rate, °/s.
    pub rate: f64,
    /// The position, °.
    pub position: f64,
    /// The profile.
    pub steps: Vec<Step>,
    /// Whether the profile runs.
    pub running: bool,
    /// A stop was commanded (latched until `*RST`).
    pub stopped: bool,
    /// A quick stop was commanded (latched until `*RST`).
    pub quick_stopped: bool,
    /// The sequence started, if any.
    pub sequence: Option<String>,
    /// The token `SYSTem:AUTHenticate` accepts.
    pub token: String,
}

impl Default for Bench {
    fn default() -> Self {
        Bench {
            rate: 0.0,
            position: 0.0,
            steps: Vec::new(),
            running: false,
            stopped: false,
            quick_stopped: false,
            sequence: None,
            token: "secret".into(),
        }
    }
}

impl Bench {
    fn may_move(&self, header: &str) -> Result<(), Error> {
        if self.stopped || self.quick_stopped {
            return Err(Error::new(
                Code::SETTINGS_CONFLICT,
                format!("{header}: a stop is latched; *RST to clear it"),
            ));
        }
        Ok(())
    }
}

/// Compares in time independent of where the first difference is.
fn same(a: &str, b: &str) -> bool {
    a.len() == b.len()
        && a.bytes()
            .zip(b.bytes())
            .fold(0u8, |acc, (x, y)| acc | (x ^ y))
            == 0
}

impl Handler for Bench {
    fn identity(&self) -> Identity<'_> {
        Identity {
            manufacturer: "ratebench",
            model: "example table",
            serial: "0",
            firmware: "0.1.0",
        }
    }

    fn reset(&mut self) -> Result<(), Error> {
        let token = core::mem::take(&mut self.token);
        *self = Bench {
            token,
            ..Bench::default()
        };
        Ok(())
    }

    fn authenticate(&mut self, token: &str) -> bool {
        same(token, &self.token)
    }

    fn status_bits(&self) -> u8 {
        if self.running { stb::OPER } else { 0 }
    }
}

fn set_rate(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(1, 1)?;
    let rate = a.number_in(0, &Units::RATE, -RATE_LIMIT..=RATE_LIMIT)?;
    b.may_move(a.header())?;
    b.rate = rate;
    Ok(())
}

fn rate(b: &mut Bench, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.float(b.rate).float(1e-3);
    Ok(())
}

fn position(b: &mut Bench, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.float(b.position);
    Ok(())
}

fn step_rate(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(3, 3)?;
    let rate = a.number_in(0, &Units::RATE, -RATE_LIMIT..=RATE_LIMIT)?;
    let ramp = a.number_in(1, &Units::TIME, 0.0..=3600.0)?;
    let hold = a.number_in(2, &Units::TIME, 0.0..=86_400.0)?;
    b.steps.push(Step::Rate { rate, ramp, hold });
    Ok(())
}

fn step_move(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(2, 2)?;
    let angle = a.number_in(0, &Units::ANGLE, -1e6..=1e6)?;
    let rate = a.number_in(1, &Units::RATE, f64::MIN_POSITIVE..=RATE_LIMIT)?;
    b.steps.push(Step::Move { angle, rate });
    Ok(())
}

fn step_count(b: &mut Bench, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.int(b.steps.len() as i64);
    Ok(())
}

fn clear(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    b.steps.clear();
    Ok(())
}

fn run(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    b.may_move(a.header())?;
    if b.steps.is_empty() {
        return Err(Error::new(
            Code::SETTINGS_CONFLICT,
            format!("{}: the profile has no steps", a.header()),
        ));
    }
    b.running = true;
    Ok(())
}

fn stop(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    b.running = false;
    b.stopped = true;
    Ok(())
}

fn quick_stop(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(0, 0)?;
    b.running = false;
    b.quick_stopped = true;
    Ok(())
}

fn state(b: &mut Bench, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    r.chars(if b.quick_stopped {
        "QUICKSTOP"
    } else if b.stopped {
        "STOPPED"
    } else if b.running {
        "RUNNING"
    } else {
        "IDLE"
    });
    Ok(())
}

fn sequence_run(b: &mut Bench, a: &Args<'_, '_>) -> Result<(), Error> {
    a.count(1, 1)?;
    let file = a.string(0)?;
    b.may_move(a.header())?;
    if file.is_empty() {
        return Err(Error::new(
            Code::ILLEGAL_PARAMETER_VALUE,
            format!("{}: an empty file name", a.header()),
        ));
    }
    b.sequence = Some(file.to_string());
    b.running = true;
    Ok(())
}

fn sequence_status(b: &mut Bench, a: &Args<'_, '_>, r: &mut Response) -> Result<(), Error> {
    a.count(0, 0)?;
    let n = if b.sequence.is_some() { 4 } else { 0 };
    r.int(i64::from(b.running && n > 0)).int(n).float(0.0);
    Ok(())
}

/// The example table.
pub fn table() -> Table<Bench> {
    let mut t = Table::new();
    let commands = [
        Command::new("[SOURce]:RATE")
            .set(set_rate)
            .query(rate)
            .protected(),
        Command::new("POSition").query(position),
        Command::new("PROFile:STEP:RATE").set(step_rate).protected(),
        Command::new("PROFile:STEP:MOVE").set(step_move).protected(),
        Command::new("PROFile:STEP:COUNt").query(step_count),
        Command::new("PROFile:CLEar").set(clear).protected(),
        Command::new("PROFile:RUN").set(run).protected(),
        Command::new("STOP[:IMMediate]").set(stop),
        Command::new("STOP:QUICk").set(quick_stop),
        Command::new("STATe").query(state),
        Command::new("SEQuence:RUN").set(sequence_run).protected(),
        Command::new("SEQuence:STATus").query(sequence_status),
    ];
    for c in commands {
        // The patterns above are fixed and valid (the tests add them); a bad one would only
        // be missing from the table.
        let _ = t.add(c);
    }
    t
}
