//! Monte Carlo honesty of the analysis on synthetic records (no service, no bench).
//!
//! The DUT: output = SF·ω·(1 ± a/2) + bias + NL(ω) + white noise + AR(1) correlated noise, with
//! SF = 1 + 500 ppm (nominal 1), a = 50 ppm, NL of 100 ppm of full-scale output made of a
//! quadratic and a cubic term (each orthogonalised, over the step rates, against the line and
//! |ω|, so that the injected SF, bias and asymmetry are what an exact fit recovers). The table's
//! true rate wobbles (both the DUT and the reference see it); the reference windows carry
//! errors with correlation ρ inside a dwell, as the analysis is told.
//!
//! "Truth" for each run is the estimand: the same analysis (`fit_summary`) on noise-free step
//! values with the run's own u (for the SF it is 1.0005 to a fraction of a ppm).

use std::f64::consts::TAU;

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use ratebench_sequence::{Results, Sequence, StepRecord, WindowRate, analyse};

const SF: f64 = 1.0005;
const ASYM: f64 = 50e-6;
const BIAS: f64 = 0.02; // °/s
const FS: f64 = 100.0; // °/s
const NL_PPM: f64 = 100.0;
const DUT_HZ: f64 = 50.0;
const WINDOW_S: f64 = 0.1;
const RHO: f64 = 0.3;
// whole turns in 36 s each: 1, 2, 5, 8, 10 turns (equal dwells, so equal nominal weights)
const MAGNITUDES: [f64; 5] = [10.0, 20.0, 50.0, 80.0, 100.0];
const DWELL_S: f64 = 36.0;

fn sequence_text(rho: f64, dwell_s: f64) -> String {
    let mut s = format!(
        "unit = \"deg/s\"\naccel = 20.0\nsettle_s = 1.0\nreference_correlation = {rho}\n\n\
         [dut]\nname = \"synthetic\"\nscale_factor = 1.0\nfull_scale = {FS}\noutput_unit = \"deg/s\"\n\
         link = {{ kind = \"ascii\", path = \"/dev/null\", columns = \"t,rate\" }}\n\n\
         [[step]]\nrate = 0.0\ndwell_s = {dwell_s}\n"
    );
    for m in MAGNITUDES {
        for sign in [1.0, -1.0] {
            let turns = m * dwell_s / 360.0;
            if turns >= 1.0 && turns.fract() == 0.0 {
                s += &format!("\n[[step]]\nrate = {}\ndwell_turns = {turns}\n", sign * m);
            } else {
                // short dwells: seconds (the synthetic DUT sees no Earth rate to cancel)
                s += &format!("\n[[step]]\nrate = {}\ndwell_s = {dwell_s}\n", sign * m);
            }
        }
    }
    s
}

/// The nonlinearity: c2·q2(u) + c3·q3(u), u = ω/FS, q2 ⟂ {1, |u|}, q3 ⟂ {u}, over the steps,
/// scaled so that its largest value over the steps is NL_PPM of full-scale output.
struct Nonlinearity {
    a2: f64,
    b2: f64,
    a3: f64,
    scale: f64,
}

impl Nonlinearity {
    fn new(rates: &[f64]) -> Self {
        let us: Vec<f64> = rates.iter().map(|r| r / FS).collect();
        // q3 = u³ − a3·u, a3 = Σu⁴/Σu²
        let a3 = us.iter().map(|u| u.powi(4)).sum::<f64>() / us.iter().map(|u| u * u).sum::<f64>();
        // q2 = u² − a2·|u| − b2: least squares of u² on {|u|, 1}
        let n = us.len() as f64;
        let (sa, sa2) = (
            us.iter().map(|u| u.abs()).sum::<f64>(),
            us.iter().map(|u| u * u).sum::<f64>(),
        );
        let sa3: f64 = us.iter().map(|u| u.abs().powi(3)).sum();
        let a2 = (n * sa3 - sa * sa2) / (n * sa2 - sa * sa);
        let b2 = (sa2 - a2 * sa) / n;
        let mut nl = Nonlinearity {
            a2,
            b2,
            a3,
            scale: 1.0,
        };
        let peak = rates.iter().map(|&r| nl.value(r).abs()).fold(0.0, f64::max);
        nl.scale = NL_PPM * 1e-6 * SF * FS / peak;
        nl
    }

    fn value(&self, rate: f64) -> f64 {
        let u = rate / FS;
        let q2 = u * u - self.a2 * u.abs() - self.b2;
        let q3 = u.powi(3) - self.a3 * u;
        self.scale * (0.6 * q2 + 1.0 * q3)
    }
}

fn response(nl: &Nonlinearity, w: f64, asym: f64) -> f64 {
    let sf = if w >= 0.0 {
        SF * (1.0 + asym / 2.0)
    } else {
        SF * (1.0 - asym / 2.0)
    };
    sf * w + BIAS + nl.value(w)
}

struct Run {
    results: Results,
    truth_sf: f64,
    truth_bias: f64,
    truth_nl: f64,
    truth_asym: f64,
    predicted_sf_u: f64,
}

/// A synthetic design: `table_u` is each window's u, °/s; a fraction `outliers` of the
/// windows have 30 times that u (and an error drawn at it); `linear` drops the nonlinearity
/// and the asymmetry (whose `|ω|` term a line leaves in the residuals too).
#[derive(Clone, Copy)]
struct Design {
    table_u: f64,
    dwell_s: f64,
    outliers: f64,
    linear: bool,
    /// The DUT's AR(1) noise (0.01 °/s in the long design; 0 leaves white noise only).
    ar_sigma: f64,
    /// The reference's window length, s.
    window_s: f64,
    /// The table's rate ripple, 36 per turn (a rate table's cogging), RMS °/s: the true rate,
    /// which the DUT and the reference both see.
    ripple: f64,
    /// The table's slow rate wander (AR(1), 0.3 s correlation time), RMS °/s, likewise.
    wander: f64,
}

const LONG: Design = Design {
    table_u: 1e-3,
    dwell_s: DWELL_S,
    outliers: 0.0,
    linear: false,
    ar_sigma: 0.01,
    window_s: WINDOW_S,
    ripple: 0.0,
    wander: 0.0,
};

/// One synthetic sequence of the long design with windows of u `table_u`, °/s.
fn run(seed: u64, table_u: f64) -> Run {
    run_design(seed, Design { table_u, ..LONG })
}

fn run_design(seed: u64, d: Design) -> Run {
    let table_u = d.table_u;
    let seq = Sequence::from_toml(&sequence_text(RHO, d.dwell_s), "mc.toml").unwrap();
    let rates: Vec<f64> = seq.steps.iter().map(|s| s.rate).collect();
    let mut nl = Nonlinearity::new(&rates);
    let asym = if d.linear { 0.0 } else { ASYM };
    if d.linear {
        nl.scale = 0.0;
    }
    let (_, timings) = seq.to_profile();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let z = Normal::new(0.0, 1.0).unwrap();
    let (white, ar_sigma, phi): (f64, f64, f64) = (0.02, d.ar_sigma, 0.9);
    let mut records = Vec::new();
    let mut exact = Vec::new();
    for t in &timings {
        let nominal = seq.steps[t.step].rate;
        let (t0, t1) = (t.dwell_start_s, t.dwell_end_s);
        // the table's true rate: nominal + a small wobble, whose window means are exact
        let (wa, wf) = (2e-3, 0.7);
        // with a ripple or a wander: those on a 1 ms grid (no draw without them: the other
        // designs' draws stay as they were)
        let fine = 1e-3;
        let grid: Vec<f64> = if d.ripple > 0.0 || d.wander > 0.0 {
            let phase = rng.random::<f64>() * TAU;
            let f_ripple = 36.0 * nominal.abs() / 360.0;
            let phi_w = (-fine / 0.3f64).exp();
            let mut a = 0.0;
            (0..=((t1 - t0) / fine).ceil() as usize)
                .map(|i| {
                    let time = t0 + i as f64 * fine;
                    a = phi_w * a + (1.0 - phi_w * phi_w).sqrt() * d.wander * z.sample(&mut rng);
                    d.ripple * 2f64.sqrt() * (TAU * f_ripple * time + phase).sin() + a
                })
                .collect()
        } else {
            Vec::new()
        };
        let index = |time: f64| (((time - t0) / fine).round().max(0.0) as usize).min(grid.len());
        let extra = |time: f64| grid.get(index(time)).copied().unwrap_or(0.0);
        let extra_mean = |a: f64, b: f64| {
            let (i, j) = (index(a), index(b).max(index(a) + 1).min(grid.len()));
            if i >= j {
                0.0
            } else {
                grid[i..j].iter().sum::<f64>() / (j - i) as f64
            }
        };
        let omega = |time: f64| nominal + wa * (TAU * wf * time).sin() + extra(time);
        let omega_mean = |a: f64, b: f64| {
            nominal - wa * ((TAU * wf * b).cos() - (TAU * wf * a).cos()) / (TAU * wf * (b - a))
                + extra_mean(a, b)
        };
        let n = ((t1 - t0) * DUT_HZ).floor() as usize;
        let mut ar = 0.0;
        let mut dut = Vec::with_capacity(n);
        let mut exact_y = 0.0;
        for i in 0..n {
            let time = t0 + (i as f64 + 0.5) / DUT_HZ;
            ar = phi * ar + (1.0 - phi * phi).sqrt() * ar_sigma * z.sample(&mut rng);
            let y = response(&nl, omega(time), asym);
            exact_y += y / n as f64;
            dut.push((time, y + white * z.sample(&mut rng) + ar));
        }
        let window_s = d.window_s;
        let nw = ((t1 - t0) / window_s).floor() as usize;
        // the analysis's model: a part common to the dwell, √ρ·min(u_i, m), and the rest own
        let common = RHO.sqrt() * table_u * z.sample(&mut rng);
        let reference: Vec<WindowRate> = (0..nw)
            .map(|j| {
                let (a, b) = (t0 + j as f64 * window_s, t0 + (j + 1) as f64 * window_s);
                // (no draw without outliers: the long design's draws stay as they were)
                let u = if d.outliers > 0.0 && rng.random::<f64>() < d.outliers {
                    30.0 * table_u
                } else {
                    table_u
                };
                let own = (u * u - RHO * table_u * table_u).sqrt();
                let e = common + own * z.sample(&mut rng);
                let d2r = std::f64::consts::PI / 180.0;
                WindowRate {
                    t: b,
                    window_s,
                    rate: (omega_mean(a, b) + e) * d2r,
                    u: u * d2r,
                }
            })
            .collect();
        let x_exact = omega_mean(t0, t0 + nw as f64 * window_s);
        exact.push((x_exact, exact_y));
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
    // the docs' prediction: u_SF² = 1 / Σ W_i (x_i − x̄_W)², W_i = 1/(u_yi² + SF² u_xi²)
    let w: Vec<f64> = results
        .steps
        .iter()
        .map(|s| 1.0 / (s.dut_mean_u.powi(2) + SF * SF * s.input_rate_u.powi(2)))
        .collect();
    let sw: f64 = w.iter().sum();
    let xbar = results
        .steps
        .iter()
        .zip(&w)
        .map(|(s, w)| w * s.input_rate)
        .sum::<f64>()
        / sw;
    let sxx: f64 = results
        .steps
        .iter()
        .zip(&w)
        .map(|(s, w)| w * (s.input_rate - xbar).powi(2))
        .sum();
    Run {
        truth_sf: truth.fit.slope,
        truth_bias: truth.fit.intercept,
        truth_nl: truth.nonlinearity_ppm,
        truth_asym: truth.asymmetry.unwrap().asymmetry_ppm,
        predicted_sf_u: (1.0 / sxx).sqrt(),
        results,
    }
}

fn std(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

const SEEDS: u64 = 40;

#[test]
fn the_scale_factor_nonlinearity_and_asymmetry_are_honest_over_seeds() {
    let (mut sf_in, mut nl_in, mut asym_in, mut bias_in) = (0, 0, 0, 0);
    let mut max_dev = 0.0f64;
    let (mut sf_in1, mut nl_in1, mut asym_in1) = (0, 0, 0);
    let mut sf_err = Vec::new();
    let mut sf_u = Vec::new();
    for seed in 0..SEEDS {
        let r = run(seed, 1e-3);
        let res = &r.results;
        // the estimand is the injected SF (the nonlinearity is orthogonal to the line for
        // equal weights; the estimated weights move it by a small fraction of u)
        assert!(
            (r.truth_sf - SF).abs() < 0.2 * res.scale_factor_u,
            "seed {seed}: estimand SF {} u {}",
            r.truth_sf,
            res.scale_factor_u
        );
        let au = res.asymmetry_u_ppm.unwrap();
        assert!(
            (r.truth_asym - ASYM * 1e6).abs() < 0.2 * au,
            "seed {seed}: estimand asym {}",
            r.truth_asym
        );
        assert!(
            (r.truth_nl - NL_PPM).abs() < 30.0,
            "seed {seed}: estimand NL {}",
            r.truth_nl
        );
        max_dev = max_dev.max((r.truth_sf - SF).abs() / res.scale_factor_u);
        if (res.scale_factor - SF).abs() <= 2.0 * res.scale_factor_u {
            sf_in += 1;
        }
        if (res.scale_factor - SF).abs() <= res.scale_factor_u {
            sf_in1 += 1;
        }
        if (res.nonlinearity_ppm - r.truth_nl).abs() <= res.nonlinearity_u_ppm {
            nl_in1 += 1;
        }
        if (res.asymmetry_ppm.unwrap() - r.truth_asym).abs() <= res.asymmetry_u_ppm.unwrap() {
            asym_in1 += 1;
        }
        if (res.nonlinearity_ppm - r.truth_nl).abs() <= 2.0 * res.nonlinearity_u_ppm {
            nl_in += 1;
        }
        let (a, au) = (res.asymmetry_ppm.unwrap(), res.asymmetry_u_ppm.unwrap());
        if (a - r.truth_asym).abs() <= 2.0 * au {
            asym_in += 1;
        }
        if (res.bias - r.truth_bias).abs() <= 2.0 * res.bias_u {
            bias_in += 1;
        }
        sf_err.push(res.scale_factor - SF);
        sf_u.push(res.scale_factor_u);
        // the reported u is the docs' formula (York's uses the adjusted x; they differ little)
        let q = res.scale_factor_u / r.predicted_sf_u;
        assert!(
            (q - 1.0).abs() < 0.02,
            "seed {seed}: York u / formula = {q}"
        );
        assert!(res.scale_factor_u >= res.scale_factor_u_without_table);
    }
    let mean_u = sf_u.iter().sum::<f64>() / sf_u.len() as f64;
    println!(
        "inside ±2u: SF {sf_in}/{SEEDS}, NL {nl_in}/{SEEDS}, asymmetry {asym_in}/{SEEDS}, bias {bias_in}/{SEEDS}; \
         inside ±1u: SF {sf_in1}, NL {nl_in1}, asymmetry {asym_in1}; \
         SF error std {:.3e} vs mean u {:.3e}; estimand SF off 1.0005 by at most {max_dev:.3} u",
        std(&sf_err),
        mean_u
    );
    let need = (0.9 * SEEDS as f64).ceil() as usize;
    assert!(sf_in >= need, "SF covered in {sf_in}/{SEEDS}");
    assert!(nl_in >= need, "nonlinearity covered in {nl_in}/{SEEDS}");
    assert!(asym_in >= need, "asymmetry covered in {asym_in}/{SEEDS}");
    assert!(bias_in >= need, "bias covered in {bias_in}/{SEEDS}");
    // the u is neither much too small nor much too large: the scatter matches it
    let ratio = std(&sf_err) / mean_u;
    assert!(ratio > 0.6 && ratio < 1.4, "SF scatter / u = {ratio}");
}

#[test]
fn a_coarser_table_grows_the_scale_factor_u_as_predicted() {
    let (mut fine_err, mut coarse_err, mut fine_u, mut coarse_u, mut bare_u) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for seed in 0..SEEDS {
        let f = run(1000 + seed, 1e-3);
        let c = run(1000 + seed, 5e-3);
        fine_err.push(f.results.scale_factor - SF);
        coarse_err.push(c.results.scale_factor - SF);
        fine_u.push(f.results.scale_factor_u);
        coarse_u.push(c.results.scale_factor_u);
        bare_u.push(c.results.scale_factor_u_without_table);
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (uf, uc, ub) = (mean(&fine_u), mean(&coarse_u), mean(&bare_u));
    let (sf, sc) = (std(&fine_err), std(&coarse_err));
    println!(
        "SF u: table exact {ub:.3e}, fine table {uf:.3e}, coarse table {uc:.3e} (predicted growth ×{:.2}); \
         observed scatter fine {sf:.3e}, coarse {sc:.3e} (×{:.2})",
        uc / uf,
        sc / sf
    );
    // the coarse table matters: the predicted u grows clearly
    assert!(uc / uf > 1.5, "{uc} / {uf}");
    // and the SF's real scatter grows by what the u predicted, within the scatter of 40 seeds
    let observed = sc / sf;
    let predicted = uc / uf;
    assert!(
        (observed / predicted - 1.0).abs() < 0.3,
        "observed ×{observed}, predicted ×{predicted}"
    );
    assert!(
        (sc / uc - 1.0).abs() < 0.35,
        "coarse scatter {sc} vs u {uc}"
    );
}

#[test]
fn repeatability_is_the_scatter_of_the_per_run_scale_factors() {
    // three runs of three steps with exact data but a different SF per run
    let text = "unit = \"deg/s\"\naccel = 10.0\nruns = 3\n[dut]\nscale_factor = 1.0\nfull_scale = 10.0\n\
                link = { kind = \"ascii\", path = \"/dev/null\", columns = \"rate\" }\n\
                [[step]]\nrate = -10.0\ndwell_s = 1.0\n[[step]]\nrate = 0.0\ndwell_s = 1.0\n\
                [[step]]\nrate = 10.0\ndwell_s = 1.0\n";
    let seq = Sequence::from_toml(text, "rep.toml").unwrap();
    let sfs = [1.0001, 1.0003, 0.9999];
    let mut records = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let z = Normal::new(0.0, 1e-6).unwrap();
    for (run, sf) in sfs.iter().enumerate() {
        for (k, step) in seq.steps.iter().enumerate() {
            let t0 = 10.0 * (3 * run + k) as f64;
            let dut = (0..100)
                .map(|i| (t0 + i as f64 * 0.01, sf * step.rate + z.sample(&mut rng)))
                .collect();
            let reference = (1..=10)
                .map(|j| WindowRate {
                    t: t0 + j as f64 * 0.1,
                    window_s: 0.1,
                    rate: step.rate_rad_s,
                    u: 1e-9,
                })
                .collect();
            records.push(StepRecord {
                run: run as u32,
                step: k,
                dwell_start_s: t0,
                dwell_end_s: t0 + 1.0,
                dut,
                reference,
            });
        }
    }
    let r = analyse(&seq, &records).unwrap();
    assert_eq!(r.run_scale_factors.len(), 3);
    for (got, want) in r.run_scale_factors.iter().zip(sfs) {
        assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    }
    // std of (1.0001, 1.0003, 0.9999) = 2e-4; mean 1.0001 => 199.98 ppm
    let rep = r.repeatability_ppm.unwrap();
    assert!((rep - 2e-4 / 1.0001 * 1e6).abs() < 1.0, "{rep}");
}

#[test]
fn results_json_report_and_plots_are_written() {
    let r = run(7, 1e-3);
    let dir = tempfile::tempdir().unwrap();
    let files = ratebench_sequence::write_outputs(&r.results, dir.path()).unwrap();
    // to look at them: RATEBENCH_SEQUENCE_OUT=/some/dir
    if let Ok(keep) = std::env::var("RATEBENCH_SEQUENCE_OUT") {
        ratebench_sequence::write_outputs(&r.results, std::path::Path::new(&keep)).unwrap();
    }
    assert_eq!(files.len(), 5);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("results.json")).unwrap())
            .unwrap();
    for key in [
        "scale_factor",
        "scale_factor_u",
        "bias",
        "bias_u",
        "nonlinearity_ppm",
        "asymmetry_ppm",
        "asymmetry_u_ppm",
        "scale_factor_u_without_table",
    ] {
        assert!(json[key].is_number(), "{key}: {}", json[key]);
    }
    // (serde_json's parser may round the last bit)
    let sf = json["scale_factor"].as_f64().unwrap();
    assert!((sf - r.results.scale_factor).abs() <= 4.0 * f64::EPSILON * sf.abs());
    let steps = json["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 11);
    for key in ["input_rate", "input_rate_u", "dut_mean", "dut_mean_u"] {
        assert!(steps[3][key].as_f64().unwrap().is_finite(), "{key}");
    }
    let md = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(md.contains("| scale factor (deg/s per deg/s) |"), "{md}");
    assert!(md.contains("the table contributes"), "{md}");
    for png in ["output_vs_rate.png", "residuals_ppm.png", "dut_allan.png"] {
        let bytes = std::fs::read(dir.path().join(png)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
        assert!(bytes.len() > 5000, "{png}: {} bytes", bytes.len());
    }
}

/// The z of SF, bias, asymmetry and nonlinearity against their truth over `seeds` seeds.
fn coverage(design: Design, seeds: u64, first: u64) -> ([Vec<f64>; 4], String) {
    let names = ["SF", "bias", "asymmetry", "nonlinearity"];
    let mut z: [Vec<f64>; 4] = Default::default();
    let mut floor_over_u = 0.0;
    for seed in first..first + seeds {
        let r = run_design(seed, design);
        let res = &r.results;
        z[0].push((res.scale_factor - SF) / res.scale_factor_u);
        z[1].push((res.bias - r.truth_bias) / res.bias_u);
        z[2].push((res.asymmetry_ppm.unwrap() - r.truth_asym) / res.asymmetry_u_ppm.unwrap());
        z[3].push((res.nonlinearity_ppm - r.truth_nl) / res.nonlinearity_u_ppm);
        floor_over_u += res.nonlinearity_noise_ppm / res.nonlinearity_u_ppm / seeds as f64;
    }
    let n = seeds as f64;
    let mut line = format!("{seeds} seeds:");
    for (k, name) in names.iter().enumerate() {
        let inside = z[k].iter().filter(|v| v.abs() <= 2.0).count() as f64 / n;
        let inside1 = z[k].iter().filter(|v| v.abs() <= 1.0).count() as f64 / n;
        line += &format!(
            " {name}: ±2u {:.1} %, ±1u {:.1} %, mean z {:+.2}, RMS z {:.2};",
            100.0 * inside,
            100.0 * inside1,
            mean_of(&z[k]),
            rms_of(&z[k])
        );
    }
    line += &format!(" nonlinearity noise floor {floor_over_u:.2} u");
    (z, line)
}

fn mean_of(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn rms_of(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

fn inside_2u(v: &[f64]) -> f64 {
    v.iter().filter(|x| x.abs() <= 2.0).count() as f64 / v.len() as f64
}

fn mc_seeds() -> u64 {
    std::env::var("RATEBENCH_MC_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1000)
}

/// The short design (4 s dwells, 2 % of the table's windows 30 times coarser, a white-noise
/// DUT) over `RATEBENCH_MC_SEEDS` seeds (default 1000): the SF, bias and asymmetry intervals
/// hold their truth as often as an honest u says (95.4 % within ±2u; the binomial scatter of
/// that fraction is 0.7 % at 1000 seeds), with RMS z near 1 and no bias; the nonlinearity
/// (a largest residual, biased up by noise) within ±2u in at least 90 %. The DUT mean's u is
/// about 7 % conservative here (RMS z 0.93): the pooled Allan slope is noisy over 200-sample
/// dwells, and bounding it at white noise's −1/2 keeps only its flatter side; the bounds
/// below allow that, not a u that is too small.
#[test]
fn intervals_cover_their_truth_over_thousands_of_seeds() {
    let white = Design {
        table_u: 1e-3,
        dwell_s: 4.0,
        outliers: 0.02,
        linear: false,
        ar_sigma: 0.0,
        ..LONG
    };
    let (z, line) = coverage(white, mc_seeds(), 10_000);
    println!("white-noise DUT, 4 s dwells, 2 % coarse windows, {line}");
    for (k, name) in ["SF", "bias", "asymmetry"].iter().enumerate() {
        let (c, m, r) = (inside_2u(&z[k]), mean_of(&z[k]), rms_of(&z[k]));
        assert!(c > 0.93 && c < 0.99, "{name}: ±2u holds the truth in {c}");
        assert!(m.abs() < 0.15, "{name}: mean z {m}");
        assert!(r > 0.82 && r < 1.1, "{name}: RMS z {r}");
    }
    let c = inside_2u(&z[3]);
    assert!(c >= 0.9, "nonlinearity ±2u: {c}");
    // biased up, by less than its u (the largest true residual is shared by few steps)
    let m = mean_of(&z[3]);
    assert!(m > 0.0 && m < 1.0, "nonlinearity: mean z {m}");
}

/// The same with the DUT's correlated noise (AR(1), 0.19 s correlation time) in 4 s dwells.
/// With the Allan tail carried along its own slope the u was conservative here (RMS z 0.79);
/// with the noise model fitted to the whole pooled curve it is honest (500 seeds: SF inside
/// ±2u in 96.0 %, RMS z 1.02). The intervals hold their truth at least as often as an honest
/// u would (within the binomial scatter of 500 seeds: 95.45 % ± 0.93 %), and the RMS z is not
/// above 1.1. (The test's name is from the conservative days.)
#[test]
fn with_correlated_dut_noise_in_short_dwells_the_intervals_are_conservative() {
    let correlated = Design {
        table_u: 1e-3,
        dwell_s: 4.0,
        outliers: 0.02,
        linear: false,
        ar_sigma: 0.01,
        ..LONG
    };
    let (z, line) = coverage(correlated, mc_seeds() / 2, 20_000);
    println!("AR(1) DUT, 4 s dwells, {line}");
    for (k, name) in ["SF", "bias", "asymmetry", "nonlinearity"]
        .iter()
        .enumerate()
    {
        let (c, r) = (inside_2u(&z[k]), rms_of(&z[k]));
        assert!(c > 0.93, "{name}: ±2u holds the truth in {c}");
        assert!(r > 0.5 && r < 1.1, "{name}: RMS z {r}");
    }
}

/// A linear DUT: the nonlinearity figure is then noise alone, and its mean over seeds is what
/// `nonlinearity_noise_ppm` predicts.
#[test]
fn a_linear_duts_nonlinearity_is_its_noise_floor() {
    let linear = Design {
        table_u: 1e-3,
        dwell_s: 4.0,
        outliers: 0.0,
        linear: true,
        ar_sigma: 0.0,
        ..LONG
    };
    let (mut nl, mut floor) = (Vec::new(), Vec::new());
    for seed in 0..400 {
        let r = run_design(50_000 + seed, linear);
        nl.push(r.results.nonlinearity_ppm);
        floor.push(r.results.nonlinearity_noise_ppm);
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (m, f) = (mean(&nl), mean(&floor));
    let se = std(&nl) / (nl.len() as f64).sqrt();
    println!("linear DUT: mean nonlinearity {m:.3} ± {se:.3} ppm, predicted floor {f:.3} ppm");
    assert!((m - f).abs() < 4.0 * se + 0.03 * f, "{m} vs {f} (se {se})");
    assert!(m > 0.0 && f > 0.0);
}

/// The table's real rate fluctuation, a ripple of 36 per turn (0.018 °/s RMS, as measured on
/// the virtual bench) and a slow wander (0.005 °/s RMS, 0.3 s), seen by both the DUT and the
/// reference (10 ms windows): the DUT's u is computed on its residual against the
/// reference, so the fluctuation is not counted as DUT noise. Over 300 seeds: the intervals
/// hold their truth as an honest u says (SF, bias, asymmetry within ±2u in 93 to 99 %, RMS z
/// 0.8 to 1.15), the DUT's u is that of the same DUT on a still table (within 10 %), while
/// the raw samples' Allan curve would have made it larger by the fluctuation.
#[test]
fn the_tables_ripple_is_in_neither_the_duts_u_nor_the_results_error() {
    let still = Design {
        table_u: 1e-4,
        dwell_s: 4.0,
        outliers: 0.0,
        linear: false,
        ar_sigma: 0.0,
        window_s: 0.01,
        ..LONG
    };
    let rippled = Design {
        ripple: 0.018,
        wander: 0.005,
        ..still
    };
    let seeds = (mc_seeds() / 3).max(30);
    let (z, line) = coverage(rippled, seeds, 30_000);
    println!("table ripple 0.018 °/s RMS and wander 0.005 °/s, {line}");
    for (k, name) in ["SF", "bias", "asymmetry"].iter().enumerate() {
        let (c, r) = (inside_2u(&z[k]), rms_of(&z[k]));
        assert!(
            c > 0.93 && c <= 0.99 + 1.0 / seeds as f64,
            "{name}: ±2u holds the truth in {c}"
        );
        assert!(r > 0.8 && r < 1.15, "{name}: RMS z {r}");
    }
    assert!(
        inside_2u(&z[3]) >= 0.9,
        "nonlinearity ±2u: {}",
        inside_2u(&z[3])
    );
    // the DUT's u with and without the fluctuation, and what the raw samples would say
    let (mut u_still, mut u_rippled, mut u_raw) = (0.0, 0.0, 0.0);
    let n = 40;
    for seed in 0..n {
        let a = run_design(40_000 + seed, still);
        let b = run_design(40_000 + seed, rippled);
        let moving: Vec<_> = b
            .results
            .steps
            .iter()
            .filter(|s| s.nominal_rate != 0.0)
            .collect();
        u_still += a.results.steps.iter().map(|s| s.dut_mean_u).sum::<f64>();
        u_rippled += b.results.steps.iter().map(|s| s.dut_mean_u).sum::<f64>();
        u_raw += moving.iter().map(|s| s.dut_mean_u_raw).sum::<f64>() / moving.len() as f64
            * b.results.steps.len() as f64;
    }
    let (q, q_raw) = (u_rippled / u_still, u_raw / u_still);
    println!(
        "DUT mean u with the table's fluctuation / on a still table: {q:.3} (residual), \
         {q_raw:.3} (raw samples)"
    );
    assert!(
        (q - 1.0).abs() < 0.1,
        "the residual's u: {q} times the still table's"
    );
    assert!(
        q_raw > 1.2,
        "the raw samples' u: {q_raw} times the still table's"
    );
}
