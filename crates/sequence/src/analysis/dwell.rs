//! The per-dwell statistics of the analysis, one step and run at a time: the table's input
//! rate over a dwell from its fused windows ([`input_rate`], the random-effects weighted mean
//! and its `u` under the equicorrelated model of the window errors), the DUT's mean over the
//! dwell and its Allan-based `u` ([`dut_mean`]), and the pooling of the steps' DUT `u`, with
//! the flag of an outlier dwell ([`pooled_u`]).
//!
//! The parent module, [`crate::analysis`], re-exports every public item here; its docs give
//! the method, and it fits the line through the points these statistics make.

use super::noise::{AvarPoint, NoiseModel, avar_points, fit_noise, pool};
use serde::Serialize;

use super::WindowRate;

/// The table's input rate over one dwell, from its fused windows (rad/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InputRate {
    /// The weighted mean of the window rates, rad/s.
    pub rate: f64,
    /// Its standard uncertainty, rad/s (see [`input_rate`]).
    pub u: f64,
    /// Windows inside the dwell.
    pub windows: usize,
    /// `1/Σ w̃_i²`: the number of equal windows the weights are worth (`windows` when every
    /// window weighs the same; less when some are down-weighted).
    pub effective_windows: f64,
    /// `σ_ω`, rad/s: the true rate's fluctuation between windows, from the robust scatter of
    /// the window rates less the typical window `u` (`sqrt(max(0, (1.4826·MAD)² − m²))`).
    pub fluctuation: f64,
    /// `m`, rad/s: the median window `u`.
    pub median_window_u: f64,
    /// The fraction of the dwell the windows cover (1 when every window was recorded; about
    /// 0.2 when one window in five was).
    pub coverage: f64,
    /// The longest stretch of the dwell without a window, s.
    pub longest_gap_s: f64,
    /// The sampling `u` of the windows' mean against the dwell's mean rate, rad/s, from the
    /// uncovered part (0 with full coverage; see [`input_rate`]); included in `u`.
    pub gap_u: f64,
    /// The part of `u` that is independent between windows, rad/s
    /// (`sqrt((n/n_eff)·Σ w̃_i²·(u_i² − ρ·a_i²))`): what of the table's noise also shows in
    /// the DUT-less-reference residual ([`reference_residuals`]).
    pub independent_u: f64,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The table's input rate over a dwell, from the fused windows lying inside it; `None` when
/// there is none.
///
/// Each window's rate is the dwell's mean true rate, plus the true rate's fluctuation over that
/// window (the DUT sees it too: not an error, but a spread of variance `σ_ω²`), plus the
/// window's estimation error (its stated `u_i`). The windows are weighted as in a
/// random-effects mean, `w_i = 1/(σ_ω² + u_i²)`, `w̃ = w/Σw`: where the fluctuation dominates
/// (the usual case with the gyro) every window weighs the same, so the mean stays the time
/// average the DUT's mean is compared with, and a window whose `u` is far above the others
/// (a window without a gyro sample) weighs little instead of dominating. `σ_ω` comes from the
/// median absolute deviation of the rates, so an outlier rate does not inflate it.
///
/// The estimation errors follow an equicorrelated model with correlation `ρ` (`rho`): a part
/// common to the dwell's windows, of standard deviation `√ρ·a_i`, `a_i = min(u_i, m)` with `m`
/// the median window `u` (a window with a larger `u` has the excess as its own noise), and an
/// independent rest, shared by windows that overlap. The `u` of the weighted mean is then
///
/// `u² = ρ·(Σ w̃_i a_i)² + (n/n_eff)·Σ w̃_i²·(u_i² − ρ·a_i²)`, `n_eff = min(n, T/w)`,
///
/// for `n` windows of mean length `w` spanning `T` (`n/n_eff` counts the windows sharing
/// their noise). With equal `u_i = u` it is `ρ·u² + (1 − ρ)·u²/n_eff`.
///
/// The dwell's mean rate is the mean over the whole dwell `D`; windows missing from it (not
/// recorded, or without a fused rate) leave the windows' mean a sample of it. With the
/// uncovered stretches `g_j` (coverage `f = 1 − Σg_j/D`), the sampling variance is added:
///
/// `u_gap² = max(δ²·(1 − f)/n, σ_ω²·Σ_j (g_j/D)²)`,
///
/// the first term for windows missing here and there (the finite-population correction of a
/// mean of `n` windows out of `n/f`), with `δ²` the fluctuation between neighbouring windows
/// received (half the squared robust scatter of their successive differences, less `m²`): a
/// slow ripple sampled one window in five is averaged well, and `δ` is small; the second term
/// for a fluctuation correlated over a whole gap (the gap's mean off by `σ_ω`), summed over
/// the long gaps (longer than twice the windows' usual spacing). Both vanish when every
/// window is there.
pub fn input_rate(
    reference: &[WindowRate],
    dwell_start_s: f64,
    dwell_end_s: f64,
    rho: f64,
) -> Option<InputRate> {
    input_rate_over(reference, dwell_start_s, dwell_end_s, rho, false)
}

/// [`input_rate`], for a DUT mean taken over the dwell less its long reference gaps
/// ([`reference_gaps`]) when `gaps_cut` is set: then the DUT and the table are compared over
/// the same stretches, and the long gaps' term of `u_gap` (the gap's mean off by `σ_ω`) is
/// not there; the term of the windows missing here and there stays.
///
/// Why: on a starved machine the stall that leaves the table without windows also disturbs
/// the table (its control loop is late too). Seen on the virtual bench at load 4-5: an 80 ms
/// gap 0.17 s into a −20 °/s dwell, with the rate 0.01 °/s off around it, against a `σ_ω` of
/// 1.3e-3 °/s: the DUT's mean over the whole dwell held the disturbance, the windows' mean did
/// not, and the gap term (6.5e-5 °/s) covered a third of the 2.2e-4 °/s between them.
pub fn input_rate_over(
    reference: &[WindowRate],
    dwell_start_s: f64,
    dwell_end_s: f64,
    rho: f64,
    gaps_cut: bool,
) -> Option<InputRate> {
    let inside: Vec<&WindowRate> = reference
        .iter()
        .filter(|w| lies_inside(w, dwell_start_s, dwell_end_s))
        .collect();
    let n = inside.len();
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let m = median(&mut inside.iter().map(|w| w.u).collect::<Vec<_>>());
    let (_, mad) = rate_median_mad(&inside);
    let fluct2 = ((1.4826 * mad).powi(2) - m * m).max(0.0);
    // never a zero variance: a floor far below the typical one keeps the weights finite
    let floor = 1e-12 * (fluct2 + m * m);
    let raw: Vec<f64> = inside
        .iter()
        .map(|w| {
            let v = fluct2 + w.u * w.u;
            if floor > 0.0 { 1.0 / v.max(floor) } else { 1.0 }
        })
        .collect();
    let sw: f64 = raw.iter().sum();
    let wt: Vec<f64> = raw.iter().map(|w| w / sw).collect();
    let rate = inside.iter().zip(&wt).map(|(w, k)| k * w.rate).sum::<f64>();
    let first = inside
        .iter()
        .map(|w| w.t - w.window_s)
        .fold(f64::INFINITY, f64::min);
    let last = inside.iter().map(|w| w.t).fold(f64::NEG_INFINITY, f64::max);
    let wmean = inside.iter().map(|w| w.window_s).sum::<f64>() / nf;
    let n_eff = nf.min(((last - first) / wmean).max(1.0));
    let common: f64 = inside.iter().zip(&wt).map(|(w, k)| k * w.u.min(m)).sum();
    let own: f64 = inside
        .iter()
        .zip(&wt)
        .map(|(w, k)| {
            let a = w.u.min(m);
            k * k * (w.u * w.u - rho * a * a)
        })
        .sum();
    let independent = (nf / n_eff * own).max(0.0);
    let (coverage, gaps) = coverage(&inside, dwell_start_s, dwell_end_s);
    let span = (dwell_end_s - dwell_start_s).max(f64::MIN_POSITIVE);
    let mut by_time: Vec<(f64, f64)> = inside.iter().map(|w| (w.t, w.rate)).collect();
    by_time.sort_by(|a, b| a.0.total_cmp(&b.0));
    let local2 = if by_time.len() >= 2 {
        let mad_d = median(
            &mut by_time
                .windows(2)
                .map(|p| (p[1].1 - p[0].1).abs())
                .collect::<Vec<_>>(),
        );
        ((1.4826 * mad_d).powi(2) / 2.0 - m * m).max(0.0)
    } else {
        fluct2
    };
    // the long gaps: more than twice the windows' usual spacing (all of them when there are
    // too few windows to tell a spacing)
    let spacing = window_spacing(&inside);
    let block: f64 = if gaps_cut {
        0.0
    } else {
        gaps.iter()
            .filter(|g| **g > 2.0 * spacing)
            .map(|g| (g / span).powi(2))
            .sum()
    };
    let gap2 = (local2 * (1.0 - coverage) / nf).max(fluct2 * block);
    let var = rho * common * common + independent + gap2;
    Some(InputRate {
        rate,
        u: var.max(0.0).sqrt(),
        windows: n,
        effective_windows: 1.0 / wt.iter().map(|k| k * k).sum::<f64>(),
        fluctuation: fluct2.sqrt(),
        median_window_u: m,
        coverage,
        longest_gap_s: gaps.iter().copied().fold(0.0, f64::max),
        gap_u: gap2.sqrt(),
        independent_u: independent.sqrt(),
    })
}

/// The usual spacing of the windows' ends (their median difference; 0 with fewer than two
/// windows, when every gap counts as long).
fn window_spacing(inside: &[&WindowRate]) -> f64 {
    let mut ends: Vec<f64> = inside.iter().map(|w| w.t).collect();
    if ends.len() < 2 {
        return 0.0;
    }
    ends.sort_by(f64::total_cmp);
    median(&mut ends.windows(2).map(|p| p[1] - p[0]).collect::<Vec<_>>())
}

/// The long gaps of the table's reference in the dwell `[start, end]`: the stretches no usable
/// window lying inside the dwell covers, longer than twice the windows' usual spacing (at the
/// dwell's ends too), as `(from, to)`. The DUT's samples in them have no reference to be
/// compared with: the analysis leaves them out of the DUT's mean ([`input_rate_over`]).
/// Empty when no window lies inside the dwell.
pub fn reference_gaps(reference: &[WindowRate], start: f64, end: f64) -> Vec<(f64, f64)> {
    let inside: Vec<&WindowRate> = reference
        .iter()
        .filter(|w| lies_inside(w, start, end))
        .collect();
    if inside.is_empty() {
        return Vec::new();
    }
    let spacing = window_spacing(&inside);
    holes(&inside, start, end)
        .into_iter()
        .filter(|(a, b)| b - a > 2.0 * spacing)
        .collect()
}

/// How far from the dwell's median rate a window must be, in the dwell's robust scatter of
/// the window rates (or the median window `u`, if larger) combined with the window's own `u`
/// (a window with a large stated `u`, one without a gyro sample, is not a disturbance), for
/// the table to count as off its steady rate there ([`steady_windows`]). A ripple of amplitude `A` has a robust scatter of
/// about `A`: 8 of it is never reached by a ripple or by the windows' noise.
pub const DISTURBED_K: f64 = 8.0;

/// How many window lengths either side of a window off the steady rate are left out with it
/// (the tails of the transient, below [`DISTURBED_K`], while the control loop recovers): with
/// 2, the 12 °/s transient below still left its dwell's point 2.9 of its `u` off.
pub const DISTURBED_PAD: f64 = 5.0;

/// The median of `windows`' rates and their median absolute deviation from it.
fn rate_median_mad(windows: &[&WindowRate]) -> (f64, f64) {
    let mid = median(&mut windows.iter().map(|w| w.rate).collect::<Vec<_>>());
    let mad = median(
        &mut windows
            .iter()
            .map(|w| (w.rate - mid).abs())
            .collect::<Vec<_>>(),
    );
    (mid, mad)
}

/// The windows of `reference` less those where, inside the dwell `[start, end]`, the table is
/// off its steady rate: a window whose rate is more than [`DISTURBED_K`] times the dwell's
/// robust scatter from the dwell's median rate, and the windows within [`DISTURBED_PAD`]
/// window lengths of it (the transient's tails); with the number left out. The stretch they leave is a long
/// gap of the reference ([`reference_gaps`]), so the DUT's samples in it are left out too: the
/// dwell's point is the table at its steady rate, and the DUT over the same time.
///
/// Why: a stall of the control loop on a starved machine can throw the table far off its rate
/// for a fraction of a second (seen on the virtual bench at load 3 to 4: 12 °/s for about
/// 0.15 s in a 1.5 s dwell at −90 °/s). The 10 ms windows and the DUT's point samples at
/// 100 Hz do not average such a transient alike: that dwell's DUT mean was 30 times its `u`
/// off the table's. With fewer than 5 windows inside the dwell nothing is left out.
pub fn steady_windows(reference: &[WindowRate], start: f64, end: f64) -> (Vec<WindowRate>, usize) {
    let inside: Vec<&WindowRate> = reference
        .iter()
        .filter(|w| lies_inside(w, start, end))
        .collect();
    if inside.len() < 5 {
        return (reference.to_vec(), 0);
    }
    let (mid, mad) = rate_median_mad(&inside);
    let m = median(&mut inside.iter().map(|w| w.u).collect::<Vec<_>>());
    let scale = (1.4826 * mad).max(m);
    let pad = DISTURBED_PAD * median(&mut inside.iter().map(|w| w.window_s).collect::<Vec<_>>());
    let off: Vec<(f64, f64)> = inside
        .iter()
        .filter(|w| (w.rate - mid).abs() > DISTURBED_K * scale.hypot(w.u))
        .map(|w| (w.t - w.window_s - pad, w.t + pad))
        .collect();
    if off.is_empty() {
        return (reference.to_vec(), 0);
    }
    let near = |w: &WindowRate| off.iter().any(|&(a, b)| w.t > a && w.t - w.window_s < b);
    let kept: Vec<WindowRate> = reference.iter().copied().filter(|w| !near(w)).collect();
    let removed = reference.len() - kept.len();
    (kept, removed)
}

/// Whether window `w` is usable and lies wholly inside the dwell `[start, end]` (to rounding).
fn lies_inside(w: &WindowRate, start: f64, end: f64) -> bool {
    let eps = 1e-9 * end.abs().max(1.0);
    w.t - w.window_s >= start - eps
        && w.t <= end + eps
        && w.rate.is_finite()
        && w.u.is_finite()
        && w.u >= 0.0
        && w.window_s > 0.0
}

/// The fraction of `[start, end]` the windows cover, and the lengths of the stretches they
/// leave uncovered (at the ends too).
fn coverage(windows: &[&WindowRate], start: f64, end: f64) -> (f64, Vec<f64>) {
    let span = end - start;
    if span <= 0.0 {
        return (1.0, Vec::new());
    }
    let gaps: Vec<f64> = holes(windows, start, end)
        .iter()
        .map(|(a, b)| b - a)
        .collect();
    let covered = span - gaps.iter().sum::<f64>();
    ((covered / span).clamp(0.0, 1.0), gaps)
}

/// The stretches of `[start, end]` the windows leave uncovered, `(from, to)`, in order.
fn holes(windows: &[&WindowRate], start: f64, end: f64) -> Vec<(f64, f64)> {
    let span = end - start;
    if span <= 0.0 {
        return Vec::new();
    }
    let mut iv: Vec<(f64, f64)> = windows
        .iter()
        .map(|w| ((w.t - w.window_s).max(start), w.t.min(end)))
        .filter(|(a, b)| b > a)
        .collect();
    iv.sort_by(|a, b| a.0.total_cmp(&b.0));
    // a break shorter than a millionth of the span (rounding of the times) is no gap
    let tol = 1e-6 * span;
    let (mut gaps, mut reach) = (Vec::new(), start);
    for (a, b) in iv {
        if a - reach > tol {
            gaps.push((reach, a));
        }
        reach = reach.max(b);
    }
    if end - reach > tol {
        gaps.push((reach, end));
    }
    gaps
}

/// A window whose stated `u` is more than this many times the dwell's typical
/// `sqrt(σ_ω² + m²)` (the fluctuation between windows and the median window `u`, as in
/// [`input_rate`]) is left out of the reference the DUT's residual is taken against
/// ([`reference_residuals`]): it weighs less than a ninth of a typical window in the input
/// rate, and at full value in the residual it would put its error into the DUT's `u`.
pub const RESIDUAL_MAX_U: f64 = 3.0;

/// The DUT's samples less the table's reference times `scale` (the nominal SF, output unit
/// per rad/s): `r_j = y_j − scale·ω̂(t_j)`, `ω̂` the rates of the windows lying inside the
/// dwell `[dwell_start_s, dwell_end_s]` (those [`input_rate`] averages), less those whose `u`
/// is above [`RESIDUAL_MAX_U`] times the dwell's typical one, interpolated linearly between
/// their midpoints (beyond the first and the last, extrapolated by up to half a window, then
/// held).
///
/// Why the coarse windows go: the input rate weighs a window by `1/(σ_ω² + u_i²)`, so one
/// whose `u` is far above the others' (a window the estimator got few samples for, the
/// loop's transient on a starved machine) counts for almost nothing in `x`; interpolated at
/// full value, its error went into the residual, and through the pooled Allan curve into
/// every step's DUT `u`. Seen on the virtual bench without the gyro (load 4-5,
/// `time_jitter_s` 2e-4): window `u` up to 31 °/s against a median 0.07-0.15 °/s, rates
/// up to 465 °/s off, and the DUT's `u` 4.2e-2 °/s against 3e-3 to 6e-3 in the other runs.
/// The table's true rate fluctuation (its ripple) is common to the DUT and the reference, so
/// the residual's noise is the DUT's own (and the part of the table's noise that is
/// independent between windows, [`InputRate::independent_u`]): the DUT's `u` is computed on
/// it (`docs/sequence.md`, "The DUT's noise against the table's reference"). `None` without a
/// usable window.
pub fn reference_residuals(
    dut: &[(f64, f64)],
    reference: &[WindowRate],
    (dwell_start_s, dwell_end_s): (f64, f64),
    scale: f64,
) -> Option<Vec<(f64, f64)>> {
    let inside: Vec<&WindowRate> = reference
        .iter()
        .filter(|w| lies_inside(w, dwell_start_s, dwell_end_s))
        .collect();
    if inside.is_empty() {
        return None;
    }
    let m = median(&mut inside.iter().map(|w| w.u).collect::<Vec<_>>());
    let (_, mad) = rate_median_mad(&inside);
    let typical = (1.4826 * mad).max(m);
    let mut mid: Vec<(f64, f64)> = inside
        .iter()
        .filter(|w| w.u <= RESIDUAL_MAX_U * typical)
        .map(|w| (w.t - 0.5 * w.window_s, w.rate))
        .collect();
    mid.sort_by(|a, b| a.0.total_cmp(&b.0));
    if mid.len() == 1 {
        return Some(
            dut.iter()
                .map(|&(t, y)| (t, y - scale * mid[0].1))
                .collect(),
        );
    }
    let n = mid.len();
    // beyond the first and the last midpoints: extrapolated by up to half a window (the
    // samples at the dwell's ends), then held
    let half = |i: usize, j: usize| 0.5 * (mid[j].0 - mid[i].0).abs();
    let (lo, hi) = (mid[0].0 - half(0, 1), mid[n - 1].0 + half(n - 2, n - 1));
    let at = |t: f64| {
        let t = t.clamp(lo, hi);
        let k = mid.partition_point(|m| m.0 <= t).clamp(1, n - 1);
        let ((t0, r0), (t1, r1)) = (mid[k - 1], mid[k]);
        if t1 > t0 {
            r0 + (r1 - r0) * (t - t0) / (t1 - t0)
        } else {
            r1
        }
    };
    Some(dut.iter().map(|&(t, y)| (t, y - scale * at(t))).collect())
}

/// The DUT's mean over a dwell, its `u` from the noise model fitted to its own Allan
/// variance, and the curve it came from.
#[derive(Debug, Clone, PartialEq)]
pub struct DutMean {
    /// Mean output.
    pub mean: f64,
    /// Its standard uncertainty from this dwell's own noise model (not widened):
    /// `sqrt(V_model(n))`.
    pub u: f64,
    /// The degrees of freedom of `u²` (Satterthwaite, [`NoiseModel::mean_variance`]).
    pub dof: f64,
    /// The overlapping Allan deviation `(τ s, σ)` at octave `τ`, `4m <= n`.
    pub allan: Vec<(f64, f64)>,
    /// The same as Allan variances in samples, with their degrees of freedom (what is pooled).
    pub avar: Vec<AvarPoint>,
    /// The noise model fitted to this dwell alone (`None` for a noise-free record).
    pub model: Option<NoiseModel>,
    /// Samples.
    pub samples: usize,
    /// The sample interval, s (`span/(n − 1)`).
    pub tau0: f64,
    /// `T = n·τ0`, s.
    pub span_s: f64,
    /// `τ_k`, s: the longest octave with at least half the record in its sum.
    pub tau_k: f64,
    /// `σ(τ_k)`.
    pub adev_k: f64,
}

/// The DUT's mean over a dwell and its `u` from the white + Gauss-Markov + random-walk
/// model fitted to the dwell's own Allan variance ([`fit_noise`]; the docs of
/// [`crate::analysis`]); the error names what is wrong with the samples.
pub fn dut_mean(samples: &[(f64, f64)]) -> Result<DutMean, String> {
    let n = samples.len();
    if n < 8 {
        return Err(format!(
            "{n} DUT samples in the dwell: at least 8 are needed"
        ));
    }
    if samples
        .iter()
        .any(|(t, y)| !t.is_finite() || !y.is_finite())
    {
        return Err("a DUT sample is not finite".into());
    }
    let span = samples[n - 1].0 - samples[0].0;
    if span <= 0.0 || samples.windows(2).any(|w| w[1].0 <= w[0].0) {
        return Err("DUT sample times do not increase".into());
    }
    let tau0 = span / (n - 1) as f64;
    let y: Vec<f64> = samples.iter().map(|s| s.1).collect();
    let mean = y.iter().sum::<f64>() / n as f64;
    let avar = avar_points(&y);
    let Some(last) = avar.last() else {
        return Err(format!("{n} DUT samples: too few for an Allan deviation"));
    };
    let allan: Vec<(f64, f64)> = avar
        .iter()
        .map(|p| (p.m as f64 * tau0, p.avar.sqrt()))
        .collect();
    let model = fit_noise(&avar);
    let (v, dof) = model.map_or((0.0, f64::INFINITY), |m| m.mean_variance(n));
    Ok(DutMean {
        mean,
        u: v.max(0.0).sqrt(),
        dof,
        tau_k: last.m as f64 * tau0,
        adev_k: last.avar.sqrt(),
        allan,
        avar,
        model,
        samples: n,
        tau0,
        span_s: n as f64 * tau0,
    })
}

/// A step whose Allan deviation at its `τ_k`, scaled to a common `τ` as white noise
/// (`σ(τ_k)·√τ_k`), exceeds this many times the steps' median is flagged as an outlier dwell
/// ([`pooled_u`]).
pub const DUT_NOISE_OUTLIER: f64 = 3.0;

/// A step's DUT-mean `u` from the pooled noise model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PooledU {
    /// `sqrt(V_model(n_i))`, the step's own sample count (not widened).
    pub u: f64,
    /// The degrees of freedom of `u²`.
    pub dof: f64,
    /// The step's own noise stands out among the steps' (see [`pooled_u`]).
    pub outlier: bool,
}

/// The DUT-mean `u` of each step from one noise model fitted to all steps' Allan variances,
/// pooled at each `m` weighted by their degrees of freedom ([`pool`], [`fit_noise`]): the
/// DUT's noise is the same process at every rate, and six short dwells together pin it far
/// better than one. Each step's `u² = V_model(n_i)`, the variance of a mean of its own `n_i`
/// samples, with the fit's degrees of freedom. Returned with the pooled model (`None` for
/// noise-free records).
///
/// A step is flagged as an outlier dwell when its Allan deviation at `τ_k` (scaled to a
/// common `τ`, `σ_j(τ_kj)·√τ_kj`) is more than [`DUT_NOISE_OUTLIER`] times the steps' median
/// (a transient of the table's rate, a starved link: noise that is not the DUT's usual). The
/// flag is for the reader, who may repeat the run; the outlier stays in the pool. Pooled, its
/// noise raises every step's `u` (conservative), and the steps keep equal weights; giving it
/// its own, larger `u` would make the weights unequal, and for a nonlinear DUT the weighted
/// line then leaves the designed one by more than its `u` (`docs/sequence.md`).
pub fn pooled_u(means: &[DutMean]) -> (Vec<PooledU>, Option<NoiseModel>) {
    if means.is_empty() {
        return (Vec::new(), None);
    }
    let density: Vec<f64> = means.iter().map(|m| m.adev_k * m.tau_k.sqrt()).collect();
    let typical = median(&mut density.clone());
    let curves: Vec<&[AvarPoint]> = means.iter().map(|m| m.avar.as_slice()).collect();
    let model = fit_noise(&pool(&curves));
    let out = means
        .iter()
        .zip(&density)
        .map(|(mi, d)| {
            let (v, dof) = model.map_or((0.0, f64::INFINITY), |m| m.mean_variance(mi.samples));
            PooledU {
                u: v.max(0.0).sqrt(),
                dof,
                outlier: typical > 0.0 && *d > DUT_NOISE_OUTLIER * typical,
            }
        })
        .collect();
    (out, model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_rate_u_follows_the_correlation_model() {
        let w: Vec<WindowRate> = (1..=100)
            .map(|i| WindowRate {
                t: i as f64 * 0.1,
                window_s: 0.1,
                rate: 1.0,
                u: 0.01,
            })
            .collect();
        let r = input_rate(&w, 0.0, 10.0, 0.0).unwrap();
        let (m, u, n) = (r.rate, r.u, r.windows);
        assert_eq!(n, 100);
        assert!((r.effective_windows - 100.0).abs() < 1e-9);
        assert!((m - 1.0).abs() < 1e-12);
        assert!((u - 0.001).abs() < 1e-12, "{u}");
        let u = input_rate(&w, 0.0, 10.0, 1.0).unwrap().u;
        assert!((u - 0.01).abs() < 1e-12);
        // windows of 1 s every 0.1 s overlap: only ~10 independent
        let w: Vec<WindowRate> = (10..=100)
            .map(|i| WindowRate {
                t: i as f64 * 0.1,
                window_s: 1.0,
                rate: 1.0,
                u: 0.01,
            })
            .collect();
        let u = input_rate(&w, 0.0, 10.0, 0.0).unwrap().u;
        assert!((u - 0.01 / 10f64.sqrt()).abs() < 1e-9, "{u}");
        assert!(input_rate(&w, 20.0, 30.0, 0.0).is_none());
    }

    /// Windows of unequal `u` (a quarter of them 3 times the others), errors drawn from the
    /// model (a common part `√ρ·a_i`, an independent rest), over 4000 dwells: the scatter of
    /// the weighted mean is the stated `u`, for `ρ` = 0, 0.5 and 1.
    #[test]
    fn input_rate_u_is_the_scatter_of_the_weighted_mean_under_its_model() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let z = Normal::new(0.0, 1.0).unwrap();
        let us: Vec<f64> = (0..40)
            .map(|i| if i % 4 == 0 { 3e-3 } else { 1e-3 })
            .collect();
        for rho in [0.0, 0.5, 1.0] {
            let (mut errs, mut stated) = (Vec::new(), 0.0);
            for _ in 0..4000 {
                let c = z.sample(&mut rng);
                let w: Vec<WindowRate> = us
                    .iter()
                    .enumerate()
                    .map(|(i, &u)| {
                        let a = u.min(1e-3);
                        let own = (u * u - rho * a * a).sqrt();
                        WindowRate {
                            t: (i + 1) as f64 * 0.1,
                            window_s: 0.1,
                            rate: 2.0 + rho.sqrt() * a * c + own * z.sample(&mut rng),
                            u,
                        }
                    })
                    .collect();
                let r = input_rate(&w, 0.0, 4.0, rho).unwrap();
                errs.push(r.rate - 2.0);
                stated = r.u;
            }
            let sd = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
            // 4000 draws: the sample sd is within ±4.5 % of the truth at 4 sigma
            assert!(
                (sd / stated - 1.0).abs() < 0.045,
                "rho {rho}: scatter {sd:.4e} against stated u {stated:.4e}"
            );
        }
    }

    /// A few windows with a u 1000 times the others' and a rate off by that u (no gyro sample
    /// in the window) neither move the dwell's rate nor its u; the plain mean of u would have
    /// made the step's u 30 times larger.
    #[test]
    fn outlier_windows_do_not_dominate_the_dwell() {
        let w: Vec<WindowRate> = (0..100)
            .map(|i| {
                let bad = i % 33 == 5;
                // the true rate fluctuates (a ripple) by much more than a window's u
                let ripple = 1e-2 * (i as f64 * 0.9).sin();
                WindowRate {
                    t: (i + 1) as f64 * 0.05,
                    window_s: 0.05,
                    rate: 1.0 + ripple + if bad { 1e-3 * 1000.0 } else { 0.0 },
                    u: if bad { 1e-3 * 1000.0 } else { 1e-3 },
                }
            })
            .collect();
        let clean: Vec<WindowRate> = w.iter().copied().filter(|w| w.u < 1.0).collect();
        let r = input_rate(&w, 0.0, 5.0, 1.0).unwrap();
        let c = input_rate(&clean, 0.0, 5.0, 1.0).unwrap();
        assert_eq!(r.windows, 100);
        assert_eq!(c.windows, 97);
        // every window there: no sampling term; without the three, three gaps of 0.05 s
        assert_eq!((r.coverage, r.gap_u), (1.0, 0.0));
        assert!((c.coverage - 0.97).abs() < 1e-9, "{}", c.coverage);
        assert!((c.longest_gap_s - 0.05).abs() < 1e-9);
        assert!(c.gap_u > 0.0);
        let c_u = (c.u * c.u - c.gap_u * c.gap_u).sqrt();
        assert!((r.u / c_u - 1.0).abs() < 1e-3, "{} vs {}", r.u, c_u);
        assert!((c_u - 1e-3).abs() < 1e-12, "{}", c_u);
        assert!(
            (r.rate - c.rate).abs() < 0.01 * c.u,
            "{} vs {}",
            r.rate,
            c.rate
        );
        // the clean windows weigh alike (the fluctuation dominates their u): the plain mean
        let plain = clean.iter().map(|w| w.rate).sum::<f64>() / clean.len() as f64;
        assert!((c.rate - plain).abs() < 1e-12);
        assert!(
            (r.effective_windows - 97.0).abs() < 0.01,
            "{}",
            r.effective_windows
        );
        // 1.4826·MAD of a sinusoid is 1.05 times its amplitude (its sd is 0.71 times)
        assert!(
            r.fluctuation > 5e-3 && r.fluctuation < 1.2e-2,
            "{}",
            r.fluctuation
        );
        let plain_u = w.iter().map(|w| w.u).sum::<f64>() / 100.0;
        assert!(plain_u > 30.0 * r.u);
    }

    /// The table's rate with a ripple (36 per turn at 20 and 90 °/s, 0.018 °/s RMS) and white
    /// fluctuation, 10 ms windows over a 3 s dwell, at a random phase: the mean of every
    /// window is the dwell's mean (no sampling term); one window in five (what polling
    /// `/status` kept), or a block of 0.37 s missing, leave a sampling error whose scatter over
    /// 600 dwells the gap term covers (stated `u_gap` >= 0.9 times the scatter). It is a
    /// bound: a periodic ripple sampled at drifting phases averages better than a random
    /// fluctuation (one in five: 2 to 8 times the scatter here; asserted below 10), and such a
    /// step is flagged (coverage below [`crate::analysis::MIN_COVERAGE`]).
    #[test]
    fn missing_windows_add_their_sampling_error_to_the_tables_u() {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        let z = Normal::new(0.0, 1.0).unwrap();
        let amp = 0.018 * std::f64::consts::SQRT_2;
        // the scatter's relative sd is 1/sqrt(2·600) = 2.9 %: 0.9 is 3.5 of them below
        const DRAWS: usize = 600;
        for rate in [20.0f64, 90.0] {
            let f_ripple = 36.0 * rate / 360.0;
            for (name, keep) in [
                (
                    "one in five",
                    &(|i: usize| i.is_multiple_of(5)) as &dyn Fn(usize) -> bool,
                ),
                ("0.37 s missing", &(|i: usize| !(100..137).contains(&i))),
                ("all", &(|_| true)),
            ] {
                let (mut errs, mut stated) = (Vec::new(), Vec::new());
                for _ in 0..DRAWS {
                    let phase = rng.random::<f64>() * std::f64::consts::TAU;
                    let all: Vec<WindowRate> = (0..300)
                        .map(|i| {
                            let (a, b) = (i as f64 * 0.01, (i + 1) as f64 * 0.01);
                            let w = std::f64::consts::TAU * f_ripple;
                            // the ripple's mean over the window, and a white fluctuation
                            let ripple =
                                amp * ((w * a + phase).cos() - (w * b + phase).cos()) / (w * 0.01);
                            WindowRate {
                                t: b,
                                window_s: 0.01,
                                rate: rate + ripple + 0.005 * z.sample(&mut rng),
                                u: 1e-6,
                            }
                        })
                        .collect();
                    let truth = all.iter().map(|w| w.rate).sum::<f64>() / 300.0;
                    let kept: Vec<WindowRate> = all
                        .iter()
                        .enumerate()
                        .filter(|(i, _)| keep(*i))
                        .map(|(_, w)| *w)
                        .collect();
                    let r = input_rate(&kept, 0.0, 3.0, 1.0).unwrap();
                    errs.push(r.rate - truth);
                    stated.push(r.gap_u);
                }
                let sd = (errs.iter().map(|e| e * e).sum::<f64>() / DRAWS as f64).sqrt();
                let u = (stated.iter().map(|e| e * e).sum::<f64>() / DRAWS as f64).sqrt();
                println!("{rate} °/s, {name}: scatter {sd:.2e}, stated gap u {u:.2e}");
                if name == "all" {
                    assert!(sd < 1e-12 && u == 0.0, "{sd} {u}");
                } else {
                    assert!(u >= 0.9 * sd, "{rate} °/s, {name}: {u} vs {sd}");
                    if name == "one in five" {
                        assert!(u <= 10.0 * sd, "{rate} °/s, {name}: {u} vs {sd}");
                    }
                }
            }
        }
    }

    /// A DUT of SF 2 on a table whose rate ripples (0.5 Hz, far above the DUT's noise): its
    /// residual against the reference (10 ms windows) is the DUT's constant offset to within
    /// the interpolation's error, and a window outside the dwell (a ramp's) is not used.
    #[test]
    fn the_residual_against_the_reference_removes_the_tables_ripple() {
        let rate = |t: f64| 1.0 + 0.05 * (std::f64::consts::TAU * 0.5 * t).sin();
        let mean = |a: f64, b: f64| {
            let w = std::f64::consts::TAU * 0.5;
            1.0 - 0.05 * ((w * b).cos() - (w * a).cos()) / (w * (b - a))
        };
        let mut reference: Vec<WindowRate> = (1..=400)
            .map(|i| {
                let b = i as f64 * 0.01;
                WindowRate {
                    t: b,
                    window_s: 0.01,
                    rate: mean(b - 0.01, b),
                    u: 1e-6,
                }
            })
            .collect();
        // a window ending at the dwell's start, at a ramp's rate: outside
        reference.insert(
            0,
            WindowRate {
                t: 0.0,
                window_s: 0.01,
                rate: 9.0,
                u: 1e-6,
            },
        );
        let dut: Vec<(f64, f64)> = (0..400)
            .map(|i| {
                let t = 0.003 + i as f64 * 0.01;
                (t, 2.0 * rate(t) + 0.1)
            })
            .collect();
        let r = reference_residuals(&dut, &reference, (0.0, 4.0), 2.0).unwrap();
        assert_eq!(r.len(), 400);
        let worst = r.iter().map(|(_, v)| (v - 0.1).abs()).fold(0.0, f64::max);
        // the raw output swings by ±0.1; the residual by the interpolation's error only
        assert!(worst < 1e-4, "{worst}");
        assert!(reference_residuals(&dut, &reference, (10.0, 11.0), 2.0).is_none());
    }

    /// A dwell whose reference holds a few coarse windows off by about their own `u` (5 % of
    /// them, `u` 50 times the others', as a starved estimator gives): the input rate weighs
    /// them as nothing, and the DUT's `u` from the residual stays its own white noise's
    /// (`σ/√n`), not the coarse windows' error. Before they were left out of the residual's
    /// reference, that `u` came out 6 times the DUT's own here (`all`).
    #[test]
    fn coarse_windows_are_left_out_of_the_duts_residual() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand::rngs::StdRng::seed_from_u64(14);
        let unit = Normal::new(0.0, 1.0).unwrap();
        let (u_fine, u_coarse, sigma) = (0.01, 0.5, 0.02);
        let mut coarse = 0;
        let reference: Vec<WindowRate> = (1..=400)
            .map(|i| {
                let u = if i % 20 == 7 { u_coarse } else { u_fine };
                coarse += usize::from(u == u_coarse);
                WindowRate {
                    t: i as f64 * 0.01,
                    window_s: 0.01,
                    rate: 1.0 + u * unit.sample(&mut rng),
                    u,
                }
            })
            .collect();
        let dut: Vec<(f64, f64)> = (0..400)
            .map(|i| (0.005 + i as f64 * 0.01, 1.0 + sigma * unit.sample(&mut rng)))
            .collect();
        let own = sigma / 400f64.sqrt();
        let x = input_rate(&reference, 0.0, 4.0, 1.0).unwrap();
        let r = reference_residuals(&dut, &reference, (0.0, 4.0), 1.0).unwrap();
        let u = dut_mean(&r).unwrap().u;
        // what the residual against every window gives (the coarse ones' errors in it)
        let every: Vec<WindowRate> = reference
            .iter()
            .map(|w| WindowRate { u: u_fine, ..*w })
            .collect();
        let all = dut_mean(&reference_residuals(&dut, &every, (0.0, 4.0), 1.0).unwrap())
            .unwrap()
            .u;
        println!(
            "{coarse} coarse windows of 400: DUT u {u:.3e} (own {own:.3e}; against every \
             window {all:.3e}); x {:.5} ± {:.2e}",
            x.rate, x.u
        );
        assert!(
            (u / own - 1.0).abs() < 0.25,
            "DUT u {u} against its own {own}"
        );
        assert!(all > 4.0 * own, "the coarse windows do not show: {all}");
        assert!(
            (x.rate - 1.0).abs() < 3.0 * u_fine / 400f64.sqrt() + 1e-3,
            "{x:?}"
        );
    }

    /// Six dwells of white noise, one of them with ten times the noise (a transient): that
    /// step is flagged, and its noise, pooled, raises every step's u alike (the weights stay
    /// equal). Over 300 sets of clean dwells at most 2 of 1800 are flagged.
    #[test]
    fn an_outlier_dwell_is_flagged_and_pooled() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let z = Normal::new(0.0, 1.0).unwrap();
        let mut dwell = |sigma: f64| {
            let samples: Vec<(f64, f64)> = (0..300)
                .map(|i| (i as f64 * 0.01, sigma * z.sample(&mut rng)))
                .collect();
            dut_mean(&samples).unwrap()
        };
        let mut flagged = 0;
        for _ in 0..300 {
            let clean: Vec<DutMean> = (0..6).map(|_| dwell(0.005)).collect();
            flagged += pooled_u(&clean).0.iter().filter(|p| p.outlier).count();
        }
        println!("{flagged} of 1800 clean dwells flagged");
        assert!(flagged <= 2, "{flagged} clean dwells of 1800 flagged");
        let mut means: Vec<DutMean> = (0..5).map(|_| dwell(0.005)).collect();
        means.insert(2, dwell(0.05));
        let pooled: Vec<(f64, bool)> = pooled_u(&means)
            .0
            .iter()
            .map(|p| (p.u, p.outlier))
            .collect();
        let flags: Vec<bool> = pooled.iter().map(|p| p.1).collect();
        assert_eq!(flags, [false, false, true, false, false, false]);
        // equal dwells: one u for all, about sqrt((5 + 100)/6) = 4.2 times the clean one
        let clean = 0.005 / 300f64.sqrt();
        for (u, _) in &pooled {
            assert!((u - pooled[0].0).abs() < 1e-12 * u);
            assert!(u / clean > 2.5 && u / clean < 7.0, "{u} vs {clean}");
        }
    }

    #[test]
    fn dut_mean_u_is_sigma_over_sqrt_n_for_white_noise_and_larger_when_correlated() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let nd = Normal::new(0.0, 1.0).unwrap();
        let n = 4096;
        let white: Vec<(f64, f64)> = (0..n)
            .map(|i| (i as f64 * 0.01, nd.sample(&mut rng)))
            .collect();
        let u = dut_mean(&white).unwrap().u;
        let expect = 1.0 / (n as f64).sqrt();
        assert!(u > 0.6 * expect && u < 1.8 * expect, "{u} vs {expect}");
        // AR(1) with φ = 0.95: the mean's std is σ·sqrt((1+φ)/(1−φ))/√n, ~6× the naive one
        let phi: f64 = 0.95;
        let mut v = 0.0;
        let ar: Vec<(f64, f64)> = (0..n)
            .map(|i| {
                v = phi * v + (1.0 - phi * phi).sqrt() * nd.sample(&mut rng);
                (i as f64 * 0.01, v)
            })
            .collect();
        let dm = dut_mean(&ar).unwrap();
        println!("{:?}", dm.model);
        for p in &dm.avar {
            println!(
                "m {} avar {:.4e} model {:.4e} edf {:.1}",
                p.m,
                p.avar,
                dm.model.unwrap().avar(p.m as f64),
                p.edf
            );
        }
        let u = dm.u;
        let truth = ((1.0 + phi) / (1.0 - phi)).sqrt() / (n as f64).sqrt();
        assert!(u > 0.6 * truth && u < 1.8 * truth, "{u} vs {truth}");
        assert!(dut_mean(&white[..5]).unwrap_err().contains("at least 8"));
    }
}
