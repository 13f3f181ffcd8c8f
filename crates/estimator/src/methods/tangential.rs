//! The tangential channel's integral across gaps in its samples: the quadrature weights of its
//! samples against the two-window triangle, and what a gap can hide.
//!
//! The change of the window-average rate is `∫ ε·Λ dt`, `Λ` the triangle rising over the
//! previous window and falling over this one. The acceleration between the samples is taken
//! as the straight line through its neighbours (held at the first and last sample out to the
//! triangle's ends), and `∫ L·Λ dt` is exact for that line: each sample's weight is the
//! integral of its hat function against `Λ`. With contiguous samples these are, to within the
//! triangle's kinks, `Λ(t)·T` (`T` the samples' spacing), as the `Λ`-weighted mean times the
//! span gives; across a gap the neighbours stand in for the missing samples, not the mean of
//! the whole span.
//!
//! What the line cannot see is the acceleration's own variation inside the gap. A gap of `g`
//! missing samples costs the integral `T·Σ Λ(t_k)·(ε_k − L(t_k))` against the quadrature the
//! complete samples would give (the one whose honesty complete windows show), about
//! `(Λ̄·T)²·S_g` in variance, with `S_g` the mean square of `Σ_k (a_k − L(t_k))` over `g`
//! samples between two others, beyond their noise. `S_g` is measured on the channel's own
//! samples: every run of `g + 2` consecutive samples at the nominal spacing gives one value of
//! that sum with its ends' line, whose expectation is `S_g` plus the noise's
//! `σ²·(g + (Σ(1 − λ_k))² + (Σ λ_k)²)` (`λ_k` the fraction of the way across). The same for a
//! gap at the triangle's ends, held from one side (`σ²·(g + g²)`). The median over the last
//! [`MEMORY`] runs of each length (over the median of a Gaussian's square) keeps the figure
//! current and robust (a ramp's step in acceleration is one run among many); a length without enough runs of its own takes
//! the longest one measured, scaled by `(g/g')²`.

/// Gap lengths (missing samples in a row) with statistics of their own.
const GAP_MAX: usize = 6;
/// Runs a gap length's figure is the median over (the latest).
const MEMORY: usize = 128;
// `Mean::add` multiplies by its reciprocal, exact for a power of two only.
const _: () = assert!(MEMORY.is_power_of_two());
/// Runs a gap length needs before its own figure is used.
const MIN_RUNS: usize = 16;
/// Spacings kept for the nominal spacing.
const SPACINGS: usize = 32;
/// The samples of a window (its newest) whose runs enter the statistics: a window of a
/// fast channel holds hundreds, and [`MEMORY`] runs of the latest are all the figure keeps.
const RUNS_PER_WINDOW: usize = 16;
/// The median of `x²` for a Gaussian `x` of unit variance.
const MEDIAN_CHI2_1: f64 = 0.454_936_423_119_572_8;

/// The latest squared sums of residuals over runs of one length, and the mean of their noise
/// factor (the noise's variance in units of σ²). Their median, not their mean: one step in
/// the acceleration (a ramp's start) gives a sum hundreds of noise σ long, which would hold a
/// mean up for seconds.
#[derive(Debug, Clone, Copy)]
struct Mean {
    x2: [f64; MEMORY],
    len: usize,
    next: usize,
    noise: f64,
}

impl Default for Mean {
    fn default() -> Self {
        Mean {
            x2: [0.0; MEMORY],
            len: 0,
            next: 0,
            noise: 0.0,
        }
    }
}

impl Mean {
    fn add(&mut self, x2: f64, noise: f64) {
        self.x2[self.next] = x2;
        self.next = (self.next + 1) % MEMORY;
        self.len = (self.len + 1).min(MEMORY);
        // Once full, over MEMORY (a power of two: its reciprocal's product is the quotient
        // exactly), without a division per run.
        let d = noise - self.noise;
        self.noise += if self.len == MEMORY {
            d * (1.0 / MEMORY as f64)
        } else {
            d / self.len as f64
        };
    }

    /// The mean square beyond the noise of variance `v1` (the median over the Gaussian's
    /// median), if there were enough runs.
    fn signal(&self, v1: f64) -> Option<f64> {
        if self.len < MIN_RUNS {
            return None;
        }
        let mut x = self.x2;
        let x = &mut x[..self.len];
        let (_, m, _) = x.select_nth_unstable_by(self.len / 2, f64::total_cmp);
        Some((*m / MEDIAN_CHI2_1 - v1 * self.noise).max(0.0))
    }
}

/// The channel's gap statistics, from its samples as they come.
#[derive(Debug, Clone, Default)]
pub(super) struct GapStats {
    /// The last `GAP_MAX + 2` samples `(t, a)`, oldest first.
    recent: Vec<(f64, f64)>,
    /// The last spacings, a ring.
    spacings: Vec<f64>,
    next: usize,
    /// The nominal spacing, s (0 until known).
    nominal: f64,
    /// Between two samples, index `g − 1`.
    inside: [Mean; GAP_MAX],
    /// Held from one sample, index `g − 1`.
    held: [Mean; GAP_MAX],
    /// Against the mean of the rest of the span, index `g − 1`.
    spread: [Mean; GAP_MAX],
}

impl GapStats {
    /// The nominal spacing of the samples, s: the lower quartile of the last spacings (gaps
    /// lengthen some; 0 while fewer than 4 are known).
    pub(super) fn nominal(&self) -> f64 {
        self.nominal
    }

    /// Takes in a window's samples (sorted by time; those not newer than the last one seen
    /// are skipped).
    pub(super) fn add(&mut self, t: &[f64], a: &[f64]) {
        let first_run = t.len().saturating_sub(RUNS_PER_WINDOW);
        for (i, (&t, &a)) in t.iter().zip(a).enumerate() {
            if let Some(&(t_last, _)) = self.recent.last() {
                let d = t - t_last;
                if d.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
                    continue;
                }
                if self.spacings.len() < SPACINGS {
                    self.spacings.push(d);
                } else {
                    self.spacings[self.next] = d;
                }
                self.next = (self.next + 1) % SPACINGS;
                if self.nominal == 0.0 {
                    self.update_nominal();
                }
            }
            if !(t.is_finite() && a.is_finite()) {
                continue;
            }
            if self.recent.len() == GAP_MAX + 2 {
                self.recent.remove(0);
            }
            self.recent.push((t, a));
            if i >= first_run {
                self.runs();
            }
        }
        self.update_nominal();
    }

    fn update_nominal(&mut self) {
        let n = self.spacings.len();
        if n >= 4 {
            let mut s = [0.0; SPACINGS];
            s[..n].copy_from_slice(&self.spacings);
            let (_, q, _) = s[..n].select_nth_unstable_by(n / 4, f64::total_cmp);
            self.nominal = *q;
        }
    }

    /// The runs ending at the newest sample: one of each length whose spacings are all
    /// nominal.
    fn runs(&mut self) {
        let t_nom = self.nominal;
        if t_nom <= 0.0 {
            return;
        }
        let r = &self.recent;
        let n = r.len();
        // How many of the newest spacings are nominal.
        let mut ok = 0;
        while ok + 1 < n {
            let d = r[n - 1 - ok].0 - r[n - 2 - ok].0;
            if !(0.5 * t_nom..=1.5 * t_nom).contains(&d) {
                break;
            }
            ok += 1;
        }
        // A run of g + 1 samples (g spacings): held from either end.
        for g in 1..=GAP_MAX.min(ok) {
            let run = &r[n - 1 - g..];
            let (first, last) = (run[0].1, run[g].1);
            let fwd: f64 = run[1..].iter().map(|p| p.1 - first).sum();
            let back: f64 = run[..g].iter().map(|p| p.1 - last).sum();
            let noise = (g + g * g) as f64;
            self.held[g - 1].add(fwd * fwd, noise);
            self.held[g - 1].add(back * back, noise);
        }
        // A run of g + 2 samples: the g inside against the line through the ends.
        for g in 1..=GAP_MAX.min(ok.saturating_sub(1)) {
            let run = &r[n - 2 - g..];
            let ((t0, a0), (t1, a1)) = (run[0], run[g + 1]);
            let (mut sum, mut s_lam) = (0.0, 0.0);
            for &(t, a) in &run[1..=g] {
                let lam = (t - t0) / (t1 - t0);
                sum += a - (a0 + lam * (a1 - a0));
                s_lam += lam;
            }
            let noise = g as f64 + (g as f64 - s_lam).powi(2) + s_lam * s_lam;
            self.inside[g - 1].add(sum * sum, noise);
        }
    }

    /// Takes in one span's samples (both windows): each run of `g` consecutive samples at the
    /// nominal spacing (among the newest [`RUNS_PER_WINDOW`]) against the mean of the span's
    /// other samples.
    pub(super) fn add_span(&mut self, t: &[f64], a: &[f64]) {
        let t_nom = self.nominal;
        let n = a.len();
        if t_nom <= 0.0 || n < 2 {
            return;
        }
        let total: f64 = a.iter().sum();
        for g in 1..=GAP_MAX.min(n - 1) {
            let noise = {
                let g = g as f64;
                g + g * g / (n as f64 - g)
            };
            for i in (n - g).saturating_sub(RUNS_PER_WINDOW)..=n - g {
                let run = i..i + g;
                if t[run.clone()]
                    .windows(2)
                    .any(|p| !(0.5 * t_nom..=1.5 * t_nom).contains(&(p[1] - p[0])))
                {
                    continue;
                }
                let inner: f64 = a[run].iter().sum();
                let rest = (total - inner) / (n - g) as f64;
                let x = inner - g as f64 * rest;
                self.spread[g - 1].add(x * x, noise);
            }
        }
    }

    /// What `g` missing samples hide when the mean of the span's others stands in for them
    /// (the mean square of the sum of their departures from it, beyond noise of variance
    /// `v1`); `fallback` when no length has enough runs.
    pub(super) fn spread(&self, g: usize, v1: f64, fallback: f64) -> f64 {
        scaled(&self.spread, g, v1, fallback)
    }

    /// The mean square of the sum of `g` missing samples' departures from the line through
    /// their neighbours (`inside`) or from the one neighbour they are held at, beyond noise of
    /// variance `v1`; `fallback` when no length has enough runs.
    pub(super) fn hidden(&self, g: usize, inside: bool, v1: f64, fallback: f64) -> f64 {
        scaled(
            if inside { &self.inside } else { &self.held },
            g,
            v1,
            fallback,
        )
    }
}

/// `m`'s figure for `g` missing samples, else the longest measured one scaled by `(g/g')²`,
/// else `fallback·g²`.
fn scaled(m: &[Mean; GAP_MAX], g: usize, v1: f64, fallback: f64) -> f64 {
    if g == 0 {
        return 0.0;
    }
    (1..=g.min(GAP_MAX))
        .rev()
        .find_map(|k| m[k - 1].signal(v1).map(|s| (k, s)))
        .map_or(fallback * (g * g) as f64, |(k, s)| {
            s * (g as f64 / k as f64).powi(2)
        })
}

/// The two-window triangle: 0 at `s0`, 1 at `s1`, 0 at `s2`, 0 outside.
#[derive(Debug, Clone, Copy)]
pub(super) struct Triangle {
    pub(super) s0: f64,
    pub(super) s1: f64,
    pub(super) s2: f64,
}

impl Triangle {
    pub(super) fn at(&self, t: f64) -> f64 {
        if t <= self.s0 || t >= self.s2 {
            0.0
        } else if t <= self.s1 {
            (t - self.s0) / (self.s1 - self.s0).max(f64::MIN_POSITIVE)
        } else {
            (self.s2 - t) / (self.s2 - self.s1).max(f64::MIN_POSITIVE)
        }
    }

    /// `∫ Λ·f` over `[u, v]` for `f` linear, `f(u) = fu`, `f(v) = fv`: Simpson on the pieces
    /// between the triangle's corners (exact, the product being quadratic on each).
    fn integral(&self, u: f64, v: f64, fu: f64, fv: f64) -> f64 {
        let (lo, hi) = (u.max(self.s0), v.min(self.s2));
        if hi <= lo {
            return 0.0;
        }
        let f = |t: f64| {
            if v > u {
                fu + (fv - fu) * (t - u) / (v - u)
            } else {
                fu
            }
        };
        let piece = |a: f64, b: f64| {
            let m = 0.5 * (a + b);
            (b - a) / 6.0 * (self.at(a) * f(a) + 4.0 * self.at(m) * f(m) + self.at(b) * f(b))
        };
        if lo < self.s1 && self.s1 < hi {
            piece(lo, self.s1) + piece(self.s1, hi)
        } else {
            piece(lo, hi)
        }
    }

    /// `∫ Λ` over `[u, v]`.
    pub(super) fn mass(&self, u: f64, v: f64) -> f64 {
        self.integral(u, v, 1.0, 1.0)
    }

    /// The two halves of a hat over `[u, v]`: `(∫ Λ·(1 − r), ∫ Λ·r)`, `r = (t − u)/(v − u)`,
    /// bit for bit [`integral`](Self::integral)`(u, v, 1, 0)` and `(u, v, 0, 1)`, the two
    /// sharing each point's `Λ` and `r`. `at_u`, `at_v` are `Λ(u)`, `Λ(v)` (each sample's is
    /// needed by both hats it ends).
    fn halves(&self, u: f64, v: f64, at_u: f64, at_v: f64) -> (f64, f64) {
        let (lo, hi) = (u.max(self.s0), v.min(self.s2));
        if hi <= lo {
            return (0.0, 0.0);
        }
        // `1 + (0 − 1)·(t − u)/(v − u)` and `0 + (1 − 0)·(t − u)/(v − u)`, as `integral`
        // forms them (`r` is never −0 here, `t ≥ u`); at `u` itself `r` is 0, and at `v` 1
        // (`d/d`, for a finite `d > 0`), without the division.
        let d = v - u;
        let f = |t: f64| {
            if v > u {
                let r = if t.to_bits() == u.to_bits() {
                    0.0
                } else if t.to_bits() == v.to_bits() && d.is_finite() {
                    1.0
                } else {
                    (t - u) / d
                };
                (1.0 - r, r)
            } else {
                (1.0, 0.0)
            }
        };
        let lam = |t: f64, at_end: f64, end: f64| {
            if t.to_bits() == end.to_bits() {
                at_end
            } else {
                self.at(t)
            }
        };
        let piece = |a: f64, b: f64, at_a: f64, at_b: f64| {
            let m = 0.5 * (a + b);
            let at_m = self.at(m);
            let ((la, ra), (lm, rm), (lb, rb)) = (f(a), f(m), f(b));
            let h = (b - a) / 6.0;
            (
                h * (at_a * la + 4.0 * at_m * lm + at_b * lb),
                h * (at_a * ra + 4.0 * at_m * rm + at_b * rb),
            )
        };
        let (at_lo, at_hi) = (lam(lo, at_u, u), lam(hi, at_v, v));
        if lo < self.s1 && self.s1 < hi {
            let at_s1 = self.at(self.s1);
            let (l0, r0) = piece(lo, self.s1, at_lo, at_s1);
            let (l1, r1) = piece(self.s1, hi, at_s1, at_hi);
            (l0 + l1, r0 + r1)
        } else {
            piece(lo, hi, at_lo, at_hi)
        }
    }
}

/// A stretch of the triangle that the samples leave open: `g` samples missing there, between
/// two samples (`inside`) or beyond the first or the last, and the triangle's mass over it, s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Gap {
    /// The time of the sample it starts at (the triangle's start before the first sample).
    pub(super) from: f64,
    pub(super) g: usize,
    pub(super) inside: bool,
    /// `Λ̄·T`: the mean of the triangle over the stretch times the nominal spacing, s.
    pub(super) scale: f64,
}

/// The weights `w` (s) of samples at times `t` (sorted) in `∫ L·Λ dt`, `L` the line through
/// them held at the ends: `Σ w = ∫ Λ`. The gaps (stretches longer than the nominal spacing
/// `t_nom`, when known) into `gaps`, and each sample's `Λ(t)` into `lam`.
pub(super) fn weights(
    k: &Triangle,
    t: &[f64],
    t_nom: f64,
    w: &mut Vec<f64>,
    gaps: &mut Vec<Gap>,
    lam: &mut Vec<f64>,
) {
    w.clear();
    gaps.clear();
    lam.clear();
    lam.extend(t.iter().map(|&t| k.at(t)));
    let n = t.len();
    if n == 0 {
        return;
    }
    w.resize(n, 0.0);
    let mut gap = |from: f64, len: f64, mass: f64, g: usize, inside: bool| {
        if g > 0 && len > 0.0 && t_nom > 0.0 {
            gaps.push(Gap {
                from,
                g,
                inside,
                scale: mass / len * t_nom,
            });
        }
    };
    // Held at the first sample back to the triangle's start.
    if t[0] > k.s0 {
        let mass = k.mass(k.s0, t[0]);
        w[0] += mass;
        let len = t[0] - k.s0;
        gap(k.s0, len, mass, whole(len, t_nom), false);
    }
    for j in 0..n - 1 {
        let (u, v) = (t[j], t[j + 1]);
        let (left, right) = k.halves(u, v, lam[j], lam[j + 1]);
        w[j] += left;
        w[j + 1] += right;
        let len = v - u;
        // Under 1.5 spacings rounds to at most one: no sample missing (told without the
        // division below 1.4, where `len / t_nom`'s rounding cannot reach 1.5).
        let g = if t_nom > 0.0 && len.partial_cmp(&(1.4 * t_nom)) != Some(std::cmp::Ordering::Less)
        {
            ((len / t_nom).round() as usize).saturating_sub(1)
        } else {
            0
        };
        gap(u, len, left + right, g, true);
    }
    if t[n - 1] < k.s2 {
        let mass = k.mass(t[n - 1], k.s2);
        w[n - 1] += mass;
        let len = k.s2 - t[n - 1];
        gap(t[n - 1], len, mass, whole(len, t_nom), false);
    }
}

/// The samples a stretch of `len` beyond the last sample would hold at spacing `t_nom`.
fn whole(len: f64, t_nom: f64) -> usize {
    if t_nom > 0.0 {
        (len / t_nom).floor() as usize
    } else {
        0
    }
}

/// The tangential integral's state across windows.
#[derive(Debug, Clone, Default)]
pub(super) struct TangentialState {
    /// The previous window's samples `(t, a, weight in the previous integral, s)`.
    pub(super) carry: Vec<(f64, f64, f64)>,
    /// The previous integral's gaps between two samples of its own window `(from, Λ̄·T)`, when
    /// it was used, with what each hid: their errors are shared with this integral's.
    pub(super) prev: Option<Vec<(f64, f64, f64)>>,
    /// What gaps hide, from the channel's samples as they come.
    pub(super) stats: GapStats,
    /// The span's sample times shifted by half a row period, their weights, and the gaps.
    pub(super) ts: Vec<f64>,
    pub(super) w: Vec<f64>,
    pub(super) w_mean: Vec<f64>,
    pub(super) gaps: Vec<Gap>,
    /// `Λ` at each of `ts`.
    pub(super) lam: Vec<f64>,
    /// The last integral's way across its gaps, noise variance and fallback.
    pub(super) by_mean: bool,
    pub(super) v1: f64,
    pub(super) fallback: f64,
}

/// The quadrature of one tangential integral: `Σ w`, `Σ w·a`, `Σ w²`, what its gaps hide and
/// its covariance with the previous integral (the last two channel unit²·s²).
pub(super) struct Quadrature {
    pub(super) area: f64,
    pub(super) swy: f64,
    pub(super) sw2: f64,
    pub(super) hidden: f64,
    pub(super) cross: f64,
}

impl TangentialState {
    /// The weights of the span's samples (`span_t`, `span_y`, the first `carried` the previous
    /// window's) against `tri` (times shifted by `hp`), by the line or by the weighted mean
    /// (whichever has the smaller variance with its gaps' terms), noise variance `v1`, and
    /// `prev_gaps` the previous integral's gaps.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn quadrature(
        &mut self,
        tri: &Triangle,
        hp: f64,
        span_t: &[f64],
        span_y: &[f64],
        v1: f64,
        carried: usize,
        prev_gaps: Option<Vec<(f64, f64, f64)>>,
    ) -> Quadrature {
        self.ts.clear();
        self.ts.extend(span_t.iter().map(|t| t + hp));
        let t_nom = self.stats.nominal();
        self.stats.add_span(&self.ts, span_y);
        weights(
            tri,
            &self.ts,
            t_nom,
            &mut self.w,
            &mut self.gaps,
            &mut self.lam,
        );
        // Without a length measured yet: the span's own spread beyond its noise, per sample.
        let fallback = {
            let n = span_y.len() as f64;
            let mean = span_y.iter().sum::<f64>() / n;
            let var = span_y.iter().map(|y| (y - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
            2.0 * (var - v1).max(0.0)
        };
        // Two ways across a gap: the line through its neighbours (`self.w`), or the Λ-weighted
        // mean of the span's samples (`self.w_mean`, which averages out what varies from
        // sample to sample). Each with its noise and what its gaps hide, as measured on the
        // channel's runs; the one with the smaller variance is taken (with no gap, the more
        // efficient weights).
        let area: f64 = self.w.iter().sum();
        let sk: f64 = self.lam.iter().sum();
        self.w_mean.clear();
        if sk > 0.0 {
            self.w_mean.extend(self.lam.iter().map(|&l| area * l / sk));
        }
        let line_h: f64 = self
            .gaps
            .iter()
            .map(|g| g.scale * g.scale * self.stats.hidden(g.g, g.inside, v1, fallback))
            .sum();
        let mean_h: f64 = self
            .gaps
            .iter()
            .map(|g| g.scale * g.scale * self.stats.spread(g.g, v1, fallback))
            .sum();
        let sq = |w: &[f64]| w.iter().map(|w| w * w).sum::<f64>();
        let line_v = v1 * sq(&self.w) + line_h;
        let mean_v = v1 * sq(&self.w_mean) + mean_h;
        let by_mean = !self.w_mean.is_empty() && mean_v < line_v;
        if by_mean {
            std::mem::swap(&mut self.w, &mut self.w_mean);
        }
        let per_gap = |g: &Gap| {
            if by_mean {
                self.stats.spread(g.g, v1, fallback)
            } else {
                self.stats.hidden(g.g, g.inside, v1, fallback)
            }
        };
        let hidden = if by_mean { mean_h } else { line_h };
        let (mut swy, mut sw2) = (0.0, 0.0);
        for (&w, &y) in self.w.iter().zip(span_y) {
            swy += w * y;
            sw2 += w * w;
        }
        // The previous window's samples were also in the previous integral (with falling
        // weights), which went into the anchor with the tangential weight; so were the gaps
        // between them.
        let cross = prev_gaps.map_or(0.0, |pg| {
            let noise: f64 = self.carry[..carried]
                .iter()
                .zip(&self.w)
                .map(|(c, w)| c.2 * w)
                .sum();
            let gaps: f64 = self
                .gaps
                .iter()
                .filter(|g| g.inside)
                .filter_map(|g| {
                    pg.iter()
                        .find(|p| p.0 == g.from)
                        .map(|p| p.1 * g.scale * (p.2 * per_gap(g)).sqrt())
                })
                .sum();
            v1 * noise + gaps
        });
        self.by_mean = by_mean;
        self.v1 = v1;
        self.fallback = fallback;
        Quadrature {
            area,
            swy,
            sw2,
            hidden,
            cross,
        }
    }

    /// What a gap hides with the way this integral took.
    fn per_gap(&self, g: &Gap) -> f64 {
        if self.by_mean {
            self.stats.spread(g.g, self.v1, self.fallback)
        } else {
            self.stats.hidden(g.g, g.inside, self.v1, self.fallback)
        }
    }

    /// This integral's gaps between two samples of its own window (from `t_own` on), with
    /// what each hid: the next integral shares them.
    pub(super) fn own_gaps(&self, t_own: f64) -> Vec<(f64, f64, f64)> {
        self.gaps
            .iter()
            .filter(|g| g.inside && g.from >= t_own)
            .map(|g| (g.from, g.scale, self.per_gap(g)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Triangle = Triangle {
        s0: 0.0,
        s1: 0.01,
        s2: 0.02,
    };

    #[test]
    fn the_weights_integrate_a_line_against_the_triangle_exactly() {
        let t = [0.0013, 0.004, 0.0081, 0.0097, 0.0152, 0.0188];
        let (mut w, mut gaps) = (Vec::new(), Vec::new());
        weights(&K, &t, 0.004, &mut w, &mut gaps, &mut Vec::new());
        let area: f64 = w.iter().sum();
        assert!((area - 0.01).abs() < 1e-15, "{area}");
        // A line a(t) = 2 + 300 t is its own interpolant inside the samples; held at the ends.
        let f = |t: f64| 2.0 + 300.0 * t;
        let got: f64 = w.iter().zip(&t).map(|(w, &t)| w * f(t)).sum();
        // Independent: a fine midpoint rule on the interpolant.
        let n = 200_000;
        let h = 0.02 / n as f64;
        let lin = |x: f64| f(x.clamp(t[0], t[5]));
        let want: f64 = (0..n)
            .map(|i| {
                let x = (i as f64 + 0.5) * h;
                K.at(x) * lin(x) * h
            })
            .sum();
        assert!((got - want).abs() < 1e-9 * want.abs(), "{got} {want}");
    }

    /// The shared-corner halves are the two `integral`s bit for bit, for hats inside one side
    /// of the triangle, across its peak, across either end and outside it; and the weights
    /// they give sum to the triangle's mass over the samples' span.
    #[test]
    fn the_halves_of_a_hat_are_its_two_integrals_exactly() {
        let mut x = 99u64;
        let mut uniform = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut straddled = [false; 3];
        for _ in 0..20_000 {
            let u = -0.004 + 0.028 * uniform();
            let v = u + 0.006 * uniform();
            for (i, &c) in [K.s0, K.s1, K.s2].iter().enumerate() {
                straddled[i] |= u < c && c < v;
            }
            let (l, r) = K.halves(u, v, K.at(u), K.at(v));
            let (l0, r0) = (K.integral(u, v, 1.0, 0.0), K.integral(u, v, 0.0, 1.0));
            assert_eq!(
                (l.to_bits(), r.to_bits()),
                (l0.to_bits(), r0.to_bits()),
                "{u} {v}"
            );
        }
        assert_eq!(straddled, [true; 3]);
        let t = [0.0013, 0.004, 0.0081, 0.0097, 0.0152, 0.0188];
        let (mut w, mut gaps, mut lam) = (Vec::new(), Vec::new(), Vec::new());
        weights(&K, &t, 0.004, &mut w, &mut gaps, &mut lam);
        let inner: f64 = w.iter().sum::<f64>() - K.mass(K.s0, t[0]) - K.mass(t[5], K.s2);
        assert!((inner - K.mass(t[0], t[5])).abs() < 1e-15, "{inner}");
        for (l, &t) in lam.iter().zip(&t) {
            assert_eq!(l.to_bits(), K.at(t).to_bits());
        }
    }

    #[test]
    fn contiguous_samples_have_no_gap_and_a_missing_one_makes_one() {
        let t: Vec<f64> = (0..5).map(|i| 0.002 + 0.004 * i as f64).collect();
        let (mut w, mut gaps) = (Vec::new(), Vec::new());
        weights(&K, &t, 0.004, &mut w, &mut gaps, &mut Vec::new());
        assert!(gaps.is_empty(), "{gaps:?}");
        // Close to Λ(t)·T each.
        for (w, &t) in w.iter().zip(&t) {
            assert!((w - K.at(t) * 0.004).abs() < 0.2 * 0.004, "{w} {t}");
        }
        let holed = [t[0], t[1], t[3], t[4]];
        weights(&K, &holed, 0.004, &mut w, &mut gaps, &mut Vec::new());
        assert_eq!(gaps.len(), 1, "{gaps:?}");
        assert_eq!((gaps[0].g, gaps[0].inside, gaps[0].from), (1, true, t[1]));
        // The missing sample sat at the peak: Λ̄ over [0.006, 0.014] is 0.8.
        assert!((gaps[0].scale - 0.8 * 0.004).abs() < 1e-12, "{:?}", gaps[0]);
        // Its neighbours take its weight between them.
        assert!((w[1] - w[2]).abs() < 1e-15 && w[1] > 1.4 * K.at(t[1]) * 0.004);
        let last_gone = [t[0], t[1], t[2]];
        weights(&K, &last_gone, 0.004, &mut w, &mut gaps, &mut Vec::new());
        assert_eq!(gaps.len(), 1, "{gaps:?}");
        assert_eq!((gaps[0].g, gaps[0].inside), (2, false));
    }

    /// A near-Gaussian of unit variance (a sum of 12 uniforms from an LCG), for the tests.
    fn gauss(x: &mut u64) -> f64 {
        (0..12)
            .map(|_| {
                *x = x
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (*x >> 11) as f64 / (1u64 << 53) as f64
            })
            .sum::<f64>()
            - 6.0
    }

    #[test]
    fn the_statistics_find_what_a_gap_hides_beyond_the_noise() {
        // A random walk of unit steps, no noise: one sample between two departs from their
        // line by (Δ_k − Δ_k+1)/2, variance 1/2; one held at its neighbour, by Δ, variance 1.
        let mut s = GapStats::default();
        let ts: Vec<f64> = (0..2000).map(|i| 0.004 * i as f64).collect();
        let mut x = 777u64;
        let mut walk = 0.0;
        let a: Vec<f64> = ts
            .iter()
            .map(|_| {
                walk += gauss(&mut x);
                walk
            })
            .collect();
        for c in ts.chunks(3).zip(a.chunks(3)) {
            s.add(c.0, c.1);
        }
        assert!((s.nominal() - 0.004).abs() < 1e-12);
        // The median of the last 128 runs: within 40 % (a mean square off by 3× is not).
        let got = s.hidden(1, true, 0.0, f64::NAN);
        assert!((got - 0.5).abs() < 0.4 * 0.5, "{got}");
        let got = s.hidden(1, false, 0.0, f64::NAN);
        assert!((got - 1.0).abs() < 0.4, "{got}");
        // Beyond the lengths measured: the longest one, scaled.
        let six = s.hidden(GAP_MAX, true, 0.0, f64::NAN);
        assert!((s.hidden(2 * GAP_MAX, true, 0.0, f64::NAN) - 4.0 * six).abs() < 1e-12);
        // One step of 1000 (a ramp's start) among them barely moves the figure.
        let mut stepped = s.clone();
        let t_next: Vec<f64> = (2000..2003).map(|i| 0.004 * i as f64).collect();
        stepped.add(&t_next, &[walk + 1000.0, walk + 1000.0, walk + 1000.0]);
        let moved = stepped.hidden(1, true, 0.0, f64::NAN);
        assert!(
            moved < 2.0 * s.hidden(1, true, 0.0, f64::NAN) + 0.5,
            "{moved}"
        );
        // Noise alone: the noise factor takes it out.
        let mut s = GapStats::default();
        let mut x = 12345u64;
        let a: Vec<f64> = ts.iter().map(|_| gauss(&mut x)).collect();
        s.add(&ts, &a);
        for g in 1..=GAP_MAX {
            // Against the noise's own mean square, σ²·(g + g²/2): under half of it left.
            let h = s.hidden(g, true, 1.0, f64::NAN);
            let g = g as f64;
            assert!(h < 0.5 * (g + 0.5 * g * g), "g {g}: {h}");
        }
    }
}
