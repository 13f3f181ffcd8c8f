//! The encoder's latch-time law, learned online from its own angles (`[service.can]
//! encoder_time_u = "learned"`; `docs/config.md`, "The encoder's own time uncertainty").
//!
//! The model: a TPDO stamped with the SYNC it answers at `t_i` (µs), with a round trip `e_i` µs
//! over its COB-ID's floor (`Stamp::Sync`'s excess), carries an angle its node latched at
//! `t_i + c + a·e_i + ε_i`, `ε_i ~ N(0, r_b·(s² + k²·e_i²))`. `c` is a constant that no rate
//! sees; `a` (µs of latch delay per µs of excess), `s` (µs) and `k` are learned, and so is
//! `r_b`, a scale per bin `b` of excess ([`BIN_EDGES_US`], a factor 2 apart): the excess is the
//! sum of the SYNC's way out (before the latch) and the TPDO's way back (after it), and where
//! one or the other alone is late the latch delay is far from `a·e` on either side, a spread
//! that `k` alone does not follow. Each sample's stamp moves by `a·e_i` and carries
//! `u_i = √(r_b·(s² + k²·e_i²) + var(a)·e_i²)` ([`TimeLaw::time`]).
//!
//! How: the samples go, in stamp order, into blocks of [`BLOCK`] consecutive ones. Read at its
//! SYNC's time, sample `i`'s angle is off the table's motion by `ω_i·(c + a·e_i + ε_i)` plus its
//! random error (σ_θ). A block is fitted twice by least squares:
//! 1. a cubic in the SYNC time, unweighted, for the rate `ω_i` at each sample;
//! 2. the cubic and the column `ω_i·e_i` together, each sample weighted by its variance under
//!    the current law, `ω_i²(s² + k²e_i²) + σ_θ²`: the column's coefficient is the block's `a`
//!    (the joint fit is the regression of the angle residuals on the excess, with the excess
//!    cleared of what the cubic explains, Frisch–Waugh), with its precision.
//!
//! The second fit's residuals `ρ_i`, less the angle noise and the fit's own share (the leverage
//! `h_i`), give `z_i = (ρ_i²/(1 − h_i) − σ_θ²)/ω_i²`, whose expectation is `s² + k²e_i²`; `z` is
//! regressed on `[1, e²]`, each sample weighted by `1/(2·v_i²)` with `v_i = s² + k²e_i² +
//! σ_θ²/ω_i²` (its variance, Gaussian), under `s², k² ≥ 0`. So a block's weight is the time
//! signal it carries: at rest and at 0.01 °/s (`ω·s` far below σ_θ) it has none and the law
//! stays where it was, at the start the prior. Per bin, the same `z` are averaged, each weighted
//! by `(τ_i/v_i)²` (`τ_i` its time variance under the law: 1 without angle noise), with their
//! `e²`: the bin's scale is its mean `z` over the parametric law's `s² + k²·ē²` at its mean `e²`,
//! the parametric law (scale 1) worth [`BIN_PRIOR_SAMPLES`] samples, so a bin with few samples
//! keeps about the parametric spread, and one with many its own.
//!
//! Pooled: the blocks' statistics (the `a` precisions and precision-weighted estimates, the
//! variance regression's normal equations, the bins' sums) are summed with an exponential
//! forgetting of `1 − 1/`[`MEMORY`] per sample, in stamp order, plus a prior that does not
//! fade: the round-trip model's constants and the channel's `time_jitter_s` ([`LatchPrior`]),
//! worth [`PRIOR_SAMPLES`] noise-free samples for `a` and [`VAR_PRIOR_SAMPLES`] for the
//! variance, which it holds as a prior on the variance's log (a scale: it pulls by the ratio of
//! its variance to the law's, not by their difference).
//!
//! Robust: a block whose misfit under the current law (`χ²/dof` of the second fit) exceeds
//! [`MISFIT`] — a step in the rate, an absurd angle — is dropped and counted, unless it is the
//! [`FORCE_AFTER`]-th in a row (the law, not the blocks, is then wrong, as when the host's load
//! jumps); a gap of more than [`MAX_GAP_US`] ends the block unfitted, a sample whose stamp is
//! not after the block's last is left out;
//! the angles are unwrapped within a block; each `z` is clipped at [`CLIP`] times its expected
//! variance; `a`, `s`, `k` and the scales are bounded ([`A_RANGE`], [`S_RANGE_US`], [`K_MAX`],
//! [`SCALE_RANGE`]).
//!
//! Deterministic: integer-µs times and excesses, f64 arithmetic in a fixed order, updated per
//! sample in stamp order: replay, from the recorded frames, derives the same law bit for bit.

// Small dense linear algebra over fixed arrays: indices read as the formulas do.
#![allow(clippy::needless_range_loop)]

use nalgebra::{Cholesky, DMatrix, DVector, Dyn};
use ratebench_core::angle::wrap_pi;

/// Samples in a block: 128 ms at a 250 Hz SYNC. Short, so that a cubic follows the table's
/// motion over it (at 100 °/s the torque ripple's 32nd harmonic, 8.9 Hz, leaves about 1e-6 rad,
/// 0.6 µs of time: nothing against `s`), long enough for a fit with 27 degrees of freedom.
pub const BLOCK: usize = 32;

/// The memory, samples: the pooled statistics fade by `1 − 1/MEMORY` per sample (16 s at
/// 250 Hz). Long enough for `s²` to within about 2 % (`√(2/MEMORY)`), short enough to follow a
/// host whose load changes over tens of seconds.
pub const MEMORY: f64 = 4096.0;

/// The prior's weight: that of this many samples with no angle noise (about two blocks at
/// 100 °/s for `a`).
pub const PRIOR_SAMPLES: f64 = 64.0;

/// The variance prior's weight: that of this many samples with no angle noise, at each of its
/// two excesses (`s²` at 0, `s² + k²e²` at 400 µs). Few: the prior sets the law
/// before the first blocks and keeps the regression defined where the samples' excesses do not
/// tell `s` from `k`; more would hold a host far from the prior off its own spread.
pub const VAR_PRIOR_SAMPLES: f64 = 16.0;

/// The excess at which the prior's pseudo-samples for `a` sit, µs (a typical one).
const PRIOR_EXCESS_A_US: f64 = 100.0;

/// The excess at which the prior's pseudo-samples for `k` sit, µs (a long one).
const PRIOR_EXCESS_K_US: f64 = 400.0;

/// The largest `χ²/dof` of a block that is taken as it is (an honest block's has a standard
/// deviation of 0.27 at 27 degrees of freedom; a law 3 times too narrow gives 9).
pub const MISFIT: f64 = 9.0;

/// After this many blocks in a row beyond [`MISFIT`], the next such block is taken: the law is
/// what is wrong.
pub const FORCE_AFTER: u32 = 4;

/// Each `z` is clipped at this many times its expected value plus the angle noise's (a 5σ
/// residual).
pub const CLIP: f64 = 25.0;

/// Least time signal a block must carry at each of its samples, as `(ω·s)²/σ_θ²`.
const SIGNAL_MIN: f64 = 0.01;

/// The largest gap between two SYNC stamps within a block, µs.
pub const MAX_GAP_US: u64 = 50_000;

/// The range of `a`: the node latches between the SYNC's hand-over and the TPDO's receipt.
pub const A_RANGE: (f64, f64) = (0.0, 1.0);

/// The range of `s`, µs.
pub const S_RANGE_US: (f64, f64) = (1.0, 5000.0);

/// The largest `k`: the spread of the latch within an excess cannot exceed the excess.
pub const K_MAX: f64 = 1.0;

/// Coefficients of the second fit: the cubic and the shift column.
const P: usize = 5;

/// The upper edges of the bins of excess, µs, a factor 2 apart (the last bin is open): each
/// bin learns how far the spread of its samples' latch times is off the parametric law's.
pub const BIN_EDGES_US: [u64; 8] = [16, 32, 64, 128, 256, 512, 1024, 2048];

/// The number of bins of excess.
pub const BINS: usize = BIN_EDGES_US.len() + 1;

/// The parametric law's weight in each bin's scale: that of this many samples with no angle
/// noise.
pub const BIN_PRIOR_SAMPLES: f64 = 32.0;

/// The range of a bin's scale (of the variance). At least 1: a bin widens the parametric law
/// where that under-states its samples, never narrows it. The residuals of a block's fit see
/// each sample's own spread, not how successive samples' errors go together, which a rate over
/// a few samples does see: live, bins narrowed to 0.4 where the law's few-µs excesses are left
/// the encoder's rates over-confident (RMS(z) 1.24 at 100 °/s).
pub const SCALE_RANGE: (f64, f64) = (1.0, 25.0);

/// The bin of an excess, µs.
pub fn bin_of(excess_us: u64) -> usize {
    BIN_EDGES_US.partition_point(|&e| e <= excess_us)
}

/// The bins' names, `lo-hi` in µs (`2048-` the open one), as the metrics label them.
pub fn bin_names() -> [String; BINS] {
    std::array::from_fn(|i| {
        let lo = if i == 0 { 0 } else { BIN_EDGES_US[i - 1] };
        match BIN_EDGES_US.get(i) {
            Some(hi) => format!("{lo}-{hi}"),
            None => format!("{lo}-"),
        }
    })
}

/// The prior law, and the angle noise the learner takes off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatchPrior {
    /// `a`: µs of latch delay per µs of excess.
    pub shift: f64,
    /// `s`, µs: the channel's `time_jitter_s`.
    pub jitter_us: f64,
    /// `k`: µs of spread per µs of excess.
    pub spread: f64,
    /// One angle reading's random error (quantisation included), rad.
    pub sigma_rad: f64,
}

/// The law a sample's stamp and u come from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeLaw {
    /// µs of latch delay per µs of excess.
    pub a: f64,
    /// The variance of `a`'s estimate.
    pub a_var: f64,
    /// The spread that the excess does not explain, µs.
    pub s_us: f64,
    /// µs of spread per µs of excess.
    pub k: f64,
    /// Per bin of excess ([`bin_of`]), the factor on the parametric variance `s² + k²e²`.
    pub scale: [f64; BINS],
    /// Per bin, the samples its scale rests on (without angle noise, with the forgetting;
    /// the parametric law counts as [`BIN_PRIOR_SAMPLES`] more).
    pub bin_samples: [f64; BINS],
}

impl TimeLaw {
    /// The variance of the latch time about the shifted stamp for an excess `e` µs, µs²:
    /// `r_b·(s² + k²e²)`, `r_b` the scale of `e`'s bin (without `a`'s own uncertainty).
    pub fn spread_us2(&self, excess_us: u64) -> f64 {
        let e = excess_us as f64;
        self.scale[bin_of(excess_us)] * (self.s_us * self.s_us + (self.k * e).powi(2))
    }

    /// For a sample whose TPDO's round trip was `excess_us` over the floor: how far its stamp
    /// moves later (`a·e`, rounded, at most `cap_us`), µs, and the standard uncertainty of the
    /// stamp moved, s: `√(r_b·(s² + k²e²) + var(a)·e² + short²)`, `r_b` the scale of `e`'s
    /// bin and `short` what the cap left out.
    pub fn time(&self, excess_us: u64, cap_us: u64) -> (u64, f64) {
        let e = excess_us as f64;
        let want = (self.a * e).round();
        let want = if want > 0.0 { want as u64 } else { 0 };
        let shift = want.min(cap_us);
        let short = (want - shift) as f64;
        let var = self.spread_us2(excess_us) + self.a_var * e * e + short * short;
        (shift, var.sqrt() * 1e-6)
    }
}

/// What became of the blocks.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LatchCounts {
    /// Taken into the law.
    pub used: u64,
    /// Too little time signal (at rest, slow).
    pub quiet: u64,
    /// Dropped for their misfit ([`MISFIT`]).
    pub misfit: u64,
    /// Ended by a gap or an angle that is not finite.
    pub broken: u64,
    /// Samples left out for a stamp not after the block's last (a TPDO that took the same
    /// SYNC as the one before it, most likely latched on another).
    pub skipped: u64,
}

/// One sample of a block.
#[derive(Debug, Clone, Copy)]
struct Point {
    t_us: u64,
    excess_us: u64,
    angle: f64,
}

/// A block's statistics.
#[derive(Debug, Clone, Copy, Default)]
struct BlockStats {
    /// `a`'s precision and precision times estimate.
    sxx: f64,
    sxy: f64,
    /// The variance regression's normal equations: `Σq`, `Σq·e²`, `Σq·e⁴`; `Σq·z`, `Σq·z·e²`.
    m: [f64; 3],
    b: [f64; 2],
    /// Per bin of excess: `Σw`, `Σw·z` and `Σw·e²`, `w` a sample's weight in its bin's mean
    /// `z` (1 without angle noise).
    bin_w: [f64; BINS],
    bin_z: [f64; BINS],
    bin_e2: [f64; BINS],
    /// `χ²/dof` of the second fit.
    chi2: f64,
}

/// Why a block gave nothing.
enum Skip {
    Quiet,
    Broken,
}

/// The learner (see the module's documentation).
#[derive(Debug, Clone)]
pub struct LatchLearner {
    prior: LatchPrior,
    law: TimeLaw,
    block: Vec<Point>,
    /// Samples since the statistics last faded.
    pending: u32,
    sxx: f64,
    sxy: f64,
    m: [f64; 3],
    b: [f64; 2],
    bin_w: [f64; BINS],
    bin_z: [f64; BINS],
    bin_e2: [f64; BINS],
    misfits_in_row: u32,
    counts: LatchCounts,
}

impl LatchLearner {
    /// A learner at `prior`.
    pub fn new(prior: LatchPrior) -> Self {
        // Within the bounds (a channel with no `time_jitter_s` has a prior `s` of 1 µs).
        let prior = LatchPrior {
            shift: prior.shift.clamp(A_RANGE.0, A_RANGE.1),
            jitter_us: prior.jitter_us.clamp(S_RANGE_US.0, S_RANGE_US.1),
            spread: prior.spread.clamp(0.0, K_MAX),
            sigma_rad: prior.sigma_rad,
        };
        let mut l = LatchLearner {
            prior,
            law: TimeLaw {
                a: prior.shift,
                a_var: 0.0,
                s_us: prior.jitter_us,
                k: prior.spread,
                scale: [1.0; BINS],
                bin_samples: [0.0; BINS],
            },
            block: Vec::with_capacity(BLOCK),
            pending: 0,
            sxx: 0.0,
            sxy: 0.0,
            m: [0.0; 3],
            b: [0.0; 2],
            bin_w: [0.0; BINS],
            bin_z: [0.0; BINS],
            bin_e2: [0.0; BINS],
            misfits_in_row: 0,
            counts: LatchCounts::default(),
        };
        l.law = l.solve();
        l
    }

    /// The current law.
    pub fn law(&self) -> TimeLaw {
        self.law
    }

    /// What became of the blocks so far.
    pub fn counts(&self) -> LatchCounts {
        self.counts
    }

    /// A sample stamped with its SYNC's time `t_us` (before any shift), its TPDO's excess
    /// `excess_us` and its angle `angle` (rad, as read: the learner unwraps).
    pub fn push(&mut self, t_us: u64, excess_us: u64, angle: f64) {
        self.pending = self.pending.saturating_add(1);
        if self.block.last().is_some_and(|p| t_us <= p.t_us) {
            self.counts.skipped += 1;
            return;
        }
        let breaks = self
            .block
            .last()
            .is_some_and(|p| t_us - p.t_us > MAX_GAP_US);
        if breaks || !angle.is_finite() {
            if !self.block.is_empty() {
                self.counts.broken += 1;
                self.block.clear();
            }
            if !angle.is_finite() {
                return;
            }
        }
        self.block.push(Point {
            t_us,
            excess_us,
            angle,
        });
        if self.block.len() == BLOCK {
            self.end_block();
        }
    }

    /// Fits the full block, pools it (or counts why not) and clears it.
    fn end_block(&mut self) {
        let fit = self.fit();
        self.block.clear();
        let fade = (1.0 - 1.0 / MEMORY).powi(self.pending as i32);
        self.pending = 0;
        self.sxx *= fade;
        self.sxy *= fade;
        for m in &mut self.m {
            *m *= fade;
        }
        let bins = self
            .bin_w
            .iter_mut()
            .chain(&mut self.bin_z)
            .chain(&mut self.bin_e2);
        for b in self.b.iter_mut().chain(bins) {
            *b *= fade;
        }
        let st = match fit {
            Ok(st) => st,
            Err(Skip::Quiet) => {
                self.counts.quiet += 1;
                return;
            }
            Err(Skip::Broken) => {
                self.counts.broken += 1;
                return;
            }
        };
        if st.chi2.is_nan() || st.chi2 > MISFIT {
            self.misfits_in_row += 1;
            if self.misfits_in_row < FORCE_AFTER || !st.chi2.is_finite() {
                self.counts.misfit += 1;
                return;
            }
        }
        self.misfits_in_row = 0;
        self.counts.used += 1;
        self.sxx += st.sxx;
        self.sxy += st.sxy;
        for i in 0..3 {
            self.m[i] += st.m[i];
        }
        for i in 0..2 {
            self.b[i] += st.b[i];
        }
        for i in 0..BINS {
            self.bin_w[i] += st.bin_w[i];
            self.bin_z[i] += st.bin_z[i];
            self.bin_e2[i] += st.bin_e2[i];
        }
        self.law = self.solve();
    }

    /// The prior's statistics: `a`'s precision, and the variance regression's normal
    /// equations. For `a`, [`PRIOR_SAMPLES`] noise-free pseudo-samples at excess
    /// `PRIOR_EXCESS_A_US`. For `s`, `k`, [`VAR_PRIOR_SAMPLES`] each at excess 0 and
    /// `PRIOR_EXCESS_K_US`, a prior on the log of the variance there (a scale), linearised at
    /// the current law `v`: a pseudo-sample of value `v·(1 + ln(z_p/v))` (`z_p` the prior's
    /// variance) and weight `1/(2v²)`, a sample's under the law (`ln z` of one sample has a
    /// variance of about 2). So the prior counts as that many samples whatever the host's
    /// jitter, and pulls by the log of the ratio of its variance to the law's, not by their
    /// difference: taken as values of `z`, a prior 20 times a quiet host's variance and worth
    /// 64 of its 2500 samples would move `s²` by half.
    fn prior_stats(&self) -> (f64, [f64; 3], [f64; 2]) {
        let p = self.prior;
        let law = self.law;
        let (s2, k2) = (p.jitter_us * p.jitter_us, p.spread * p.spread);
        let (ls2, lk2) = (law.s_us * law.s_us, law.k * law.k);
        let ea2 = PRIOR_EXCESS_A_US * PRIOR_EXCESS_A_US;
        let pa = PRIOR_SAMPLES * ea2 / (ls2 + lk2 * ea2);
        let ek2 = PRIOR_EXCESS_K_US * PRIOR_EXCESS_K_US;
        let vk = ls2 + lk2 * ek2;
        let toward = |zp: f64, v: f64| v * (1.0 + (zp / v).ln());
        let (z0, zk) = (toward(s2, ls2), toward(s2 + k2 * ek2, vk));
        let q0 = VAR_PRIOR_SAMPLES / (2.0 * ls2 * ls2);
        let qk = VAR_PRIOR_SAMPLES / (2.0 * vk * vk);
        (
            pa,
            [q0 + qk, qk * ek2, qk * ek2 * ek2],
            [q0 * z0 + qk * zk, qk * zk * ek2],
        )
    }

    /// The law from the pooled statistics and the prior, within its bounds.
    fn solve(&self) -> TimeLaw {
        let (pa, m0, b0) = self.prior_stats();
        let prec = pa + self.sxx;
        let a = ((pa * self.prior.shift + self.sxy) / prec).clamp(A_RANGE.0, A_RANGE.1);
        let m = [m0[0] + self.m[0], m0[1] + self.m[1], m0[2] + self.m[2]];
        let b = [b0[0] + self.b[0], b0[1] + self.b[1]];
        let (s2, k2) = non_negative_2x2(m, b);
        let s2 = if s2.is_finite() {
            s2
        } else {
            self.prior.jitter_us * self.prior.jitter_us
        };
        let k2 = if k2.is_finite() {
            k2
        } else {
            self.prior.spread * self.prior.spread
        };
        let s_us = s2.sqrt().clamp(S_RANGE_US.0, S_RANGE_US.1);
        let k = k2.sqrt().min(K_MAX);
        // A bin's scale: its samples' mean `z` over the parametric law's mean there (at their
        // mean `e²`), with the parametric law worth BIN_PRIOR_SAMPLES samples: a bin with few
        // samples keeps about the parametric spread. Both from the current law's `s` and `k`,
        // so that the product follows the host when `s` and `k` do.
        let mut scale = [1.0; BINS];
        for (i, r) in scale.iter_mut().enumerate() {
            let w = self.bin_w[i];
            if w <= 0.0 {
                continue;
            }
            let p = s_us * s_us + k * k * (self.bin_e2[i] / w);
            let x = (self.bin_z[i] + BIN_PRIOR_SAMPLES * p) / ((w + BIN_PRIOR_SAMPLES) * p);
            if x.is_finite() {
                *r = x.clamp(SCALE_RANGE.0, SCALE_RANGE.1);
            }
        }
        TimeLaw {
            a,
            a_var: 1.0 / prec,
            s_us,
            k,
            scale,
            bin_samples: self.bin_w,
        }
    }

    /// The block's statistics under the current law (see the module's documentation).
    fn fit(&self) -> Result<BlockStats, Skip> {
        let pts = &self.block;
        let n = pts.len();
        let t0 = pts[0].t_us;
        let half = (pts[n - 1].t_us - t0) as f64 / 2.0;
        if half <= 0.0 {
            return Err(Skip::Broken);
        }
        let mut tau = [0.0; BLOCK];
        let mut th = [0.0; BLOCK];
        for i in 0..n {
            tau[i] = ((pts[i].t_us - t0) as f64 - half) / half;
            if i > 0 {
                th[i] = th[i - 1] + wrap_pi(pts[i].angle - pts[i - 1].angle);
            }
        }
        // 1. The cubic, for the rate at each sample (rad/µs).
        let mut omega = [0.0; BLOCK];
        {
            let mut nm = [[0.0; P]; P];
            let mut r = [0.0; P];
            for i in 0..n {
                let d = basis(tau[i], 0.0);
                accumulate(&mut nm, &mut r, &d, 1.0, th[i], 4);
            }
            let c = solve_spd(&nm, &r, 4).ok_or(Skip::Broken)?;
            for i in 0..n {
                let x = tau[i];
                omega[i] = (c[1] + 2.0 * c[2] * x + 3.0 * c[3] * x * x) / half;
            }
        }
        let law = self.law;
        let s2 = law.s_us * law.s_us;
        let sig2 = self.prior.sigma_rad * self.prior.sigma_rad;
        let min_w2 = omega[..n].iter().fold(f64::INFINITY, |m, w| m.min(w * w));
        let signal = min_w2 * s2;
        if signal.is_nan() || signal < SIGNAL_MIN * sig2 {
            return Err(Skip::Quiet);
        }
        self.second_fit(&tau[..n], &th[..n], &omega[..n], sig2)
    }

    /// The joint fit of the cubic and the shift column, and the block's statistics from it.
    fn second_fit(
        &self,
        tau: &[f64],
        th: &[f64],
        omega: &[f64],
        sig2: f64,
    ) -> Result<BlockStats, Skip> {
        let pts = &self.block;
        let n = tau.len();
        let law = self.law;
        let (s2, k2) = (law.s_us * law.s_us, law.k * law.k);
        let e = |i: usize| pts[i].excess_us as f64;
        // Each sample's latch-time variance under the current law, its bin's scale in.
        let tv = |i: usize| law.spread_us2(pts[i].excess_us);
        // The shift column scaled to at most 1, the weights relative to 1/σ_θ² (at most 1): the
        // normal matrix stays well conditioned at every rate.
        let xs = (0..n).fold(0.0f64, |m, i| m.max((omega[i] * e(i)).abs()));
        let cols = if xs > 0.0 { P } else { P - 1 };
        let wn = |i: usize| sig2 / (omega[i] * omega[i] * tv(i) + sig2);
        let row = |i: usize| basis(tau[i], if xs > 0.0 { omega[i] * e(i) / xs } else { 0.0 });
        let mut nm = [[0.0; P]; P];
        let mut r = [0.0; P];
        for i in 0..n {
            accumulate(&mut nm, &mut r, &row(i), wn(i), th[i], cols);
        }
        let inv = invert_spd(&nm, cols).ok_or(Skip::Broken)?;
        let mut beta = [0.0; P];
        for (j, b) in beta.iter_mut().enumerate().take(cols) {
            *b = (0..cols).map(|l| inv[j][l] * r[l]).sum();
        }
        let mut st = BlockStats::default();
        if xs > 0.0 {
            let var = sig2 * inv[P - 1][P - 1] / (xs * xs);
            st.sxx = 1.0 / var;
            st.sxy = beta[P - 1] / xs / var;
        }
        let mut chi2 = 0.0;
        for i in 0..n {
            let d = row(i);
            let fit: f64 = (0..cols).map(|j| d[j] * beta[j]).sum();
            let rho = th[i] - fit;
            let w = wn(i);
            chi2 += w * rho * rho / sig2;
            let mut h = 0.0;
            for j in 0..cols {
                for l in 0..cols {
                    h += d[j] * inv[j][l] * d[l];
                }
            }
            let h = w * h;
            if h.is_nan() || h >= 1.0 {
                continue;
            }
            let w2 = omega[i] * omega[i];
            // `v` under the parametric law for the regression on `[1, e²]` (that law is what it
            // fits) and for the clip: a bin whose scale is below 1 does not clip its own
            // samples harder, which would narrow it further.
            let e2 = e(i) * e(i);
            let v = s2 + k2 * e2 + sig2 / w2;
            let z = ((rho * rho / (1.0 - h) - sig2) / w2).min(CLIP * v.max(tv(i) + sig2 / w2));
            let q = 1.0 / (2.0 * v * v);
            st.m[0] += q;
            st.m[1] += q * e2;
            st.m[2] += q * e2 * e2;
            st.b[0] += q * z;
            st.b[1] += q * z * e2;
            // The bin's weight: the time signal's share of the sample's variance, squared (as
            // `q`, but 1 without angle noise whatever the law, as the prior's samples).
            let b = bin_of(pts[i].excess_us);
            let wb = (tv(i) / (tv(i) + sig2 / w2)).powi(2);
            st.bin_w[b] += wb;
            st.bin_z[b] += wb * z;
            st.bin_e2[b] += wb * e2;
        }
        st.chi2 = chi2 / (n - cols) as f64;
        Ok(st)
    }
}

/// The second fit's row: `1, τ, τ², τ³, x`.
fn basis(tau: f64, x: f64) -> [f64; P] {
    [1.0, tau, tau * tau, tau * tau * tau, x]
}

/// Adds `w·d·dᵀ` and `w·d·y` to the normal equations, over the first `cols` coefficients.
fn accumulate(nm: &mut [[f64; P]; P], r: &mut [f64; P], d: &[f64; P], w: f64, y: f64, cols: usize) {
    for j in 0..cols {
        r[j] += w * d[j] * y;
        for l in 0..cols {
            nm[j][l] += w * d[j] * d[l];
        }
    }
}

/// The leading `cols × cols` block of `a`, Cholesky-factored (nalgebra); `None` when it is not
/// positive definite (a NaN included).
fn cholesky(a: &[[f64; P]; P], cols: usize) -> Option<Cholesky<f64, Dyn>> {
    DMatrix::from_fn(cols, cols, |i, j| a[i][j]).cholesky()
}

/// Solves `a·x = b` over the leading `cols` coefficients (`a` symmetric positive definite).
fn solve_spd(a: &[[f64; P]; P], b: &[f64; P], cols: usize) -> Option<[f64; P]> {
    let x = cholesky(a, cols)?.solve(&DVector::from_column_slice(&b[..cols]));
    let mut out = [0.0; P];
    out[..cols].copy_from_slice(x.as_slice());
    Some(out)
}

/// The inverse of the leading `cols × cols` block of `a` (symmetric positive definite).
fn invert_spd(a: &[[f64; P]; P], cols: usize) -> Option<[[f64; P]; P]> {
    let m = cholesky(a, cols)?.inverse();
    let mut inv = [[0.0; P]; P];
    for (i, row) in inv.iter_mut().enumerate().take(cols) {
        for (j, v) in row.iter_mut().enumerate().take(cols) {
            *v = m[(i, j)];
        }
    }
    Some(inv)
}

/// The least-squares `(s², k²)` of the normal equations `m = [m11, m12, m22]`, `b`, under
/// `s², k² >= 0`: the free solution, else `k² = 0`, else `s²` at its least.
fn non_negative_2x2(m: [f64; 3], b: [f64; 2]) -> (f64, f64) {
    let det = m[0] * m[2] - m[1] * m[1];
    let (mut s2, mut k2) = if det > 0.0 {
        (
            (b[0] * m[2] - b[1] * m[1]) / det,
            (m[0] * b[1] - m[1] * b[0]) / det,
        )
    } else {
        (b[0] / m[0], 0.0)
    };
    if k2 < 0.0 {
        k2 = 0.0;
        s2 = b[0] / m[0];
    }
    let s2_min = S_RANGE_US.0 * S_RANGE_US.0;
    if s2 < s2_min {
        s2 = s2_min;
        k2 = ((b[1] - m[1] * s2) / m[2]).max(0.0);
    }
    (s2, k2)
}

#[cfg(test)]
mod tests;
