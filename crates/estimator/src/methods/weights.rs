//! The fusion weights of `ml` and `ivw`: the least-variance combination of the channels'
//! rates under their joint covariance, the weights kept non-negative.
//!
//! Channel `j`'s rate has the noise variance `v_j` (independent between channels within a
//! window) and the sensitivities `s_jb` to the per-run biases of variance `V_b`, so the
//! channels' covariance is `C_jk = δ_jk·v_j + Σ_b s_jb·s_kb·V_b`. The biases correlate the
//! channels: the tangential rate is anchored to the previous fused rate, and so carries that
//! rate's sensitivity to the centripetal (or the gyro's) bias as well as its own. Weights
//! `∝ 1/C_jj` ignore that, and the combination they form can then be less precise than its
//! best channel alone (`tests/fused_best.rs`). The weights here minimise `wᵀCw` over `Σ w = 1`, `w ≥ 0`: on a set of channels the
//! unconstrained minimum is `w = C⁻¹1 / 1ᵀC⁻¹1` with variance `1/1ᵀC⁻¹1` (generalised least
//! squares); over the at most 15 sets of at most 4 channels, the one of least variance whose
//! weights are all non-negative. Each single channel is such a set, so the fused variance is
//! never above the best channel's. Non-negative, because a negative weight leans on a
//! correlation the bias model only bounds (the biases' laws are uniform, their
//! sensitivities through the anchor one window old) and would show in the metrics as a
//! channel pulling the rate away from its own reading. Without correlations (no per-run bias
//! shared) the weights are the inverse-variance ones.

use crate::channels::RateEst;

/// The weights of the used channels `ests` (0 for the others; they sum to 1), with the
/// per-run biases' variances `bias_var`. `None` when no set of channels has a positive,
/// finite variance.
pub(super) fn least_variance(ests: &[Option<RateEst>; 4], bias_var: &[f64; 3]) -> Option<[f64; 4]> {
    let (mut used, mut k) = ([0usize; 4], 0usize);
    for i in (0..4).filter(|&i| ests[i].is_some()) {
        used[k] = i;
        k += 1;
    }
    let used = &used[..k];
    // The covariance of every pair of used channels, once for all the sets.
    let mut cov = [[0.0; 4]; 4];
    for &j in used {
        for &k in used {
            let (Some(a), Some(b)) = (ests[j].as_ref(), ests[k].as_ref()) else {
                continue;
            };
            let shared: f64 = (0..3).map(|i| a.sens[i] * b.sens[i] * bias_var[i]).sum();
            cov[j][k] = if j == k { a.v_noise + shared } else { shared };
        }
    }
    // A set's Cholesky factor and its forward solution `L·y = 1` are its set less the last
    // channel's (a smaller mask, seen before) with one row more: a row depends on the rows
    // above it only. So each set costs one row and its back substitution.
    let mut factors: [Option<Factor>; 16] = [None; 16];
    let mut best: Option<(f64, [f64; 4])> = None;
    for mask in 1u32..(1 << used.len()) {
        let (mut set, mut m) = ([0usize; 4], 0usize);
        for (b, &j) in used.iter().enumerate() {
            if mask & (1 << b) != 0 {
                set[m] = j;
                m += 1;
            }
        }
        let set = &set[..m];
        let parent = mask & !(1 << (31 - mask.leading_zeros()));
        let mut f = match parent {
            0 => Factor::default(),
            p => match factors[p as usize] {
                Some(f) => f,
                // Not positive definite: no set that holds it is.
                None => continue,
            },
        };
        if !f.add_row(&cov, set) {
            continue;
        }
        factors[mask as usize] = Some(f);
        let Some(x) = f.solve(m) else {
            continue;
        };
        let total: f64 = x[..m].iter().sum();
        if !(total.is_finite() && total > 0.0) || x[..m].iter().any(|&xi| xi < 0.0) {
            continue;
        }
        let var = 1.0 / total;
        if best.is_none_or(|(v, _)| var < v) {
            let mut w = [0.0; 4];
            for (a, &j) in set.iter().enumerate() {
                w[j] = x[a] / total;
            }
            best = Some((var, w));
        }
    }
    best.map(|(_, w)| w)
}

/// The Cholesky factor `L` of a set's covariance and `y` with `L·y = 1`, over its first rows.
#[derive(Debug, Clone, Copy, Default)]
struct Factor {
    l: [[f64; 4]; 4],
    y: [f64; 4],
}

impl Factor {
    /// Adds the row of `set`'s last channel (`cov` indexed by channel); false unless the
    /// set's covariance is positive definite.
    fn add_row(&mut self, cov: &[[f64; 4]; 4], set: &[usize]) -> bool {
        let i = set.len() - 1;
        let l = &mut self.l;
        for j in 0..=i {
            let s: f64 = cov[set[i]][set[j]] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if !(s.is_finite() && s > 0.0) {
                    return false;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
        let y = &mut self.y;
        y[i] = (1.0 - (0..i).map(|k| l[i][k] * y[k]).sum::<f64>()) / l[i][i];
        true
    }

    /// `C⁻¹·1` over the first `m` rows (`Lᵀ·x = y`); `None` unless finite.
    fn solve(&self, m: usize) -> Option<[f64; 4]> {
        let (l, y) = (&self.l, &self.y);
        let mut x = [0.0; 4];
        for i in (0..m).rev() {
            x[i] = (y[i] - (i + 1..m).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
        }
        x[..m].iter().all(|v| v.is_finite()).then_some(x)
    }
}

/// `C⁻¹·1` for the symmetric `m×m` matrix `c` by Cholesky; `None` unless `c` is positive
/// definite (each set factored on its own: the tests' reference).
#[cfg(test)]
fn solve_ones(c: &[[f64; 4]; 4], m: usize) -> Option<[f64; 4]> {
    let mut l = [[0.0; 4]; 4];
    for i in 0..m {
        for j in 0..=i {
            let s: f64 = c[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if !(s.is_finite() && s > 0.0) {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    // L·y = 1, then Lᵀ·x = y.
    let mut y = [0.0; 4];
    for i in 0..m {
        y[i] = (1.0 - (0..i).map(|k| l[i][k] * y[k]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0; 4];
    for i in (0..m).rev() {
        x[i] = (y[i] - (i + 1..m).map(|k| l[k][i] * x[k]).sum::<f64>()) / l[i][i];
    }
    x[..m].iter().all(|v| v.is_finite()).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The weights with each set factored on its own, as the module docs state them.
    fn plain(ests: &[Option<RateEst>; 4], bias_var: &[f64; 3]) -> Option<[f64; 4]> {
        let used: Vec<usize> = (0..4).filter(|&i| ests[i].is_some()).collect();
        let cov = |j: usize, k: usize| {
            let (a, b) = (ests[j].unwrap(), ests[k].unwrap());
            let shared: f64 = (0..3).map(|i| a.sens[i] * b.sens[i] * bias_var[i]).sum();
            if j == k { a.v_noise + shared } else { shared }
        };
        let mut best: Option<(f64, [f64; 4])> = None;
        for mask in 1u32..(1 << used.len()) {
            let set: Vec<usize> = (0..used.len())
                .filter(|b| mask & (1 << b) != 0)
                .map(|b| used[b])
                .collect();
            let mut c = [[0.0; 4]; 4];
            for (a, &j) in set.iter().enumerate() {
                for (b, &k) in set.iter().enumerate() {
                    c[a][b] = cov(j, k);
                }
            }
            let Some(x) = solve_ones(&c, set.len()) else {
                continue;
            };
            let total: f64 = x[..set.len()].iter().sum();
            if !(total.is_finite() && total > 0.0) || x[..set.len()].iter().any(|&v| v < 0.0) {
                continue;
            }
            if best.is_none_or(|(v, _)| 1.0 / total < v) {
                let mut w = [0.0; 4];
                for (a, &j) in set.iter().enumerate() {
                    w[j] = x[a] / total;
                }
                best = Some((1.0 / total, w));
            }
        }
        best.map(|(_, w)| w)
    }

    /// The shared factors give the plain per-set weights bit for bit: random channel sets,
    /// variances over six decades, shared biases, and channels with no variance of their own
    /// (a covariance that is not positive definite, for their sets).
    #[test]
    fn shared_factors_give_the_per_set_weights_exactly() {
        let mut x = 4242u64;
        let mut uniform = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut some, mut mixed) = (0, 0);
        for k in 0..5000 {
            let mut ests = [None; 4];
            for e in ests.iter_mut() {
                if uniform() < 0.8 {
                    let v = if uniform() < 0.1 {
                        0.0
                    } else {
                        10f64.powf(-12.0 + 6.0 * uniform())
                    };
                    let mut sens = [0.0; 3];
                    for s in sens.iter_mut() {
                        if uniform() < 0.5 {
                            *s = 2.0 * uniform() - 0.5;
                        }
                    }
                    *e = Some(RateEst {
                        omega: 1.0,
                        v_noise: v,
                        sens,
                        n: 10,
                        iterations: 0,
                        converged: true,
                        gate_scale: 1.0,
                    });
                }
            }
            let bias_var = [1e-10 * uniform(), 1e-9 * uniform(), 1e-11 * uniform()];
            let (got, want) = (least_variance(&ests, &bias_var), plain(&ests, &bias_var));
            let bits = |w: Option<[f64; 4]>| w.map(|w| w.map(f64::to_bits));
            assert_eq!(bits(got), bits(want), "draw {k}: {ests:?}");
            some += usize::from(got.is_some());
            mixed += usize::from(got.is_some_and(|w| w.iter().filter(|&&w| w > 0.0).count() > 1));
        }
        assert!(
            some > 3000 && mixed > 1000,
            "{some} with weights, {mixed} mixed"
        );
    }
}
