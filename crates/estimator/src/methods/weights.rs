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
    let cov = |j: usize, k: usize| -> f64 {
        let (a, b) = (ests[j].as_ref(), ests[k].as_ref());
        let (Some(a), Some(b)) = (a, b) else {
            return 0.0;
        };
        let shared: f64 = (0..3).map(|i| a.sens[i] * b.sens[i] * bias_var[i]).sum();
        if j == k { a.v_noise + shared } else { shared }
    };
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
        let mut c = [[0.0; 4]; 4];
        for (a, &j) in set.iter().enumerate() {
            for (b, &k) in set.iter().enumerate() {
                c[a][b] = cov(j, k);
            }
        }
        let Some(x) = solve_ones(&c, m) else {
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

/// `C⁻¹·1` for the symmetric `m×m` matrix `c` by Cholesky; `None` unless `c` is positive
/// definite.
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
