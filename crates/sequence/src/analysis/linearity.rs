//! The noise floor of the nonlinearity figure: what a perfectly linear DUT's largest residual
//! would be with the steps' uncertainties (see [`linear_nonlinearity`]).

use super::{FitPoint, LineFit};

/// The mean largest |residual| (output unit) a perfectly linear DUT would show with these
/// points' `u`: over `draws` draws of independent errors `e_i ~ N(0, 1/W_i)` (the fit's
/// weights), the line refitted with the same weights and the largest |residual| taken.
/// Deterministic (a fixed-seed generator). The nonlinearity figure, a largest |residual|, is
/// biased up by the noise: by about this much when the DUT is linear, by up to ~0.6 of the
/// residual's `u` when a few steps share the largest true residual, and by nearly nothing
/// when one step's residual stands out.
pub fn linear_nonlinearity(points: &[FitPoint], fit: &LineFit, draws: usize) -> f64 {
    let w: Vec<f64> = points.iter().map(|p| fit.weight(p)).collect();
    let sw: f64 = w.iter().sum();
    let xbar = points.iter().zip(&w).map(|(p, w)| w * p.x).sum::<f64>() / sw;
    let sxx: f64 = points
        .iter()
        .zip(&w)
        .map(|(p, w)| w * (p.x - xbar).powi(2))
        .sum();
    if draws == 0 || !(sw.is_finite() && sxx.is_finite() && sxx > 0.0) {
        return 0.0;
    }
    let mut g = Gauss::new(0x5EED_5EED);
    let mut e = vec![0.0; points.len()];
    let mut total = 0.0;
    for _ in 0..draws {
        for (ei, wi) in e.iter_mut().zip(&w) {
            *ei = g.next() / wi.sqrt();
        }
        let ebar = e.iter().zip(&w).map(|(e, w)| w * e).sum::<f64>() / sw;
        let b = points
            .iter()
            .zip(&e)
            .zip(&w)
            .map(|((p, e), w)| w * (p.x - xbar) * (e - ebar))
            .sum::<f64>()
            / sxx;
        total += points
            .iter()
            .zip(&e)
            .map(|(p, e)| (e - ebar - b * (p.x - xbar)).abs())
            .fold(0.0, f64::max);
    }
    total / draws as f64
}

/// Standard normal draws: splitmix64 and the Box-Muller transform (no dependency, fixed seed).
pub(crate) struct Gauss {
    state: u64,
    spare: Option<f64>,
}

impl Gauss {
    pub(crate) fn new(seed: u64) -> Self {
        Gauss {
            state: seed,
            spare: None,
        }
    }

    fn uniform(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        // (0, 1]: never 0, so the logarithm is finite
        ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    }

    pub(crate) fn next(&mut self) -> f64 {
        if let Some(v) = self.spare.take() {
            return v;
        }
        let (u1, u2) = (self.uniform(), self.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        self.spare = Some(r * a.sin());
        r * a.cos()
    }
}
