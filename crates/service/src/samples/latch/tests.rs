use super::*;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The round-trip model's constants and the bench's `time_jitter_s` (8e-5 s) and encoder
/// noise, as the virtual bench's prior.
const PRIOR: LatchPrior = LatchPrior {
    shift: 0.35,
    jitter_us: 80.0,
    spread: 0.27,
    sigma_rad: 1.5e-6,
};

/// A synthetic encoder: its latch − SYNC time is `c + a·e + N(0, s² + k²e²)` µs.
#[derive(Clone, Copy)]
struct Truth {
    a: f64,
    c: f64,
    s_us: f64,
    k: f64,
    sigma_rad: f64,
}

const TRUTH: Truth = Truth {
    a: 0.4,
    c: 30.0,
    s_us: 50.0,
    k: 0.15,
    sigma_rad: 1.5e-6,
};

const PERIOD_US: u64 = 4000;

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// `n` samples at a 250 Hz SYNC of a table at the angle `angle(t)` (t in s), read as the node
/// would (wrapped to [0, 2π)): (SYNC time µs, excess µs, angle rad). The excess: 80 % within
/// 0–100 µs, 20 % within 100–1000 µs.
fn stream(
    n: usize,
    seed: u64,
    truth: impl Fn(usize) -> Truth,
    angle: impl Fn(f64) -> f64,
) -> Vec<(u64, u64, f64)> {
    latched(n, seed, truth, angle, false)
        .into_iter()
        .map(|(s, _)| s)
        .collect()
}

/// [`stream`]'s samples with their latch − SYNC delays, µs; with `tail`, a sample whose excess
/// is within 128–512 µs (two of the learner's bins) is latched with its SYNC late by the whole excess or not at all (its
/// TPDO late instead), half each: a delay of `c + e` or `c`, not the law's.
fn latched(
    n: usize,
    seed: u64,
    truth: impl Fn(usize) -> Truth,
    angle: impl Fn(f64) -> f64,
    tail: bool,
) -> Vec<((u64, u64, f64), f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| {
            let tr = truth(i);
            let t = 1_000_000 + i as u64 * PERIOD_US;
            let e: u64 = if rng.random::<f64>() < 0.8 {
                rng.random_range(0..100)
            } else {
                rng.random_range(100..1000)
            };
            let ef = e as f64;
            let sd = (tr.s_us * tr.s_us + tr.k * tr.k * ef * ef).sqrt();
            let mut delay = tr.c + tr.a * ef + sd * normal(&mut rng);
            if tail && (128..512).contains(&e) {
                delay = tr.c + if rng.random::<bool>() { ef } else { 0.0 };
            }
            let latch = t as f64 + delay;
            let read = angle(latch * 1e-6) + tr.sigma_rad * normal(&mut rng);
            ((t, e, read.rem_euclid(std::f64::consts::TAU)), delay)
        })
        .collect()
}

/// At rest until `t0` s, a ramp at `accel` rad/s² to `omega` rad/s, then steady.
fn ramp_to(omega: f64, accel: f64, t0: f64) -> impl Fn(f64) -> f64 {
    move |t| {
        let t_ramp = omega / accel;
        if t < t0 {
            1.0
        } else if t < t0 + t_ramp {
            1.0 + 0.5 * accel * (t - t0).powi(2)
        } else {
            1.0 + 0.5 * accel * t_ramp * t_ramp + omega * (t - t0 - t_ramp)
        }
    }
}

fn learn(samples: &[(u64, u64, f64)]) -> LatchLearner {
    let mut l = LatchLearner::new(PRIOR);
    for &(t, e, a) in samples {
        l.push(t, e, a);
    }
    l
}

/// At 100 °/s after a rest and a ramp (its steps in acceleration), through the angle's wraps
/// and one absurd reading, the learner finds the law it was given: `a` within 0.03, `s` within
/// 10 %, `k` within 0.04 (their spreads over the memory's 4096 samples are about 0.007, 3 %
/// and 0.01).
#[test]
fn the_learner_recovers_a_known_law() {
    let omega = 100f64.to_radians();
    let mut s = stream(32_000, 7, |_| TRUTH, ramp_to(omega, 5.0, 8.0));
    // An absurd reading in the steady part.
    s[20_000].2 += 0.3;
    let l = learn(&s);
    let law = l.law();
    let c = l.counts();
    eprintln!("learned {law:?} {c:?}");
    assert!((law.a - TRUTH.a).abs() < 0.03, "{law:?} {c:?}");
    assert!((law.s_us / TRUTH.s_us - 1.0).abs() < 0.10, "{law:?} {c:?}");
    assert!((law.k - TRUTH.k).abs() < 0.04, "{law:?} {c:?}");
    assert!(law.a_var.sqrt() < 0.02, "{law:?}");
    // Where the law is the truth, every bin with samples keeps about the parametric spread
    // (the open bins above 1 ms have none, and stay at it exactly).
    for (b, r) in law.scale.iter().enumerate() {
        assert!((0.8..1.25).contains(r), "bin {b}: {law:?}");
    }
    assert_eq!(law.scale[BINS - 2..], [1.0, 1.0]);
    // The rest gave nothing (7 s: 1750 samples, 54 blocks), the absurd reading's block was
    // dropped.
    assert!(c.quiet >= 54, "{c:?}");
    assert!(c.misfit >= 1, "{c:?}");
    assert!(c.used > 800, "{c:?}");
}

/// At rest and at 0.01 °/s the angles carry no time signal: the law stays at its prior.
#[test]
fn the_learner_keeps_its_prior_without_time_signal() {
    let prior = LatchLearner::new(PRIOR).law();
    for omega_deg in [0.0, 0.01] {
        let w = f64::to_radians(omega_deg);
        let l = learn(&stream(8000, 3, |_| TRUTH, move |t| 2.0 + w * t));
        assert_eq!(l.law(), prior, "{omega_deg} °/s");
        assert_eq!(l.counts().used, 0, "{omega_deg} °/s");
        assert_eq!(l.counts().quiet, 8000 / BLOCK as u64, "{omega_deg} °/s");
    }
    // The prior: the round-trip model's constants and the channel's jitter.
    assert_eq!((prior.a, prior.s_us), (0.35, 80.0));
    assert!((prior.k - 0.27).abs() < 1e-12, "{prior:?}");
}

/// One absurd reading drops its block (counted), and the law is as without it.
#[test]
fn an_absurd_block_is_dropped_and_counted() {
    let w = 10f64.to_radians();
    let clean = stream(12_000, 11, |_| TRUTH, move |t| w * t);
    let mut bad = clean.clone();
    bad[6001].2 += 0.01;
    let (lc, lb) = (learn(&clean), learn(&bad));
    assert_eq!(lb.counts().misfit, lc.counts().misfit + 1);
    assert_eq!(lb.counts().used + 1, lc.counts().used);
    let (a, b) = (lc.law(), lb.law());
    assert!((a.a - b.a).abs() < 0.005, "{a:?} {b:?}");
    assert!((a.s_us / b.s_us - 1.0).abs() < 0.01, "{a:?} {b:?}");
    assert!((a.k - b.k).abs() < 0.005, "{a:?} {b:?}");
    // A gap ends the block unfitted; a stamp not after the last is left out.
    let mut l = LatchLearner::new(PRIOR);
    for &(t, e, x) in &clean[..10] {
        l.push(t, e, x);
    }
    l.push(clean[9].0, 10, clean[9].2);
    assert_eq!((l.counts().broken, l.counts().skipped), (0, 1));
    l.push(clean[10].0 + MAX_GAP_US + 1, 10, clean[10].2);
    assert_eq!((l.counts().broken, l.counts().skipped), (1, 1));
}

/// A host whose jitter grows fivefold: every block misfits the old law, and the law follows
/// all the same (every [`FORCE_AFTER`]-th is taken).
#[test]
fn the_law_follows_a_host_whose_load_jumps() {
    let w = 10f64.to_radians();
    let loud = Truth {
        s_us: 250.0,
        ..TRUTH
    };
    let s = stream(
        40_000,
        5,
        |i| if i < 10_000 { TRUTH } else { loud },
        move |t| w * t,
    );
    let l = learn(&s);
    let law = l.law();
    eprintln!("learned {law:?} {:?}", l.counts());
    assert!(
        (law.s_us / 250.0 - 1.0).abs() < 0.15,
        "{law:?} {:?}",
        l.counts()
    );
    assert!(l.counts().misfit > 0, "{:?}", l.counts());
}

/// Normalised time errors of the samples of `s` after the first `skip`, under the law as the
/// samples before each left it, as the service takes it: per bin of excess of the learner's
/// below 1024 µs, the RMS of `z = (delay − shift − mean)/u`, with the bins' scales and
/// without (the parametric law alone).
fn rms_z_by_excess(s: &[((u64, u64, f64), f64)], skip: usize) -> [(f64, f64); 7] {
    let mut l = LatchLearner::new(PRIOR);
    let mut rows = Vec::new();
    for (i, &((t, e, a), delay)) in s.iter().enumerate() {
        let law = l.law();
        if i >= skip {
            let (shift, u) = law.time(e, 2000);
            let flat = TimeLaw {
                scale: [1.0; BINS],
                ..law
            };
            let (_, u0) = flat.time(e, 2000);
            rows.push((e, delay - shift as f64, u * 1e6, u0 * 1e6));
        }
        l.push(t, e, a);
    }
    eprintln!("{:?} {:?}", l.law(), l.counts());
    let mean = rows.iter().map(|r| r.1).sum::<f64>() / rows.len() as f64;
    std::array::from_fn(|i| {
        let b: Vec<_> = rows.iter().filter(|r| bin_of(r.0) == i).collect();
        let rms = |u: fn(&(u64, f64, f64, f64)) -> f64| {
            let sum: f64 = b.iter().map(|r| ((r.1 - mean) / u(r)).powi(2)).sum();
            (sum / b.len() as f64).sqrt()
        };
        (rms(|r| r.2), rms(|r| r.3))
    })
}

/// A tail the parametric law does not describe (within 128–512 µs of excess the SYNC came late
/// by the whole excess or not at all, half each: a spread of about e/2 against the law's 0.15e):
/// at 100 °/s the bins learn it, and the u covers the true latch times in every bin of excess
/// below 1 ms (RMS(z) below 1.15, and above 0.85 unless the parametric law alone is below it
/// there, to 2 %: a bin does not narrow that law), where the parametric law alone, its `k`
/// pulled up by the tail, under-covers the tail's upper bin (RMS(z) above 1.5) and over-covers
/// the bin above (below 0.7); on the law's own stream the bins change no bin's RMS(z) by more
/// than 10 %.
#[test]
fn the_bins_cover_a_tail_the_law_does_not_describe() {
    let w = 100f64.to_radians();
    let tail = rms_z_by_excess(&latched(24_000, 9, |_| TRUTH, move |t| w * t, true), 8192);
    let plain = rms_z_by_excess(&latched(24_000, 9, |_| TRUTH, move |t| w * t, false), 8192);
    eprintln!("tail (bins, parametric) {tail:?}\nplain {plain:?}");
    for (b, (z, z0)) in tail.iter().enumerate() {
        assert!(*z < 1.15 && *z > 0.98 * z0.min(0.85), "bin {b}: {tail:?}");
    }
    assert!(tail[5].1 > 1.5 && tail[6].1 < 0.7, "{tail:?}");
    for (b, (z, z0)) in plain.iter().enumerate() {
        assert!((0.85..1.15).contains(z), "bin {b}: {plain:?}");
        assert!((z / z0 - 1.0).abs() < 0.1, "bin {b}: {plain:?}");
    }
}

/// The u: `√(r_b·(s² + k²e²) + var(a)·e² + short²)`, the shift at most the cap.
#[test]
fn the_laws_shift_and_u() {
    let mut scale = [1.0; BINS];
    scale[bin_of(1000)] = 4.0;
    let law = TimeLaw {
        a: 0.35,
        a_var: 0.01,
        s_us: 80.0,
        k: 0.27,
        scale,
        bin_samples: [0.0; BINS],
    };
    assert_eq!(
        (
            bin_of(0),
            bin_of(15),
            bin_of(16),
            bin_of(1000),
            bin_of(u64::MAX)
        ),
        (0, 0, 1, 6, BINS - 1)
    );
    let (shift, u) = law.time(1000, 2000);
    assert_eq!(shift, 350);
    let want = (4.0 * (80f64.powi(2) + 270f64.powi(2)) + 0.01 * 1e6).sqrt() * 1e-6;
    assert!((u - want).abs() < 1e-15, "{u} {want}");
    let (shift, u) = law.time(10_000, 2000);
    assert_eq!(shift, 2000);
    let want = (80f64.powi(2) + 2700f64.powi(2) + 0.01 * 1e8 + 1500f64.powi(2)).sqrt() * 1e-6;
    assert!((u - want).abs() < 1e-15, "{u} {want}");
    let (shift, u) = law.time(0, 2000);
    assert_eq!(shift, 0);
    assert!((u - 80e-6).abs() < 1e-15, "{u}");
}

fn require_tools() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

/// Whether numpy and scipy are there for the oracle: else the notice (`SKIPPED: ...`, which
/// the calling test's name leads in the thread's name), or a panic with
/// `RATEBENCH_REQUIRE_TOOLS=1`.
fn scipy() -> bool {
    let ok = std::process::Command::new("python3")
        .args(["-c", "import numpy, scipy"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        let test = std::thread::current().name().unwrap_or("latch").to_string();
        if require_tools() {
            panic!(
                "{test}: numpy/scipy not installed (python3 -m pip install \"scipy<1.19\") and RATEBENCH_REQUIRE_TOOLS=1"
            );
        }
        eprintln!(
            "SKIPPED: {test}: numpy/scipy not installed (python3 -m pip install \"scipy<1.19\")"
        );
    }
    ok
}

/// The Python oracle: maximum likelihood of the same model on the same samples: `a`, `s`, `k`
/// under the parametric law, then each bin's scale with those held (the bins' edges given).
const ORACLE: &str = r#"
import sys, numpy as np
from scipy.optimize import minimize
d = np.loadtxt(sys.argv[1], delimiter=",")
memory, block, sigma = float(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
edges = np.array([float(x) for x in sys.argv[5].split(",")])
nb = len(d) // block
d = d[: nb * block].reshape(nb, block, 3)
t, e = d[:, :, 0], d[:, :, 1]
th = np.unwrap(d[:, :, 2], axis=1)
th = th - th[:, :1]
# Each block's rate at each sample from its own cubic (numpy's polyfit), in rad/us.
tc = t - t.mean(axis=1, keepdims=True)
om = np.empty_like(th)
for b in range(nb):
    p = np.polyfit(tc[b] * 1e-3, th[b], 3)
    om[b] = np.polyval(np.polyder(p), tc[b] * 1e-3) * 1e-3
X = np.stack([np.ones_like(tc), tc * 1e-3, (tc * 1e-3) ** 2, (tc * 1e-3) ** 3], axis=2)
# The learner fades each block by (1 - 1/memory) per sample after it.
wb = (1.0 - 1.0 / memory) ** (block * np.arange(nb - 1, -1, -1))
bins = np.searchsorted(edges, e, side="right")
nbins = len(edges) + 1
def nll(p, scale=None):
    a, s, k = p[0], np.exp(p[1]), np.exp(p[2])
    r = np.ones_like(e) if scale is None else scale[bins]
    v = om**2 * r * (s**2 + k**2 * e**2) + sigma**2
    y = th - om * a * e
    W = 1.0 / v
    A = np.einsum("bi,bij,bik->bjk", W, X, X)
    r = np.einsum("bi,bij,bi->bj", W, X, y)
    beta = np.linalg.solve(A, r[:, :, None])[:, :, 0]
    res = y - np.einsum("bij,bj->bi", X, beta)
    # Restricted likelihood: the cubic's coefficients integrated out.
    per = 0.5 * (np.log(v).sum(1) + (res**2 * W).sum(1) + np.linalg.slogdet(A)[1])
    return float((wb * per).sum())
best = minimize(nll, [0.35, np.log(80.0), np.log(0.27)], method="Nelder-Mead",
                options={"xatol": 1e-6, "fatol": 1e-6, "maxiter": 4000})
a, s, k = best.x[0], np.exp(best.x[1]), np.exp(best.x[2])
# The bins' scales with a, s, k held: the bins with samples free, the others at 1.
has = np.array([(bins == b).any() for b in range(nbins)])
def nll_r(lr):
    r = np.ones(nbins)
    r[has] = np.exp(lr)
    return nll(best.x, r)
# Within the learner's range of a scale, [1, 25].
fit = minimize(nll_r, np.full(has.sum(), 0.01), method="L-BFGS-B",
               bounds=[(0.0, np.log(25.0))] * int(has.sum()))
r = np.ones(nbins)
r[has] = np.exp(fit.x)
# Each bin's variance at its samples' mean e^2 (nan where it has none).
var = [r[b] * (s**2 + k**2 * (e[bins == b] ** 2).mean()) if has[b] else float("nan")
       for b in range(nbins)]
print(" ".join(str(x) for x in [a, s, k] + var))
"#;

/// scipy's figures (`ORACLE`) for `s`: `a`, `s`, `k` and each bin's variance, µs² (NaN for a
/// bin without samples).
fn oracle(s: &[(u64, u64, f64)]) -> Vec<f64> {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("stream.csv");
    let text: String = s
        .iter()
        .map(|(t, e, x)| format!("{t},{e},{x:.17e}\n"))
        .collect();
    std::fs::write(&csv, text).unwrap();
    let edges: Vec<String> = BIN_EDGES_US.iter().map(|e| e.to_string()).collect();
    let out = std::process::Command::new("python3")
        .arg("-c")
        .arg(ORACLE)
        .arg(&csv)
        .arg(MEMORY.to_string())
        .arg(BLOCK.to_string())
        .arg(PRIOR.sigma_rad.to_string())
        .arg(edges.join(","))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .split_whitespace()
        .map(|x| x.parse().unwrap())
        .collect()
}

/// The learner's variance of each bin at its samples' mean `e²` against scipy's (`v[3..]`):
/// within `tol` (relative) in every bin with samples.
fn bins_agree(law: &TimeLaw, s: &[(u64, u64, f64)], v: &[f64], tol: f64) {
    for b in 0..BINS {
        let e2: Vec<f64> = s
            .iter()
            .filter(|x| bin_of(x.1) == b)
            .map(|x| (x.1 as f64).powi(2))
            .collect();
        if e2.is_empty() {
            assert!(v[3 + b].is_nan(), "bin {b}: {v:?}");
            continue;
        }
        let m = e2.iter().sum::<f64>() / e2.len() as f64;
        let ours = law.scale[b] * (law.s_us.powi(2) + law.k.powi(2) * m);
        eprintln!(
            "bin {b}: learner {:.0} µs, scipy {:.0} µs",
            ours.sqrt(),
            v[3 + b].sqrt()
        );
        assert!(
            (ours / v[3 + b] - 1.0).abs() < tol,
            "bin {b}: {law:?} {v:?}"
        );
    }
}

/// The learner against scipy's maximum likelihood of the same model (the cubic per block
/// integrated out, the blocks weighted by the learner's forgetting) on the same samples at
/// 10 °/s: `a` within 0.02, `s` within 6 %, `k` within 0.03 (two estimators of one law on one
/// data set: their difference is about one standard deviation of either, 0.007, 3 %, 0.01),
/// and each bin's variance within 15 % (a difference of 0.01 in `k` is 13 % of the variance
/// at 750 µs); on a stream with a tail the law does not
/// describe ([`latched`]), each bin's variance within 20 % (the learner's prior of 32 samples
/// at the parametric law, against about 400 in the bin above the tail where that law is 3
/// times too wide, moves it by about 16 %; scipy's has no prior).
#[test]
fn the_learner_agrees_with_scipys_maximum_likelihood() {
    if !scipy() {
        return;
    }
    let w = 10f64.to_radians();
    let s = stream(16_384, 21, |_| TRUTH, move |t| 0.5 + w * t);
    let l = learn(&s);
    assert_eq!(l.counts().used, 16_384 / BLOCK as u64, "{:?}", l.counts());
    let v = oracle(&s);
    let law = l.law();
    eprintln!(
        "learner a {:.4} s {:.2} µs k {:.4}; scipy a {:.4} s {:.2} µs k {:.4}",
        law.a, law.s_us, law.k, v[0], v[1], v[2]
    );
    assert!((law.a - v[0]).abs() < 0.02, "{law:?} {v:?}");
    assert!((law.s_us / v[1] - 1.0).abs() < 0.06, "{law:?} {v:?}");
    assert!((law.k - v[2]).abs() < 0.03, "{law:?} {v:?}");
    bins_agree(&law, &s, &v, 0.15);
    let tail: Vec<(u64, u64, f64)> = latched(16_384, 22, |_| TRUTH, move |t| 0.5 + w * t, true)
        .into_iter()
        .map(|(x, _)| x)
        .collect();
    let l = learn(&tail);
    bins_agree(&l.law(), &tail, &oracle(&tail), 0.2);
}

/// A quiet host, far below the prior (`s` 15 µs, `k` 0.05, against 80 µs and 0.27: 28 and,
/// at 400 µs of excess, 17 times the variance): the learner finds its law, `s` within 10 %
/// and `k` within 0.03, and agrees with scipy's maximum likelihood (no prior) on `s` within
/// 6 %. A prior taken as 64 samples of its variances held `s` at 19 µs and `k` at 0.11 here.
#[test]
fn the_prior_does_not_hold_a_quiet_host_off_its_spread() {
    let quiet = Truth {
        s_us: 15.0,
        k: 0.05,
        ..TRUTH
    };
    let w = 100f64.to_radians();
    let s = stream(12_288, 31, |_| quiet, move |t| 0.5 + w * t);
    let law = learn(&s).law();
    eprintln!("learned {law:?}");
    assert!((law.s_us / quiet.s_us - 1.0).abs() < 0.10, "{law:?}");
    assert!((law.k - quiet.k).abs() < 0.03, "{law:?}");
    if !scipy() {
        return;
    }
    let v = oracle(&s);
    eprintln!("scipy a {:.4} s {:.2} µs k {:.4}", v[0], v[1], v[2]);
    assert!((law.s_us / v[1] - 1.0).abs() < 0.06, "{law:?} {v:?}");
}

/// Replays a dump of live encoder TPDOs (`system_encoder_time` with
/// `RATEBENCH_ENCODER_TIME_DUMP`: SYNC stamp, excess, angle, the true latch delay) through the
/// learner, in their order, and prints per rate what the u it gives each TPDO (before the TPDO
/// teaches it) makes of the true delays: RMS(z) and coverage per TPDO and of successive
/// differences. A measurement, not a check: run with `RATEBENCH_LATCH_DUMP=<csv> cargo test
/// -p ratebench-service latch::tests::replay_a_dump -- --ignored --nocapture`.
#[ignore = "a measurement on a dump named by RATEBENCH_LATCH_DUMP"]
#[test]
fn replay_a_dump() {
    let Some(path) = std::env::var_os("RATEBENCH_LATCH_DUMP") else {
        return;
    };
    let text = std::fs::read_to_string(&path).unwrap();
    let mut l = LatchLearner::new(LatchPrior {
        shift: 0.35,
        jitter_us: 80.0,
        spread: 0.27,
        sigma_rad: 1.5e-6,
    });
    // (rate, delay − shift, u) per TPDO.
    let mut rows: Vec<(f64, f64, f64, bool)> = Vec::new();
    for line in text.lines().skip(1) {
        let f: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        let (t, e, angle, delay, omega, own) = (f[0] as u64, f[1] as u64, f[3], f[4], f[6], f[7]);
        let (shift, u) = l.law().time(e, 2000);
        l.push(t, e, angle);
        rows.push((omega, delay - shift as f64, u * 1e6, own == 1.0));
    }
    eprintln!("law {:?} {:?}", l.law(), l.counts());
    for level in [1.0f64, 10.0, 100.0] {
        let w = level.to_radians();
        let r: Vec<&(f64, f64, f64, bool)> = rows
            .iter()
            .filter(|r| (r.0 - w).abs() < 0.1 * w && r.3)
            .collect();
        let m = r.iter().map(|r| r.1).sum::<f64>() / r.len() as f64;
        let z: Vec<f64> = r.iter().map(|r| (r.1 - m) / r.2).collect();
        let d: Vec<f64> = r
            .windows(2)
            .map(|p| (p[1].1 - p[0].1) / p[0].2.hypot(p[1].2))
            .collect();
        let rc = |z: &[f64]| {
            let n = z.len() as f64;
            (
                (z.iter().map(|v| v * v).sum::<f64>() / n).sqrt(),
                z.iter().filter(|v| v.abs() <= 1.96).count() as f64 / n,
            )
        };
        eprintln!(
            "{level} °/s: n {} z {:.2?} differences {:.2?} mean u {:.1}",
            r.len(),
            rc(&z),
            rc(&d),
            r.iter().map(|r| r.2).sum::<f64>() / r.len() as f64
        );
    }
}
