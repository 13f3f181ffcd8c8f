//! Numeric helpers: mean and RMS, percentiles and spreads, a sinusoid fit, unit conversion.

/// Mean and root-mean-square deviation of `e` from `target`.
pub fn mean_rms(values: &[f64], target: f64) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let mean = values.iter().sum::<f64>() / n;
    let rms = (values.iter().map(|v| (v - target).powi(2)).sum::<f64>() / n).sqrt();
    (mean, rms)
}

/// Least-squares fit of `y ≈ a·sin(ω t) + b·cos(ω t) + c`: returns (amplitude, phase, offset,
/// rms residual), with `y ≈ A·sin(ω t + φ) + c`.
pub fn fit_sinusoid(t: &[f64], y: &[f64], omega: f64) -> (f64, f64, f64, f64) {
    let mut m = [[0.0f64; 3]; 3];
    let mut v = [0.0f64; 3];
    for (&ti, &yi) in t.iter().zip(y) {
        let x = [(omega * ti).sin(), (omega * ti).cos(), 1.0];
        for ((row, vr), xr) in m.iter_mut().zip(v.iter_mut()).zip(x) {
            *vr += xr * yi;
            for (mc, xc) in row.iter_mut().zip(x) {
                *mc += xr * xc;
            }
        }
    }
    let p = solve3(m, v);
    let (a, b, c) = (p[0], p[1], p[2]);
    let n = t.len().max(1) as f64;
    let rss: f64 = t
        .iter()
        .zip(y)
        .map(|(&ti, &yi)| (yi - a * (omega * ti).sin() - b * (omega * ti).cos() - c).powi(2))
        .sum();
    (a.hypot(b), b.atan2(a), c, (rss / n).sqrt())
}

fn solve3(mut m: [[f64; 3]; 3], mut v: [f64; 3]) -> [f64; 3] {
    for col in 0..3 {
        let piv = (col..3)
            .max_by(|&a, &b| m[a][col].abs().total_cmp(&m[b][col].abs()))
            .unwrap_or(col);
        m.swap(col, piv);
        v.swap(col, piv);
        let pivot = m[col];
        let pv = v[col];
        for (r, (row, vr)) in m.iter_mut().zip(v.iter_mut()).enumerate() {
            if r != col && pivot[col] != 0.0 {
                let f = row[col] / pivot[col];
                for (x, p) in row.iter_mut().zip(pivot) {
                    *x -= f * p;
                }
                *vr -= f * pv;
            }
        }
    }
    [0, 1, 2].map(|i| {
        if m[i][i] != 0.0 {
            v[i] / m[i][i]
        } else {
            f64::NAN
        }
    })
}

/// Degrees per second in rad/s.
pub const DEG_PER_S: f64 = std::f64::consts::PI / 180.0;

/// A percentile `p` (0-100) of sorted values, by nearest rank; NaN for none.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Standard deviation and robust standard deviation (1.4826 × the median absolute deviation
/// from the median, medians by [`percentile`]) of `x`; NaN for fewer than two values.
pub fn spread(x: &[f64]) -> (f64, f64) {
    if x.len() < 2 {
        return (f64::NAN, f64::NAN);
    }
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    let sd = (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    let mut s = x.to_vec();
    s.sort_by(f64::total_cmp);
    let med = percentile(&s, 50.0);
    let mut dev: Vec<f64> = s.iter().map(|v| (v - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    (sd, 1.4826 * percentile(&dev, 50.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentile_and_spread_of_known_values() {
        let x = [4.0, 1.0, 5.0, 2.0, 3.0];
        let mut s = x.to_vec();
        s.sort_by(f64::total_cmp);
        assert_eq!(percentile(&s, 50.0), 3.0);
        assert_eq!(percentile(&s, 0.0), 1.0);
        assert_eq!(percentile(&s, 100.0), 5.0);
        assert!(percentile(&[], 50.0).is_nan());
        let (sd, robust) = spread(&x);
        // sd = √(10/4); the absolute deviations from 3 are 0, 1, 1, 2, 2: median 1.
        assert!((sd - 2.5f64.sqrt()).abs() < 1e-12, "{sd}");
        assert!((robust - 1.4826).abs() < 1e-12, "{robust}");
        assert!(spread(&[1.0]).0.is_nan());
    }

    #[test]
    fn fit_sinusoid_recovers_amplitude_phase_and_offset() {
        let w = std::f64::consts::TAU * 0.5;
        let t: Vec<f64> = (0..2000).map(|i| f64::from(i) * 1e-3).collect();
        let y: Vec<f64> = t
            .iter()
            .map(|&t| 0.2 * (w * t + 0.1).sin() + 0.01)
            .collect();
        let (a, p, c, r) = fit_sinusoid(&t, &y, w);
        assert!((a - 0.2).abs() < 1e-12, "{a}");
        assert!((p - 0.1).abs() < 1e-12, "{p}");
        assert!((c - 0.01).abs() < 1e-12, "{c}");
        assert!(r < 1e-12, "{r}");
    }
}
