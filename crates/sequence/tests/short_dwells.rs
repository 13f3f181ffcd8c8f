//! Monte Carlo of the analysis at the whole-system honesty test's exact DUT and design
//! (`tests/tests/system_sequence.rs`, `HONESTY_SEQUENCE` and `issue_dut`), without the
//! service: six steps (±20, ±50, ±90 °/s) of 1.5 s, a DUT sampled at 100 Hz (150 samples a
//! dwell) with white noise 0.005 °/s per sample and a first-order Gauss-Markov bias
//! (0.0005 °/s, 0.05 s correlation: a discrete AR(1), as the virtual DUT draws it), +500 ppm
//! of scale error, 50 ppm asymmetry and 100 ppm of full-scale nonlinearity (quadratic and
//! cubic, orthogonal over the steps to the line and to |ω|); the table's 10 ms windows with
//! the bench's u (4.5e-5 °/s, fully correlated over a dwell, as `reference_correlation = 1`
//! says).
//!
//! The true standard deviation of a dwell's DUT mean is known in closed form here (the white
//! term `w²/n` and the AR(1) mean's `q/n·[(1+φ)/(1−φ) − 2φ(1−φⁿ)/(n(1−φ)²)]`): 4.276e-4 °/s.
//! The test prints and asserts the RMS and the spread of (stated DUT-mean u / that truth), and
//! the coverage of the SF, bias, asymmetry and nonlinearity intervals.
//!
//! `RATEBENCH_SHORT_MC_SEEDS` seeds (default 2000 in a release build, 400 in a debug one).

mod common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ratebench_sequence::{Results, Sequence, StepRecord, WindowRate, analyse};

const SF: f64 = 1.0005;
const ASYM: f64 = 50e-6;
const BIAS: f64 = 0.02;
const FS: f64 = 100.0;
const NL_PPM: f64 = 100.0;
const RATES: [f64; 6] = [90.0, 50.0, 20.0, -20.0, -50.0, -90.0];

/// The DUT's noise and the dwell.
#[derive(Clone, Copy, Debug)]
struct Noise {
    /// Samples a second.
    hz: f64,
    /// Dwell, s.
    dwell_s: f64,
    /// White noise per sample, °/s.
    white: f64,
    /// Gauss-Markov standard deviation, °/s, and correlation time, s.
    gm_sigma: f64,
    gm_tau_s: f64,
    /// `dut_noise = "per-step"` instead of pooled.
    per_step: bool,
}

const ISSUE: Noise = Noise {
    hz: 100.0,
    dwell_s: 1.5,
    white: 0.005,
    gm_sigma: 0.0005,
    gm_tau_s: 0.05,
    per_step: false,
};

impl Noise {
    fn samples(&self) -> usize {
        (self.dwell_s * self.hz).round() as usize
    }

    fn phi(&self) -> f64 {
        (-1.0 / (self.hz * self.gm_tau_s)).exp()
    }

    /// The exact standard deviation of an `n`-sample mean of this noise.
    fn true_sd(&self) -> f64 {
        let n = self.samples() as f64;
        let phi = self.phi();
        let q = self.gm_sigma * self.gm_sigma;
        let gm = q / n
            * ((1.0 + phi) / (1.0 - phi)
                - 2.0 * phi * (1.0 - phi.powf(n)) / (n * (1.0 - phi).powi(2)));
        (self.white * self.white / n + gm).sqrt()
    }
}

fn sequence(d: Noise) -> Sequence {
    let mut s = format!(
        "unit = \"deg/s\"\naccel = 200.0\nsettle_s = 0.5\ndut_noise = \"{}\"\n[dut]\nname = \"mc\"\n\
         scale_factor = 1.0\nfull_scale = {FS}\noutput_unit = \"deg/s\"\n\
         link = {{ kind = \"ascii\", path = \"/dev/null\", columns = \"t,rate\" }}\n",
        if d.per_step { "per-step" } else { "pooled" }
    );
    for r in RATES {
        s += &format!("[[step]]\nrate = {r}\ndwell_s = {}\n", d.dwell_s);
    }
    Sequence::from_toml(&s, "short.toml").unwrap()
}

/// `k·(0.6·q2(u) + q3(u))`, orthogonal over the steps to {1, u, |u|}, largest |value| NL_PPM
/// of full-scale output.
fn nonlinearity() -> impl Fn(f64) -> f64 {
    let us: Vec<f64> = RATES.iter().map(|r| r / FS).collect();
    let n = us.len() as f64;
    let a3 = us.iter().map(|u| u.powi(4)).sum::<f64>() / us.iter().map(|u| u * u).sum::<f64>();
    let sa: f64 = us.iter().map(|u| u.abs()).sum();
    let sa2: f64 = us.iter().map(|u| u * u).sum();
    let sa3: f64 = us.iter().map(|u| u.abs().powi(3)).sum();
    let a2 = (n * sa3 - sa * sa2) / (n * sa2 - sa * sa);
    let b2 = (sa2 - a2 * sa) / n;
    let shape = move |u: f64| 0.6 * (u * u - a2 * u.abs() - b2) + (u.powi(3) - a3 * u);
    let peak = us.iter().map(|&u| shape(u).abs()).fold(0.0, f64::max);
    let k = NL_PPM * 1e-6 * SF * FS / peak;
    move |w: f64| k * shape(w / FS)
}

fn response(w: f64, nl: &dyn Fn(f64) -> f64) -> f64 {
    let sf = SF * (1.0 + w.signum() * ASYM / 2.0);
    sf * w + BIAS + nl(w)
}

struct Run {
    results: Results,
    truth_sf: f64,
    truth_bias: f64,
    truth_asym: f64,
    truth_nl: f64,
}

fn run(seed: u64, d: Noise) -> Run {
    let seq = sequence(d);
    let (_, timings) = seq.to_profile();
    let nl = nonlinearity();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let z = Normal::new(0.0, 1.0).unwrap();
    let n = d.samples();
    let phi = d.phi();
    let drive = d.gm_sigma * (1.0 - phi * phi).sqrt();
    let d2r = std::f64::consts::PI / 180.0;
    let table_u = 4.5e-5;
    let mut records = Vec::new();
    let mut exact = Vec::new();
    // the Gauss-Markov bias runs on between dwells (stationary at each dwell's start)
    for t in &timings {
        let w = seq.steps[t.step].rate;
        let (t0, t1) = (t.dwell_start_s, t.dwell_end_s);
        let mut b = d.gm_sigma * z.sample(&mut rng);
        let dut: Vec<(f64, f64)> = (0..n)
            .map(|i| {
                let time = t0 + (i as f64 + 0.5) / d.hz;
                let y = response(w, &nl) + b + d.white * z.sample(&mut rng);
                b = phi * b + drive * z.sample(&mut rng);
                (time, y)
            })
            .collect();
        let common = table_u * z.sample(&mut rng);
        let nw = ((t1 - t0) / 0.01).round() as usize;
        let reference: Vec<WindowRate> = (1..=nw)
            .map(|j| WindowRate {
                t: t0 + j as f64 * 0.01,
                window_s: 0.01,
                rate: (w + common) * d2r,
                u: table_u * d2r,
            })
            .collect();
        exact.push((w, response(w, &nl)));
        records.push(StepRecord {
            run: t.run,
            step: t.step,
            dwell_start_s: t0,
            dwell_end_s: t1,
            dut,
            reference,
        });
    }
    let results = analyse(&seq, &records).unwrap();
    let truth = common::estimand(&results, &exact, FS);
    Run {
        truth_sf: truth.fit.slope,
        truth_bias: truth.fit.intercept,
        truth_asym: truth.asymmetry.unwrap().asymmetry_ppm,
        truth_nl: truth.nonlinearity_ppm,
        results,
    }
}

/// What a set of seeds says.
struct Summary {
    /// Coverage of ±2u, RMS z: SF, bias, asymmetry, nonlinearity.
    inside: [f64; 4],
    rms: [f64; 4],
    /// RMS and sd of (stated DUT-mean u / true sd), over every step of every seed.
    u_rms: f64,
    u_sd: f64,
    /// The quartiles and the median of (stated u / true sd).
    u_quartiles: [f64; 3],
    /// The mean of the stated degrees of freedom of the DUT-mean u.
    dof: f64,
}

fn summarise(d: Noise, seeds: u64, first: u64) -> Summary {
    let truth = d.true_sd();
    let mut z: [Vec<f64>; 4] = Default::default();
    let (mut q, mut dof) = (Vec::new(), Vec::new());
    for seed in first..first + seeds {
        let r = run(seed, d);
        let res = &r.results;
        // pooled, the weights are equal and the estimand is the injected SF; per step they
        // are not, and the nonlinear DUT's weighted line has its own slope (docs/sequence.md)
        let sf = if d.per_step { r.truth_sf } else { SF };
        z[0].push((res.scale_factor - sf) / res.scale_factor_u);
        z[1].push((res.bias - r.truth_bias) / res.bias_u);
        z[2].push((res.asymmetry_ppm.unwrap() - r.truth_asym) / res.asymmetry_u_ppm.unwrap());
        z[3].push((res.nonlinearity_ppm - r.truth_nl) / res.nonlinearity_u_ppm);
        for s in &res.steps {
            q.push(s.dut_mean_u / truth);
            dof.push(s.dut_mean_u_dof);
        }
    }
    let n = seeds as f64;
    let inside = std::array::from_fn(|k| z[k].iter().filter(|v| v.abs() <= 2.0).count() as f64 / n);
    let rms = std::array::from_fn(|k| (z[k].iter().map(|v| v * v).sum::<f64>() / n).sqrt());
    let m = q.len() as f64;
    let mean = q.iter().sum::<f64>() / m;
    let mut sorted = q.clone();
    sorted.sort_by(f64::total_cmp);
    let at =
        |f: f64| sorted[((f * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1)];
    Summary {
        inside,
        rms,
        u_rms: (q.iter().map(|v| v * v).sum::<f64>() / m).sqrt(),
        u_sd: (q.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / m).sqrt(),
        u_quartiles: [at(0.25), at(0.5), at(0.75)],
        dof: dof.iter().filter(|d| d.is_finite()).sum::<f64>() / dof.len() as f64,
    }
}

fn print(name: &str, d: Noise, seeds: u64, s: &Summary) {
    let names = ["SF", "bias", "asymmetry", "nonlinearity"];
    let mut line = format!(
        "{name}: {seeds} seeds, true sd of a dwell mean {:.4e}; stated u / true: RMS {:.3}, sd {:.3}, \
         quartiles {:.3?}; mean dof {:.0};",
        d.true_sd(),
        s.u_rms,
        s.u_sd,
        s.u_quartiles,
        s.dof
    );
    for (k, name) in names.iter().enumerate() {
        line += &format!(
            " {name}: ±2u {:.1} %, RMS z {:.2};",
            100.0 * s.inside[k],
            s.rms[k]
        );
    }
    println!("{line}");
}

fn seeds() -> u64 {
    std::env::var("RATEBENCH_SHORT_MC_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        // a debug build is about ten times slower: fewer seeds, wider bounds (`check`)
        .unwrap_or(if cfg!(debug_assertions) { 400 } else { 2000 })
}

/// The issue's DUT in 1.5 s dwells, pooled: the DUT-mean u is the truth to within a few per
/// cent in most seeds (median of u/true in 0.92..1.02, interquartile range below 0.08; RMS
/// in 0.95..1.08; measured over 2000 seeds: median 0.963, quartiles 0.946 and 0.985, RMS
/// 1.017, sd 0.14, against RMS 1.044 and sd 0.20 for the Allan-tail pooling before), and the
/// SF, bias and asymmetry intervals cover as an honest u says: ±2u holds the truth in
/// 93..97.5 % of 2000 seeds (95.45 % expected; the binomial sd is 0.47 %, so these bounds are
/// 4 sd from it, and a u 10 % low, which covers 92.5 %, fails), RMS z 0.92..1.08 (its sd over
/// 2000 seeds is about 0.016). The nonlinearity, a largest residual biased up by noise,
/// within ±2u in at least 93 %. Fewer seeds (`RATEBENCH_SHORT_MC_SEEDS`) widen the bounds
/// by the binomial sd.
#[test]
fn the_issue_duts_short_dwells_get_an_honest_precise_u() {
    let seeds = seeds();
    let s = summarise(ISSUE, seeds, 0);
    print("issue DUT, 1.5 s dwells, pooled", ISSUE, seeds, &s);
    check(&s, seeds);
}

/// The same DUT with `dut_noise = "per-step"`: each step's u from its own model (fewer
/// degrees of freedom, widened by Student's t): the intervals cover as the pooled ones do,
/// the u is noisier. The SF is judged against the estimand (the same fit of the noise-free
/// DUT with the run's u): with unequal weights the nonlinear DUT's line is not the designed
/// one (against 1.0005 the SF is inside ±2u in only about half the seeds: why pooling is the
/// default).
#[test]
fn per_step_noise_models_cover_as_well() {
    let seeds = seeds() / 2;
    let d = Noise {
        per_step: true,
        ..ISSUE
    };
    let s = summarise(d, seeds, 100_000);
    print("issue DUT, 1.5 s dwells, per step", d, seeds, &s);
    let slack = 4.0 * (0.0455f64 * 0.9545 / seeds as f64).sqrt();
    for (k, name) in ["SF", "bias", "asymmetry"].iter().enumerate() {
        assert!(
            s.inside[k] > 0.93 - slack && s.inside[k] < 0.98 + slack,
            "{name}: ±2u holds the truth in {}",
            s.inside[k]
        );
    }
    assert!(s.u_rms > 0.9 && s.u_rms < 1.2, "u / true: RMS {}", s.u_rms);
}

fn check(s: &Summary, seeds: u64) {
    // the bounds for 2000 seeds, widened by 4 binomial sd beyond them for fewer
    let extra = 4.0
        * (0.0455f64 * 0.9545).sqrt()
        * (1.0 / (seeds as f64).sqrt() - 1.0 / 2000f64.sqrt()).max(0.0);
    let [q1, med, q3] = s.u_quartiles;
    assert!(med > 0.92 && med < 1.02, "u / true: median {med}");
    assert!(q3 - q1 < 0.08, "u / true: quartiles {q1} {q3}");
    assert!(
        s.u_rms > 0.95 && s.u_rms < 1.08,
        "u / true: RMS {}",
        s.u_rms
    );
    for (k, name) in ["SF", "bias", "asymmetry"].iter().enumerate() {
        assert!(
            s.inside[k] > 0.93 - extra && s.inside[k] < 0.975 + extra,
            "{name}: ±2u holds the truth in {}",
            s.inside[k]
        );
        assert!(
            s.rms[k] > 0.92 - extra && s.rms[k] < 1.08 + extra,
            "{name}: RMS z {}",
            s.rms[k]
        );
    }
    assert!(
        s.inside[3] >= 0.93 - extra,
        "nonlinearity: ±2u {}",
        s.inside[3]
    );
}
