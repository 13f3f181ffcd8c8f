//! The filter's measurement updates, one row at a time.

use ratebench_core::angle::wrap_pi;
use ratebench_core::{Channel, SampleRow};

use super::{A, BC, BG, BT, E, KalmanEstimator, N, W, WindowStats};

/// Counts a channel's update in the window's statistics: `res` the update's information
/// (used), or `None` (gated out, counted in `rej`). Returns whether it was used.
fn gate_count(st: &mut WindowStats, rej: &mut u64, res: Option<f64>) -> bool {
    match res {
        Some(g) => {
            st.used += 1;
            st.info += g;
            true
        }
        None => {
            st.gated += 1;
            *rej += 1;
            false
        }
    }
}

impl KalmanEstimator {
    /// Updates the state with every channel's sample in `row`, `dt` after the previous row
    /// (in oscillator-corrected seconds).
    pub(super) fn update_row(&mut self, row: &SampleRow, dt: f64, stats: &mut [WindowStats; 4]) {
        self.update_gyro(row, stats);
        self.update_tangential(row, dt, stats);
        self.update_centripetal(row, stats);
        self.update_encoder(row, stats);
    }

    /// The gyro's update: its output against the gain times the rate plus its biases.
    fn update_gyro(&mut self, row: &SampleRow, stats: &mut [WindowStats; 4]) {
        if let (Some(y), Some(s)) = (row.gyro, self.sensors[0]) {
            let st = &mut stats[Channel::Gyro.index()];
            st.seen += 1;
            let mut h = [0.0; N];
            h[W] = s.gain;
            h[BG] = 1.0;
            let nu = y - (s.gain * self.x[W] + s.bias0 + self.x[BG]);
            let res = self.update(&h, nu, s.r);
            let st = &mut stats[Channel::Gyro.index()];
            if gate_count(st, &mut self.rejected[0], res) {
                st.sum += y;
            }
        }
    }

    /// The tangential accelerometer's update, and its trapezoid integral for the window's
    /// channel rate.
    fn update_tangential(&mut self, row: &SampleRow, dt: f64, stats: &mut [WindowStats; 4]) {
        if let (Some(a), Some(s)) = (row.accel_tangential, self.sensors[1]) {
            stats[1].seen += 1;
            self.jerk.push(row.t, a, s.gain, s.r, self.osc);
            let mut h = [0.0; N];
            h[E] = s.gain;
            h[BT] = 1.0;
            let nu = a - (s.gain * self.x[E] + s.bias0 + self.x[BT]);
            let res = self.update(&h, nu, s.r);
            self.since_tangential = 0.0;
            let st = &mut stats[1];
            if gate_count(st, &mut self.rejected[1], res) {
                // Trapezoid from the previous accepted sample (rectangle for the first).
                let (step, incr) = match self.tangential_prev {
                    Some((t0, a0)) => {
                        let h = (row.t - t0) / self.osc;
                        (h, 0.5 * (a0 + a) * h)
                    }
                    None => (dt, a * dt),
                };
                self.tangential_prev = Some((row.t, a));
                st.sum += incr;
                st.sum_dt2 += step * step;
                st.span += step;
                st.run_sum += st.sum;
                st.run_span += st.span;
            }
        }
    }

    /// The centripetal accelerometer's update (an EKF step on ω², skipped while the rate is
    /// too uncertain for the linearisation).
    fn update_centripetal(&mut self, row: &SampleRow, stats: &mut [WindowStats; 4]) {
        if let (Some(a), Some(s)) = (row.accel_centripetal, self.sensors[2]) {
            stats[2].seen += 1;
            let pww = self.p[W][W];
            if s.gain.abs() * pww > 0.1 * s.sigma {
                stats[2].skipped += 1;
            } else {
                let w = self.x[W];
                let mut h = [0.0; N];
                h[W] = 2.0 * s.gain * w;
                h[BC] = 1.0;
                let nu = a - (s.gain * (w * w + pww) + s.bias0 + self.x[BC]);
                let r = s.r + 2.0 * s.gain * s.gain * pww * pww;
                let res = self.update(&h, nu, r);
                let st = &mut stats[2];
                if gate_count(st, &mut self.rejected[2], res) {
                    st.sum += a;
                }
            }
        }
    }

    /// The encoder's update: the corrected angle, its variance widened by the time stamp's
    /// jitter read as angle: the reading's own `encoder_time_u` (its whole time uncertainty),
    /// else `time_jitter_s`.
    fn update_encoder(&mut self, row: &SampleRow, stats: &mut [WindowStats; 4]) {
        if let (Some(raw), Some(enc)) = (row.encoder, self.encoder.as_ref()) {
            stats[3].seen += 1;
            let z = enc.correct(raw);
            let w = self.x[W];
            let r = enc.r
                + match row.encoder_time_u {
                    // The reading's whole time uncertainty, in place of `time_jitter_s`;
                    // formed as (ω̂·u)² so that at rest an unbounded u adds nothing.
                    Some(u) if u.is_finite() && u >= 0.0 => (w * u).powi(2),
                    Some(_) => f64::NAN,
                    None => enc.jitter_var * w * w,
                };
            if !r.is_finite() {
                // A time uncertainty that is not finite or is negative (or one that makes the
                // variance overflow): the reading cannot be weighed, and is refused like a
                // non-finite reading (counted with the gated ones).
                stats[3].gated += 1;
                self.rejected[3] += 1;
                return;
            }
            if !self.encoder_started {
                // Diffuse angle prior: the first reading sets the angle.
                self.x[A] = z;
                for i in 0..N {
                    self.p[A][i] = 0.0;
                    self.p[i][A] = 0.0;
                }
                self.p[A][A] = r;
                self.encoder_started = true;
                let unwrapped = match self.encoder_last {
                    Some((_, prev)) => prev + wrap_pi(z - prev),
                    None => z,
                };
                self.encoder_last = Some((row.t, unwrapped));
                if self.encoder_first.is_none() {
                    self.encoder_first = Some((row.t, z));
                }
                stats[3].used += 1;
            } else {
                let mut h = [0.0; N];
                h[A] = 1.0;
                let nu = wrap_pi(z - self.x[A]);
                let res = self.update(&h, nu, r);
                if gate_count(&mut stats[3], &mut self.rejected[3], res) {
                    let (nis, hph, s) = self.last_nis;
                    self.enc_nis.push(nis, hph, s);
                    // Unwrap against the previous accepted reading.
                    let unwrapped = match self.encoder_last {
                        Some((_, prev)) => prev + wrap_pi(z - prev),
                        None => z,
                    };
                    self.encoder_last = Some((row.t, unwrapped));
                }
            }
        }
    }
}
