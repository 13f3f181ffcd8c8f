//! The encoder innovations' consistency check: a Birge-like ratio of the normalised innovation
//! squared, pooled over a memory like the filter's own.
//!
//! Each accepted encoder update's `ν²/S` has mean 1 when the readings scatter as `r` says.
//! A misfit the model lacks (an encoder sigma that varies over the turn, say) raises that mean
//! over many windows; the filter, which leans on its past, cannot see it in one window. The
//! pool forgets with the filter: each new term is weighed 1 and the pool's terms by
//! `1 − 1/m`, `m` the number of readings the filter's angle now averages (`S/(hᵀP⁻h)`, the
//! inverse of its angle gain), at least [`MIN_MEMORY`]. The pool's `χ²` over its count is
//! read by [`birge_widening`], the test the `ml` fit's misfit uses: above what noise gives
//! (three standard deviations of the ratio), the ratio; else 1.

use crate::channels::birge_widening;

/// The fewest readings the pool averages: a window's worth at 1 kHz, so that one window's
/// chance scatter does not read as a misfit.
pub(super) const MIN_MEMORY: f64 = 100.0;

/// The most readings the pool averages (a filter with a tiny angle gain at rest).
pub(super) const MAX_MEMORY: f64 = 1.0e5;

/// The exponentially forgetting pool of the encoder's normalised innovations squared.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct NisPool {
    /// `Σ w·ν²/S`.
    chi2: f64,
    /// `Σ w`, the pool's effective count of readings.
    n: f64,
}

impl NisPool {
    /// Adds an accepted update's `nis = ν²/S` with `hph = hᵀP⁻h` and `s = S` (its prior and
    /// total innovation variance). A term that is not finite is left out.
    pub(super) fn push(&mut self, nis: f64, hph: f64, s: f64) {
        if !(nis.is_finite() && nis >= 0.0 && s.is_finite() && s > 0.0) {
            return;
        }
        let memory = if hph > 0.0 && hph.is_finite() {
            (s / hph).clamp(MIN_MEMORY, MAX_MEMORY)
        } else {
            MAX_MEMORY
        };
        let keep = 1.0 - 1.0 / memory;
        self.chi2 = keep * self.chi2 + nis;
        self.n = keep * self.n + 1.0;
    }

    /// The factor (≥ 1) the encoder's variance is widened by: the pool's Birge ratio when it
    /// exceeds what noise gives, else 1.
    pub(super) fn widening(&self) -> f64 {
        let dof = self.n.floor();
        if dof < 3.0 {
            return 1.0;
        }
        // The sum rescaled to the whole count the ratio is judged with.
        birge_widening(self.chi2 * dof / self.n, dof as usize)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Readings that scatter as their `r` says leave u alone; ones 1.5² times wider are
    /// caught and widen by about 2.25 (a seeded normal draw, the ratio checked against the
    /// figure the draw was made with).
    #[test]
    fn pool_catches_a_wider_scatter_and_not_a_true_one() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let mut normal = || -> f64 { StandardNormal.sample(&mut rng) };
        let (mut ok, mut wide) = (NisPool::default(), NisPool::default());
        let (s, hph) = (1.0, 1.0 / 2000.0);
        for _ in 0..20_000 {
            let z = normal();
            ok.push(z * z, hph, s);
            let z = 1.5 * normal();
            wide.push(z * z, hph, s);
        }
        assert_eq!(ok.widening(), 1.0, "a true scatter widened");
        let w = wide.widening();
        assert!(
            (w - 2.25).abs() < 0.25,
            "widening {w} for a 2.25 variance ratio"
        );
    }

    /// Bad terms are left out and an empty pool does not widen.
    #[test]
    fn pool_ignores_bad_terms() {
        let mut p = NisPool::default();
        p.push(f64::NAN, 0.1, 1.0);
        p.push(1.0, 0.1, f64::INFINITY);
        p.push(-1.0, 0.1, 1.0);
        assert_eq!(p.widening(), 1.0);
        assert_eq!(p.n, 0.0);
    }
}
