//! The sequence file (TOML): the steps of rate, the DUT's link and its nominal figures.
//!
//! ```toml
//! unit = "deg/s"          # unit of every rate (and accel) in this file: "deg/s" or "rad/s"
//! accel = 10.0            # table acceleration between steps, unit/s² (> 0)
//! settle_s = 5.0          # default settle time after the ramp, s (>= 0)
//! runs = 1                # the whole sequence is run this many times (repeatability), 1..=100
//! reference_correlation = 1.0  # correlation between the table's window errors, 0..=1 (see docs)
//! dut_noise = "pooled"    # DUT mean's u from the Allan curves of all steps ("pooled") or its own ("per-step")
//!
//! [dut]
//! name = "fog-1"
//! scale_factor = 1.0      # nominal output per input rate (output unit per `unit`), != 0
//! full_scale = 100.0      # full-scale input rate, `unit` (> 0); every |step rate| <= it
//! output_unit = "deg/s"   # label of the DUT's output unit in reports
//! link = { kind = "ascii", path = "/dev/ttyUSB2", baud = 115200, columns = "t,rate" }
//! # or:  { kind = "kvh", path = "/dev/ttyUSB1", baud = 921600, field = "gyro_z",
//! #        gyro_output = "rate", gyro_angle_unit = "deg", sample_rate_hz = 1000.0 }
//! # or:  { kind = "canopen-tpdo", node = 0x30, tpdo = 1,     # cob_id = 0x1B0, length = 4
//! #        rate = { byte_offset = 0, type = "f32", scale = 1.0 } }
//!
//! [[step]]
//! rate = 10.0             # unit, either sign
//! dwell_turns = 2         # a whole number of turns >= 1 (the rate must be non-zero) ...
//! [[step]]
//! rate = 0.0
//! dwell_s = 30.0          # ... or a time, s (> 0); exactly one of the two
//! settle_s = 10.0         # this step's settle time (default: the file's)
//! ```
//!
//! [`Sequence::from_toml`] parses (unknown keys refused) and validates; a bad value is refused
//! with the step, the key, the value and what is allowed, e.g.
//! `sequence step 3: dwell_turns = 0.5: must be a whole number >= 1`. After validation every
//! rate is in rad/s ([`Step::rate_rad_s`]); the file's unit is kept for reports.

use std::f64::consts::{PI, TAU};

use ratebench_core::profile::{Profile, Segment};
use serde::{Deserialize, Serialize};

use crate::SequenceError;

/// Unit of the rates in a sequence file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
pub enum SeqUnit {
    /// Degrees per second (default).
    #[default]
    #[serde(rename = "deg/s")]
    DegPerS,
    /// Radians per second.
    #[serde(rename = "rad/s")]
    RadPerS,
}

impl SeqUnit {
    /// rad/s per unit.
    pub fn to_rad_s(self) -> f64 {
        match self {
            SeqUnit::DegPerS => PI / 180.0,
            SeqUnit::RadPerS => 1.0,
        }
    }

    /// The unit's name, as in the file.
    pub fn name(self) -> &'static str {
        match self {
            SeqUnit::DegPerS => "deg/s",
            SeqUnit::RadPerS => "rad/s",
        }
    }
}

/// Whose Allan curve gives a step's DUT-mean `u`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum DutNoise {
    /// All steps' (the DUT's noise taken as independent of rate): steadier weights (default).
    #[default]
    Pooled,
    /// Each step's own.
    PerStep,
}

/// The columns of an ASCII DUT line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
pub enum AsciiColumns {
    /// `t,rate`: the DUT's time stamp (s) and its output.
    #[serde(rename = "t,rate")]
    TimeRate,
    /// `rate`: the output only; the reader stamps each line with its receive time.
    #[serde(rename = "rate")]
    Rate,
}

/// What a KVH's gyro fields carry (as the IMU is set).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum KvhGyroOutput {
    /// Rate, angle unit per s.
    #[default]
    Rate,
    /// Angle increment per sample period.
    DeltaAngle,
}

/// Angle unit of a KVH's gyro fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum KvhAngleUnit {
    /// Radians.
    #[default]
    Rad,
    /// Degrees.
    Deg,
}

/// How the service reaches the DUT and decodes its output. Configuration only: the service
/// opens the link; this crate only parses the ASCII lines ([`crate::ascii`]).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum DutLink {
    /// A KVH IMU (1750/1775 formats A/B) on a serial port; one gyro field is the DUT.
    Kvh {
        /// Serial device path.
        path: String,
        /// Baud rate, bit/s.
        #[serde(default = "default_kvh_baud")]
        baud: u32,
        /// The gyro field that is the DUT (`gyro_x`, `gyro_y`, `gyro_z`).
        #[serde(default = "default_kvh_field")]
        field: ratebench_kvh::Field,
        /// Rate or delta angle.
        #[serde(default)]
        gyro_output: KvhGyroOutput,
        /// Angle unit of the gyro fields.
        #[serde(default)]
        gyro_angle_unit: KvhAngleUnit,
        /// The IMU's data rate, Hz (for delta angles), > 0.
        #[serde(default = "default_kvh_rate")]
        sample_rate_hz: f64,
    },
    /// A CANopen node's TPDO on the bench's CAN bus; one field carries the DUT's output,
    /// `raw * scale + offset` in the DUT's output unit.
    CanopenTpdo {
        /// Node-ID, 1..=127, none of the bench's own nodes.
        node: u8,
        /// TPDO number, 1..=4.
        #[serde(default = "default_tpdo")]
        tpdo: u8,
        /// The TPDO's COB-ID, when the DUT does not use its predefined one
        /// (0x180 + 0x100·(tpdo − 1) + node): 0x181..=0x57F, as CiA 301 allots to PDOs.
        #[serde(default)]
        cob_id: Option<u16>,
        /// The TPDO's data length, bytes (1..=8, at least the field's end): a frame of
        /// another length is refused. Without it, a frame too short for the field is.
        #[serde(default)]
        length: Option<u8>,
        /// Where the output sits in the PDO.
        rate: ratebench_canopen::accel::FieldLayout,
    },
    /// A plain ASCII line stream on a serial port, `t,rate` or `rate` per line.
    Ascii {
        /// Serial device path.
        path: String,
        /// Baud rate, bit/s.
        #[serde(default = "default_ascii_baud")]
        baud: u32,
        /// The columns of a line.
        columns: AsciiColumns,
    },
}

impl DutLink {
    /// The COB-ID of a `canopen-tpdo` link's TPDO: the configured `cob_id`, or the
    /// predefined one, 0x180 + 0x100·(tpdo − 1) + node (`None` for a serial link).
    pub fn tpdo_cob_id(&self) -> Option<u16> {
        match self {
            DutLink::CanopenTpdo {
                node, tpdo, cob_id, ..
            } => {
                Some(cob_id.unwrap_or(
                    0x180 + 0x100 * u16::from(tpdo.saturating_sub(1)) + u16::from(*node),
                ))
            }
            _ => None,
        }
    }
}

fn default_kvh_baud() -> u32 {
    921_600
}
fn default_kvh_field() -> ratebench_kvh::Field {
    ratebench_kvh::Field::GyroZ
}
fn default_kvh_rate() -> f64 {
    1000.0
}
fn default_tpdo() -> u8 {
    1
}
fn default_ascii_baud() -> u32 {
    115_200
}

/// `[dut]`: the device under test.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dut {
    /// Name in reports.
    #[serde(default = "default_dut_name")]
    pub name: String,
    /// Nominal scale factor: output unit per input rate unit (the file's `unit`), != 0.
    pub scale_factor: f64,
    /// Full-scale input rate, in the file's unit (> 0).
    pub full_scale: f64,
    /// Label of the output unit in reports.
    #[serde(default = "default_output_unit")]
    pub output_unit: String,
    /// The link and its decoding.
    pub link: DutLink,
}

fn default_dut_name() -> String {
    "dut".to_string()
}
fn default_output_unit() -> String {
    "output".to_string()
}

/// How long a step dwells.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum Dwell {
    /// A whole number of turns (>= 1).
    Turns(u32),
    /// A time, s.
    Seconds(f64),
}

/// One step as written in the file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct StepRaw {
    rate: f64,
    #[serde(default)]
    settle_s: Option<f64>,
    #[serde(default)]
    dwell_turns: Option<f64>,
    #[serde(default)]
    dwell_s: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct SequenceRaw {
    #[serde(default)]
    unit: SeqUnit,
    accel: f64,
    #[serde(default = "default_settle")]
    settle_s: f64,
    #[serde(default = "default_runs")]
    runs: u32,
    #[serde(default = "default_correlation")]
    reference_correlation: f64,
    #[serde(default)]
    dut_noise: DutNoise,
    dut: Dut,
    #[serde(rename = "step", default)]
    steps: Vec<StepRaw>,
}

fn default_settle() -> f64 {
    5.0
}
fn default_runs() -> u32 {
    1
}
fn default_correlation() -> f64 {
    1.0
}

/// One validated step, rates in rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Step {
    /// The rate, in the file's unit (for reports).
    pub rate: f64,
    /// The rate, rad/s.
    pub rate_rad_s: f64,
    /// Settle time after the ramp, s.
    pub settle_s: f64,
    /// The dwell.
    pub dwell: Dwell,
}

impl Step {
    /// The dwell's length, s: turns × 2π / |rate|, or the seconds.
    pub fn dwell_seconds(&self) -> f64 {
        match self.dwell {
            Dwell::Turns(n) => f64::from(n) * TAU / self.rate_rad_s.abs(),
            Dwell::Seconds(s) => s,
        }
    }
}

/// A validated sequence. Rates of the steps are in rad/s ([`Step::rate_rad_s`]) and in the
/// file's unit ([`Step::rate`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// The file's rate unit.
    pub unit: SeqUnit,
    /// Table acceleration between steps, rad/s².
    pub accel_rad_s2: f64,
    /// How many times the steps are run.
    pub runs: u32,
    /// Correlation `ρ` between the errors of the table's windows within one dwell, 0..=1.
    pub reference_correlation: f64,
    /// Whose Allan curve gives a step's DUT-mean `u`.
    pub dut_noise: DutNoise,
    /// The DUT.
    pub dut: Dut,
    /// The steps, in order.
    pub steps: Vec<Step>,
}

/// Where a step is in the profile that [`Sequence::to_profile`] builds, and when (from the
/// profile's start, if every ramp takes its nominal time).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepTiming {
    /// Run, 0-based.
    pub run: u32,
    /// Step, 0-based.
    pub step: usize,
    /// Index of the step's segment in the profile.
    pub segment: usize,
    /// Start of the ramp to the step's rate, s.
    pub start_s: f64,
    /// Start of the dwell (after ramp and settle), s.
    pub dwell_start_s: f64,
    /// End of the dwell, s.
    pub dwell_end_s: f64,
}

/// The longest sequence accepted: 100 steps × 100 runs.
pub const MAX_STEPS: usize = 100;

impl Sequence {
    /// Parses and validates a sequence file's text; `file` names it in errors.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, SequenceError> {
        let raw: SequenceRaw = toml::from_str(text).map_err(|e| SequenceError::Parse {
            file: file.to_string(),
            message: e.to_string(),
        })?;
        raw.validate(file)
    }

    /// Reads and validates a sequence file.
    pub fn load(path: &std::path::Path) -> Result<Self, SequenceError> {
        let text = std::fs::read_to_string(path).map_err(|e| SequenceError::Io {
            file: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The profile that runs the sequence (rad): per step and run, one `ramp` segment to the
    /// step's rate at the file's `accel`, lasting ramp + settle + dwell; a final `hold`. The
    /// dwell's data are taken from [`StepTiming::dwell_start_s`] on: the ramp takes
    /// |Δrate| / accel when the controller follows the profile.
    pub fn to_profile(&self) -> (Profile, Vec<StepTiming>) {
        let mut segments = Vec::new();
        let mut timings = Vec::new();
        let mut t = 0.0;
        let mut prev = 0.0;
        for run in 0..self.runs {
            for (k, s) in self.steps.iter().enumerate() {
                let ramp = (s.rate_rad_s - prev).abs() / self.accel_rad_s2;
                let dwell = s.dwell_seconds();
                let duration =
                    (ramp + s.settle_s + dwell).max(ratebench_core::profile::MIN_SEGMENT_S);
                timings.push(StepTiming {
                    run,
                    step: k,
                    segment: segments.len(),
                    start_s: t,
                    dwell_start_s: t + ramp + s.settle_s,
                    dwell_end_s: t + ramp + s.settle_s + dwell,
                });
                segments.push(Segment::Ramp {
                    rate: s.rate_rad_s,
                    accel: self.accel_rad_s2,
                    duration: Some(duration),
                });
                t += duration;
                prev = s.rate_rad_s;
            }
        }
        let stop = prev.abs() / self.accel_rad_s2;
        segments.push(Segment::Ramp {
            rate: 0.0,
            accel: self.accel_rad_s2,
            duration: Some(stop.max(ratebench_core::profile::MIN_SEGMENT_S)),
        });
        let profile = Profile {
            unit: ratebench_core::profile::AngleUnit::Rad,
            repeat: false,
            segments,
        };
        (profile, timings)
    }

    /// The expected duration of the whole sequence, s, including the final ramp to rest.
    pub fn expected_duration_s(&self) -> f64 {
        let (p, _) = self.to_profile();
        p.segments
            .iter()
            .map(|s| match s {
                Segment::Ramp {
                    duration: Some(d), ..
                } => *d,
                _ => 0.0,
            })
            .sum()
    }

    /// Progress at time `elapsed_s` from the start: (step number 1-based over all runs, the
    /// number of steps over all runs, time left s). For "step k of n, time left".
    pub fn progress(&self, elapsed_s: f64) -> (usize, usize, f64) {
        let (_, timings) = self.to_profile();
        let total = self.expected_duration_s();
        let n = timings.len();
        let k = timings
            .iter()
            .rposition(|t| t.start_s <= elapsed_s)
            .map_or(1, |i| i + 1);
        (k, n, (total - elapsed_s).max(0.0))
    }
}

impl SequenceRaw {
    fn validate(self, file: &str) -> Result<Sequence, SequenceError> {
        let bad = |key: String, value: String, allowed: &str| SequenceError::Invalid {
            file: file.to_string(),
            key,
            value,
            allowed: allowed.to_string(),
        };
        let k = self.unit.to_rad_s();
        if !(self.accel.is_finite() && self.accel > 0.0) {
            return Err(bad(
                "accel".into(),
                self.accel.to_string(),
                "a finite number > 0",
            ));
        }
        if !(self.settle_s.is_finite() && self.settle_s >= 0.0) {
            return Err(bad(
                "settle_s".into(),
                self.settle_s.to_string(),
                "a finite number >= 0",
            ));
        }
        if !(1..=100).contains(&self.runs) {
            return Err(bad("runs".into(), self.runs.to_string(), "1..=100"));
        }
        let rho = self.reference_correlation;
        if !(rho.is_finite() && (0.0..=1.0).contains(&rho)) {
            return Err(bad(
                "reference_correlation".into(),
                rho.to_string(),
                "0..=1",
            ));
        }
        let d = &self.dut;
        if !(d.scale_factor.is_finite() && d.scale_factor != 0.0) {
            return Err(bad(
                "dut.scale_factor".into(),
                d.scale_factor.to_string(),
                "a finite, non-zero number",
            ));
        }
        if !(d.full_scale.is_finite() && d.full_scale > 0.0) {
            return Err(bad(
                "dut.full_scale".into(),
                d.full_scale.to_string(),
                "a finite number > 0",
            ));
        }
        validate_link(&d.link)
            .map_err(|(key, value, allowed)| bad(format!("dut.link.{key}"), value, &allowed))?;
        if self.steps.is_empty() {
            return Err(bad("step".into(), "[]".into(), "at least one [[step]]"));
        }
        if self.steps.len() > MAX_STEPS {
            return Err(bad(
                "step".into(),
                format!("{} steps", self.steps.len()),
                "at most 100 steps",
            ));
        }
        let mut steps = Vec::with_capacity(self.steps.len());
        for (i, s) in self.steps.iter().enumerate() {
            steps.push(s.validate(file, i + 1, self.settle_s, d.full_scale, k)?);
        }
        Ok(Sequence {
            unit: self.unit,
            accel_rad_s2: self.accel * k,
            runs: self.runs,
            reference_correlation: rho,
            dut_noise: self.dut_noise,
            dut: self.dut,
            steps,
        })
    }
}

impl StepRaw {
    /// Checks step `n` (1-based); `settle_default` s, `full_scale` and `k` (rad/s per unit)
    /// from the file.
    fn validate(
        &self,
        file: &str,
        n: usize,
        settle_default: f64,
        full_scale: f64,
        k: f64,
    ) -> Result<Step, SequenceError> {
        let s = self;
        let sbad = |key: &str, value: String, allowed: &str| SequenceError::Step {
            file: file.to_string(),
            step: n,
            key: key.to_string(),
            value,
            allowed: allowed.to_string(),
        };
        if !s.rate.is_finite() || s.rate.abs() > full_scale {
            return Err(sbad(
                "rate",
                s.rate.to_string(),
                &format!("a finite rate within dut.full_scale = ±{}", full_scale),
            ));
        }
        let settle = s.settle_s.unwrap_or(settle_default);
        if !(settle.is_finite() && settle >= 0.0) {
            return Err(sbad("settle_s", settle.to_string(), "a finite number >= 0"));
        }
        let dwell = match (s.dwell_turns, s.dwell_s) {
            (Some(_), Some(_)) | (None, None) => {
                return Err(sbad(
                    "dwell_turns",
                    format!("{:?}, dwell_s = {:?}", s.dwell_turns, s.dwell_s),
                    "given alone: exactly one of dwell_turns and dwell_s per step",
                ));
            }
            (Some(t), None) => {
                if !(t.is_finite() && t >= 1.0 && t.fract() == 0.0 && t <= 1e6) {
                    return Err(sbad(
                        "dwell_turns",
                        t.to_string(),
                        "a whole number >= 1 (at most 1e6)",
                    ));
                }
                if s.rate == 0.0 {
                    return Err(sbad(
                        "dwell_turns",
                        t.to_string(),
                        "used with a non-zero rate (at rate 0, give dwell_s)",
                    ));
                }
                Dwell::Turns(t as u32)
            }
            (None, Some(sec)) => {
                if !(sec.is_finite() && sec > 0.0) {
                    return Err(sbad("dwell_s", sec.to_string(), "a finite number > 0"));
                }
                Dwell::Seconds(sec)
            }
        };
        Ok(Step {
            rate: s.rate,
            rate_rad_s: s.rate * k,
            settle_s: settle,
            dwell,
        })
    }
}

fn validate_link(link: &DutLink) -> Result<(), (String, String, String)> {
    let e = |k: &str, v: String, a: &str| Err((k.to_string(), v, a.to_string()));
    match link {
        DutLink::Kvh {
            path,
            baud,
            field,
            sample_rate_hz,
            ..
        } => {
            if path.is_empty() {
                return e("path", "\"\"".into(), "a serial device path");
            }
            if *baud == 0 {
                return e("baud", "0".into(), "a baud rate > 0");
            }
            if !matches!(
                field,
                ratebench_kvh::Field::GyroX
                    | ratebench_kvh::Field::GyroY
                    | ratebench_kvh::Field::GyroZ
            ) {
                return e("field", field.name().into(), "gyro_x, gyro_y or gyro_z");
            }
            if !(sample_rate_hz.is_finite() && *sample_rate_hz > 0.0) {
                return e(
                    "sample_rate_hz",
                    sample_rate_hz.to_string(),
                    "a finite number > 0",
                );
            }
        }
        DutLink::CanopenTpdo {
            node,
            tpdo,
            cob_id,
            length,
            rate,
        } => {
            if !(1..=127).contains(node) {
                return e("node", node.to_string(), "1..=127");
            }
            if !(1..=4).contains(tpdo) {
                return e("tpdo", tpdo.to_string(), "1..=4");
            }
            if let Some(id) = cob_id
                && !(0x181..=0x57F).contains(id)
            {
                return e(
                    "cob_id",
                    format!("{id:#05x}"),
                    "0x181..=0x57F (the COB-IDs CiA 301 allots to PDOs)",
                );
            }
            let end = usize::from(rate.byte_offset) + rate.kind.size();
            if let Some(n) = length
                && !(end.max(1)..=8).contains(&usize::from(*n))
            {
                return e(
                    "length",
                    n.to_string(),
                    &format!("{end}..=8 (the field `rate` ends at byte {end})"),
                );
            }
            let end = usize::from(rate.byte_offset) + rate.kind.size();
            if end > 8 {
                return e(
                    "rate.byte_offset",
                    rate.byte_offset.to_string(),
                    &format!("0..={} for this type", 8 - rate.kind.size()),
                );
            }
            if !(rate.scale.is_finite() && rate.scale != 0.0) {
                return e(
                    "rate.scale",
                    rate.scale.to_string(),
                    "a finite, non-zero number",
                );
            }
            if !rate.offset.is_finite() {
                return e("rate.offset", rate.offset.to_string(), "a finite number");
            }
        }
        DutLink::Ascii { path, baud, .. } => {
            if path.is_empty() {
                return e("path", "\"\"".into(), "a serial device path");
            }
            if *baud == 0 {
                return e("baud", "0".into(), "a baud rate > 0");
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_link(link: &str) -> Result<Sequence, SequenceError> {
        let text = format!(
            "accel = 10.0\n[dut]\nscale_factor = 1.0\nfull_scale = 100.0\nlink = {link}\n\
             [[step]]\nrate = 10.0\ndwell_turns = 1\n"
        );
        Sequence::from_toml(&text, "seq.toml")
    }

    #[test]
    fn a_canopen_link_has_its_predefined_or_its_configured_cob_id() {
        let rate = "rate = { byte_offset = 0, type = \"f32\", scale = 1.0 }";
        let s = with_link(&format!(
            "{{ kind = \"canopen-tpdo\", node = 0x30, {rate} }}"
        ))
        .unwrap();
        assert_eq!(s.dut.link.tpdo_cob_id(), Some(0x1B0));
        let s = with_link(&format!(
            "{{ kind = \"canopen-tpdo\", node = 0x30, tpdo = 3, {rate} }}"
        ))
        .unwrap();
        assert_eq!(s.dut.link.tpdo_cob_id(), Some(0x3B0));
        let s = with_link(&format!(
            "{{ kind = \"canopen-tpdo\", node = 0x30, cob_id = 0x2F0, length = 8, {rate} }}"
        ))
        .unwrap();
        assert_eq!(s.dut.link.tpdo_cob_id(), Some(0x2F0));
        for (link, want) in [
            (
                format!("{{ kind = \"canopen-tpdo\", node = 128, {rate} }}"),
                "dut.link.node = 128: must be 1..=127",
            ),
            (
                format!("{{ kind = \"canopen-tpdo\", node = 1, cob_id = 0x80, {rate} }}"),
                "dut.link.cob_id = 0x080",
            ),
            (
                format!("{{ kind = \"canopen-tpdo\", node = 1, length = 3, {rate} }}"),
                "dut.link.length = 3: must be 4..=8",
            ),
            (
                "{ kind = \"canopen-tpdo\", node = 1, rate = { byte_offset = 7, type = \"i16\", \
                 scale = 1.0 } }"
                    .to_string(),
                "dut.link.rate.byte_offset = 7: must be 0..=6",
            ),
        ] {
            let e = with_link(&link).unwrap_err().to_string();
            assert!(e.contains(want), "{link}: {e}");
        }
    }
}
