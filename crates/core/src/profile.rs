//! Rate profiles: what the table's rate should do over time, like a commercial rate-table
//! controller's modes: hold, constant rate, ramp, sinusoid, move to a position, and sequences.
//!
//! A profile file (TOML, or the same structure as JSON for the service's `POST /profile`):
//!
//! ```toml
//! unit = "deg"        # rad (default) or deg: angles in unit, rates in unit/s, accelerations in unit/s²
//! repeat = false      # start again from the first segment after the last
//!
//! [[segment]]
//! kind = "ramp"       # from the current rate to `rate` at `accel`, then hold `rate`
//! rate = 10.0
//! accel = 5.0
//! duration = 10.0     # s, includes the ramp; absent = forever (last segment only)
//!
//! [[segment]]
//! kind = "constant"   # jump to `rate` (the controller's acceleration limit still applies)
//! rate = 0.01
//! duration = 20.0
//!
//! [[segment]]
//! kind = "sinusoid"   # offset + amplitude·sin(2π·frequency_hz·τ + phase)
//! amplitude = 5.0
//! frequency_hz = 0.5
//! phase = 0.0         # rad, whatever the unit
//! offset = 0.0
//! duration = 10.0
//!
//! [[segment]]
//! kind = "move-to"    # trapezoidal move to an absolute (unwrapped) angle, from rest
//! angle = 90.0
//! max_rate = 20.0
//! accel = 10.0
//!
//! [[segment]]
//! kind = "hold"       # rate 0
//! duration = 5.0
//! ```
//!
//! After the last segment (unless `repeat`), the setpoint is rate 0 and the profile reports
//! itself finished.

use serde::{Deserialize, Serialize};

use crate::config::{Checker, ConfigError};

/// Angle unit of a profile file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AngleUnit {
    /// Radians.
    #[default]
    Rad,
    /// Degrees.
    Deg,
}

impl AngleUnit {
    fn to_rad(self) -> f64 {
        match self {
            AngleUnit::Rad => 1.0,
            AngleUnit::Deg => std::f64::consts::PI / 180.0,
        }
    }
}

/// The shortest segment a profile may have, s: a profile is run by a loop of at most 10 kHz,
/// and shorter segments would only make a repeating profile spin through segments in one call.
pub const MIN_SEGMENT_S: f64 = 1e-3;

/// One segment of a profile.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Segment {
    /// Rate 0.
    Hold {
        /// Length, s (absent: forever).
        #[serde(default)]
        duration: Option<f64>,
    },
    /// A constant rate.
    Constant {
        /// Rate.
        rate: f64,
        /// Length, s (absent: forever).
        #[serde(default)]
        duration: Option<f64>,
    },
    /// A ramp from the current setpoint rate to `rate` at `accel`, then `rate`.
    Ramp {
        /// Final rate.
        rate: f64,
        /// Acceleration magnitude (> 0).
        accel: f64,
        /// Length including the ramp, s (absent: forever).
        #[serde(default)]
        duration: Option<f64>,
    },
    /// A sinusoidal rate.
    Sinusoid {
        /// Amplitude.
        amplitude: f64,
        /// Frequency, Hz.
        frequency_hz: f64,
        /// Phase, rad.
        #[serde(default)]
        phase: f64,
        /// Offset rate.
        #[serde(default)]
        offset: f64,
        /// Length, s (absent: forever).
        #[serde(default)]
        duration: Option<f64>,
    },
    /// A trapezoidal move from rest to an absolute angle, ending at rest. The service takes
    /// the angle as the encoder's, unwrapped over turns from the turn the table is in when it
    /// first reads the encoder.
    MoveTo {
        /// Target angle.
        angle: f64,
        /// Rate limit (> 0).
        max_rate: f64,
        /// Acceleration magnitude (> 0).
        accel: f64,
    },
}

/// A profile: a sequence of segments.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Unit of angles in the file; after [`Profile::validate`] everything is in rad.
    #[serde(default)]
    pub unit: AngleUnit,
    /// Start again after the last segment.
    #[serde(default)]
    pub repeat: bool,
    /// The segments, in order.
    #[serde(rename = "segment")]
    pub segments: Vec<Segment>,
}

impl Profile {
    /// Hold still forever.
    pub fn hold() -> Self {
        Profile::single(Segment::Hold { duration: None })
    }

    /// A constant rate (rad/s) forever.
    pub fn constant(rate: f64) -> Self {
        Profile::single(Segment::Constant {
            rate,
            duration: None,
        })
    }

    /// A move from rest to `angle` (rad) at up to `max_rate` (rad/s) and `accel` (rad/s²).
    pub fn move_to(angle: f64, max_rate: f64, accel: f64) -> Self {
        Profile::single(Segment::MoveTo {
            angle,
            max_rate,
            accel,
        })
    }

    fn single(segment: Segment) -> Self {
        Profile {
            unit: AngleUnit::Rad,
            repeat: false,
            segments: vec![segment],
        }
    }

    /// Parses a profile from TOML; `file` names it in errors. The result is in rad.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, ConfigError> {
        let p: Profile = crate::config::parse_toml(text, file)?;
        p.validate(file)
    }

    /// Reads a profile file.
    pub fn load(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = crate::config::read_file(path)?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Checks every value and converts the profile to rad; `file` names it in errors.
    pub fn validate(mut self, file: &str) -> Result<Self, ConfigError> {
        Checker::new(file, "").check(
            !self.segments.is_empty(),
            "segment",
            "[]",
            "at least one segment",
        )?;
        let k = self.unit.to_rad();
        let n = self.segments.len();
        for (i, s) in self.segments.iter_mut().enumerate() {
            let c = Checker::new(file, &format!("segment[{i}]"));
            let duration = match s {
                Segment::Hold { duration } => *duration,
                Segment::Constant { rate, duration } => {
                    c.finite("rate", *rate)?;
                    *rate *= k;
                    *duration
                }
                Segment::Ramp {
                    rate,
                    accel,
                    duration,
                } => {
                    c.finite("rate", *rate)?;
                    c.positive("accel", *accel)?;
                    *rate *= k;
                    *accel *= k;
                    *duration
                }
                Segment::Sinusoid {
                    amplitude,
                    frequency_hz,
                    phase,
                    offset,
                    duration,
                } => {
                    c.finite("amplitude", *amplitude)?;
                    c.positive("frequency_hz", *frequency_hz)?;
                    c.finite("phase", *phase)?;
                    c.finite("offset", *offset)?;
                    *amplitude *= k;
                    *offset *= k;
                    *duration
                }
                Segment::MoveTo {
                    angle,
                    max_rate,
                    accel,
                } => {
                    c.finite("angle", *angle)?;
                    c.positive("max_rate", *max_rate)?;
                    c.positive("accel", *accel)?;
                    *angle *= k;
                    *max_rate *= k;
                    *accel *= k;
                    Some(1.0)
                }
            };
            match duration {
                Some(d) => c.check(
                    d.is_finite() && d >= MIN_SEGMENT_S,
                    "duration",
                    d,
                    "a finite duration of at least 1 ms",
                )?,
                None => c.check(
                    i + 1 == n && !self.repeat,
                    "duration",
                    "(absent)",
                    "a duration on every segment but the last of a profile that does not repeat",
                )?,
            }
        }
        self.unit = AngleUnit::Rad;
        Ok(self)
    }
}

/// What the profile asks for at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// Rate, rad/s.
    pub rate: f64,
    /// Rate's derivative, rad/s² (for feedforward).
    pub accel: f64,
    /// Angle to hold, rad, where the segment asks for a position (move-to).
    pub angle: Option<f64>,
}

impl Setpoint {
    /// Rate 0, no position.
    pub const STILL: Setpoint = Setpoint {
        rate: 0.0,
        accel: 0.0,
        angle: None,
    };
}

/// Runs a validated profile: call [`ProfileRunner::setpoint`] with increasing times.
#[derive(Debug, Clone)]
pub struct ProfileRunner {
    profile: Profile,
    index: usize,
    segment_start: f64,
    start_rate: f64,
    start_angle: f64,
    last: Setpoint,
    finished: bool,
    moves: Option<Trapezoid>,
}

#[derive(Debug, Clone, Copy)]
struct Trapezoid {
    from: f64,
    sign: f64,
    accel: f64,
    v_peak: f64,
    t_acc: f64,
    t_flat: f64,
}

impl Trapezoid {
    fn new(from: f64, to: f64, max_rate: f64, accel: f64) -> Self {
        let distance = (to - from).abs();
        let sign = if to >= from { 1.0 } else { -1.0 };
        let t_full = max_rate / accel;
        let (v_peak, t_acc) = if accel * t_full * t_full >= distance {
            let t = (distance / accel).sqrt();
            (accel * t, t)
        } else {
            (max_rate, t_full)
        };
        let t_flat = if v_peak > 0.0 {
            ((distance - accel * t_acc * t_acc) / v_peak).max(0.0)
        } else {
            0.0
        };
        Trapezoid {
            from,
            sign,
            accel,
            v_peak,
            t_acc,
            t_flat,
        }
    }

    fn duration(&self) -> f64 {
        2.0 * self.t_acc + self.t_flat
    }

    fn at(&self, tau: f64) -> Setpoint {
        let (a, v, x) = if tau < self.t_acc {
            (self.accel, self.accel * tau, 0.5 * self.accel * tau * tau)
        } else if tau < self.t_acc + self.t_flat {
            let d = tau - self.t_acc;
            (
                0.0,
                self.v_peak,
                0.5 * self.accel * self.t_acc * self.t_acc + self.v_peak * d,
            )
        } else {
            let d = (tau - self.t_acc - self.t_flat).min(self.t_acc);
            let x0 = 0.5 * self.accel * self.t_acc * self.t_acc + self.v_peak * self.t_flat;
            let v = self.v_peak - self.accel * d;
            let a = if tau >= self.duration() {
                0.0
            } else {
                -self.accel
            };
            (
                a,
                v.max(0.0),
                x0 + self.v_peak * d - 0.5 * self.accel * d * d,
            )
        };
        Setpoint {
            rate: self.sign * v,
            accel: self.sign * a,
            angle: Some(self.from + self.sign * x),
        }
    }
}

impl ProfileRunner {
    /// Starts `profile` at time `t0`, from the table's current rate and (unwrapped) angle.
    pub fn new(profile: Profile, t0: f64, rate: f64, angle: f64) -> Self {
        let mut r = ProfileRunner {
            profile,
            index: 0,
            segment_start: t0,
            start_rate: rate,
            start_angle: angle,
            last: Setpoint {
                rate,
                accel: 0.0,
                angle: None,
            },
            finished: false,
            moves: None,
        };
        r.enter_segment();
        r
    }

    fn enter_segment(&mut self) {
        self.moves = match self.profile.segments.get(self.index) {
            Some(Segment::MoveTo {
                angle,
                max_rate,
                accel,
            }) => Some(Trapezoid::new(self.start_angle, *angle, *max_rate, *accel)),
            _ => None,
        };
    }

    fn duration(&self, segment: &Segment) -> Option<f64> {
        match segment {
            Segment::Hold { duration }
            | Segment::Constant { duration, .. }
            | Segment::Ramp { duration, .. }
            | Segment::Sinusoid { duration, .. } => *duration,
            Segment::MoveTo { .. } => self.moves.map(|m| m.duration()),
        }
    }

    /// Index of the running segment, `None` once finished.
    pub fn segment(&self) -> Option<usize> {
        (!self.finished).then_some(self.index)
    }

    /// The time left in the running segment at `t` (s, the clock of `t0`): `None` when the
    /// segment runs until the next profile, or the profile is finished.
    pub fn segment_time_left(&self, t: f64) -> Option<f64> {
        if self.finished {
            return None;
        }
        let d = self.duration(self.profile.segments.get(self.index)?)?;
        Some((d - (t - self.segment_start).max(0.0)).max(0.0))
    }

    /// Whether the profile has run out (it then asks for rate 0).
    pub fn is_finished(&self) -> bool {
        self.finished
    }

    /// The profile being run.
    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// The setpoint at time `t` (s, same clock as `t0`; call with non-decreasing times).
    ///
    /// A profile without segments (one that was not validated) is finished at once. A
    /// repeating profile whose every segment takes no time (a lone `move-to` the table has
    /// already reached) stays on its current segment instead of cycling without end.
    pub fn setpoint(&mut self, t: f64) -> Setpoint {
        // Segments ended within this call that took no time: a whole cycle of them means
        // time cannot move the profile on.
        let mut empty_in_a_row = 0;
        loop {
            if self.finished {
                return Setpoint::STILL;
            }
            let Some(segment) = self.profile.segments.get(self.index).cloned() else {
                self.finished = true;
                return Setpoint::STILL;
            };
            let tau = (t - self.segment_start).max(0.0);
            if let Some(d) = self.duration(&segment)
                && tau >= d
                && empty_in_a_row < self.profile.segments.len()
            {
                if d > 0.0 {
                    empty_in_a_row = 0;
                } else {
                    empty_in_a_row += 1;
                }
                let end = self.evaluate(&segment, d);
                let travelled = self.integrate(&segment, d);
                self.start_angle = end.angle.unwrap_or(self.start_angle + travelled);
                self.start_rate = end.rate;
                self.segment_start += d;
                self.index += 1;
                if self.index == self.profile.segments.len() {
                    if self.profile.repeat {
                        self.index = 0;
                    } else {
                        self.finished = true;
                    }
                }
                self.enter_segment();
                continue;
            }
            let s = self.evaluate(&segment, tau);
            self.last = s;
            return s;
        }
    }

    /// The angle travelled over the first `tau` s of a segment (rate-only segments), for the
    /// start angle of a following move.
    fn integrate(&self, segment: &Segment, tau: f64) -> f64 {
        match segment {
            Segment::Hold { .. } | Segment::MoveTo { .. } => 0.0,
            Segment::Constant { rate, .. } => rate * tau,
            Segment::Ramp { rate, accel, .. } => {
                let dv = rate - self.start_rate;
                let t_ramp = dv.abs() / accel;
                if tau <= t_ramp {
                    self.start_rate * tau + 0.5 * dv.signum() * accel * tau * tau
                } else {
                    0.5 * (self.start_rate + rate) * t_ramp + rate * (tau - t_ramp)
                }
            }
            Segment::Sinusoid {
                amplitude,
                frequency_hz,
                phase,
                offset,
                ..
            } => {
                let w = std::f64::consts::TAU * frequency_hz;
                offset * tau + amplitude / w * (phase.cos() - (w * tau + phase).cos())
            }
        }
    }

    fn evaluate(&self, segment: &Segment, tau: f64) -> Setpoint {
        match segment {
            Segment::Hold { .. } => Setpoint::STILL,
            Segment::Constant { rate, .. } => Setpoint {
                rate: *rate,
                accel: 0.0,
                angle: None,
            },
            Segment::Ramp { rate, accel, .. } => {
                let dv = rate - self.start_rate;
                let t_ramp = dv.abs() / accel;
                if tau < t_ramp {
                    Setpoint {
                        rate: self.start_rate + dv.signum() * accel * tau,
                        accel: dv.signum() * accel,
                        angle: None,
                    }
                } else {
                    Setpoint {
                        rate: *rate,
                        accel: 0.0,
                        angle: None,
                    }
                }
            }
            Segment::Sinusoid {
                amplitude,
                frequency_hz,
                phase,
                offset,
                ..
            } => {
                let w = std::f64::consts::TAU * frequency_hz;
                Setpoint {
                    rate: offset + amplitude * (w * tau + phase).sin(),
                    accel: amplitude * w * (w * tau + phase).cos(),
                    angle: None,
                }
            }
            Segment::MoveTo { .. } => match self.moves {
                Some(m) => m.at(tau),
                None => Setpoint::STILL,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_time_left_counts_down_and_is_none_for_open_segments() {
        let p = Profile {
            unit: AngleUnit::Rad,
            repeat: false,
            segments: vec![
                Segment::Constant {
                    rate: 0.1,
                    duration: Some(2.0),
                },
                Segment::Hold { duration: None },
            ],
        };
        let mut r = ProfileRunner::new(p, 1.0, 0.0, 0.0);
        r.setpoint(1.5);
        assert_eq!(r.segment_time_left(1.5), Some(1.5));
        r.setpoint(3.5);
        assert_eq!(r.segment(), Some(1));
        assert_eq!(r.segment_time_left(3.5), None);
    }

    const TEXT: &str = r#"
unit = "deg"
[[segment]]
kind = "ramp"
rate = 10.0
accel = 5.0
duration = 4.0
[[segment]]
kind = "sinusoid"
amplitude = 2.0
frequency_hz = 0.5
duration = 2.0
[[segment]]
kind = "move-to"
angle = 90.0
max_rate = 20.0
accel = 10.0
[[segment]]
kind = "hold"
duration = 1.0
"#;

    fn deg(x: f64) -> f64 {
        x.to_radians()
    }

    #[test]
    fn ramp_respects_accel_then_holds() {
        let p = Profile::from_toml(TEXT, "p.toml").unwrap();
        let mut r = ProfileRunner::new(p, 0.0, 0.0, 0.0);
        let s = r.setpoint(1.0);
        assert!((s.rate - deg(5.0)).abs() < 1e-12 && (s.accel - deg(5.0)).abs() < 1e-12);
        let s = r.setpoint(3.0);
        assert!((s.rate - deg(10.0)).abs() < 1e-12 && s.accel == 0.0);
        assert_eq!(r.segment(), Some(0));
        let s = r.setpoint(4.5);
        assert_eq!(r.segment(), Some(1));
        assert!((s.rate - deg(2.0) * (std::f64::consts::PI * 0.5).sin()).abs() < 1e-12);
    }

    #[test]
    fn move_to_reaches_the_angle_at_rest_then_finishes() {
        let p = Profile::from_toml(TEXT, "p.toml").unwrap();
        let mut r = ProfileRunner::new(p, 0.0, 0.0, 0.0);
        r.setpoint(6.0);
        assert_eq!(r.segment(), Some(2));
        // Start angle of the move: 4 s ramp (0.5·5·2² + 10·2 = 30°) + a full sine period (0°).
        let mut t = 6.0;
        let mut last = None;
        while r.segment() == Some(2) {
            let s = r.setpoint(t);
            if r.segment() == Some(2) {
                assert!(s.rate.abs() <= deg(20.0) + 1e-12);
                assert!(s.accel.abs() <= deg(10.0) + 1e-12);
                last = s.angle;
            }
            t += 0.001;
        }
        assert!((last.unwrap() - deg(90.0)).abs() < 1e-4, "{last:?}");
        // 60° at ≤20°/s, 10°/s²: 2 s up, 1 s flat, 2 s down = 5 s.
        assert!((t - 6.0 - 5.0).abs() < 0.01, "{t}");
        r.setpoint(t + 1.5);
        assert!(r.is_finished());
        assert_eq!(r.setpoint(t + 2.0), Setpoint::STILL);
    }

    #[test]
    fn a_repeating_move_to_the_current_angle_holds_instead_of_hanging() {
        // Regression: a repeating profile of one move-to ran the zero-length move again and
        // again within one `setpoint` call, for ever, once the table had reached the angle.
        let text = "repeat = true\n[[segment]]\nkind = \"move-to\"\nangle = 1.0\nmax_rate = 1.0\naccel = 1.0\n";
        let p = Profile::from_toml(text, "p.toml").unwrap();
        let mut r = ProfileRunner::new(p.clone(), 0.0, 0.0, 0.0);
        // 1 rad at 1 rad/s, 1 rad/s²: 1 s up, 1 s down.
        let s = r.setpoint(10.0);
        assert_eq!(s.rate, 0.0);
        assert!((s.angle.unwrap() - 1.0).abs() < 1e-12, "{s:?}");
        assert_eq!(r.setpoint(20.0), s);
        assert!(!r.is_finished());
        // Already there from the start.
        let mut r = ProfileRunner::new(p, 0.0, 0.0, 1.0);
        assert_eq!(r.setpoint(5.0).angle, Some(1.0));
    }

    #[test]
    fn an_unvalidated_empty_profile_is_finished_not_a_panic() {
        let p = Profile {
            unit: AngleUnit::Rad,
            repeat: true,
            segments: Vec::new(),
        };
        let mut r = ProfileRunner::new(p, 0.0, 0.5, 0.0);
        assert_eq!(r.setpoint(1.0), Setpoint::STILL);
        assert!(r.is_finished());
    }

    #[test]
    fn bad_profiles_are_refused() {
        let bad = [
            TEXT.replace("accel = 5.0", "accel = -5.0"),
            TEXT.replace("frequency_hz = 0.5", "frequency_hz = 0"),
            TEXT.replace("duration = 2.0", ""),
            TEXT.replace("kind = \"hold\"", "kind = \"spin\""),
            TEXT.replace("duration = 1.0", "duration = 1e-9"),
            "segment = []".to_string(),
        ];
        for b in bad {
            assert!(Profile::from_toml(&b, "p.toml").is_err(), "{b}");
        }
    }
}
