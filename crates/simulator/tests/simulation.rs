//! The simulator from the outside: each sensor's error law over long seeded runs (goodness of
//! fit, not only moments), per-run draws across seeds, the clock, closed-loop runs, the example
//! files, determinism, and refused configurations.

use std::f64::consts::{PI, TAU};
use std::path::Path;

use ratebench_core::config::{BenchConfig, ConfigError, RateUnit};
use ratebench_core::profile::Profile;
use ratebench_core::samples::SamplesReader;
use ratebench_sim::config::{SigmaHarmonic, TorqueHarmonic};
use ratebench_sim::{SimConfig, SimError, Simulator, run_profile};
use statrs::function::erf::erfc;

/// 1 % critical value of the Kolmogorov statistic `√n·D` (asymptotic).
const KS_1PCT: f64 = 1.628;

fn phi(x: f64) -> f64 {
    0.5 * erfc(-x / std::f64::consts::SQRT_2)
}

/// `√n·D_n` of `xs` against `cdf`.
fn ks(mut xs: Vec<f64>, cdf: impl Fn(f64) -> f64) -> f64 {
    xs.sort_by(f64::total_cmp);
    let n = xs.len() as f64;
    let mut d: f64 = 0.0;
    for (i, x) in xs.iter().enumerate() {
        let f = cdf(*x);
        d = d.max(f - i as f64 / n).max((i as f64 + 1.0) / n - f);
    }
    d * n.sqrt()
}

fn mean_var(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let m = xs.iter().sum::<f64>() / n;
    let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, v)
}

/// Checks mean 0 and variance `s²` of `xs` within 4.5 standard errors.
fn assert_moments(what: &str, xs: &[f64], s: f64) {
    let n = xs.len() as f64;
    let (m, v) = mean_var(xs);
    assert!(
        m.abs() < 4.5 * s / n.sqrt(),
        "{what}: mean {m} with sigma {s}"
    );
    assert!(
        (v / (s * s) - 1.0).abs() < 4.5 * (2.0 / n).sqrt(),
        "{what}: variance {v} vs {}",
        s * s
    );
}

const BENCH: &str = r#"
[bench]
radius_m = 0.15
sample_rate_hz = 1000.0
window_s = 0.1

[channels.gyro]
unit = "deg/h"
scale = 1.00003
bias = 0.2
bias_range = 0.05
sigma = 0.5

[channels.tangential]
scale = 1.0002
mount_factor = 0.998
bias = 2e-4
bias_range = 5e-5
sigma = 3e-5

[channels.centripetal]
scale = 0.9998
mount_factor = 1.001
bias = -1e-4
bias_range = 5e-5
sigma = 3e-5

[channels.encoder]
mixture = [ { weight = 0.85, sigma = 1.2e-6 }, { weight = 0.15, sigma = 2.6e-6 } ]
"#;

fn bench(text: &str) -> BenchConfig {
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    match BenchConfig::from_toml(text, "test.toml", &examples) {
        Ok(b) => b,
        Err(e) => panic!("{e}"),
    }
}

/// Fast settings for sensor statistics: the plant's accuracy does not matter there.
fn fast() -> SimConfig {
    SimConfig {
        substeps: 1,
        ..SimConfig::default()
    }
}

fn mixture_cdf(x: f64) -> f64 {
    0.85 * phi(x / 1.2e-6) + 0.15 * phi(x / 2.6e-6)
}

fn wrap_pi(x: f64) -> f64 {
    let w = x.rem_euclid(TAU);
    if w > PI { w - TAU } else { w }
}

#[test]
fn gyro_and_accelerometer_errors_follow_their_laws_around_the_drawn_bias() {
    let b = bench(BENCH);
    let mut s = Simulator::new(&b, &fast(), 11).unwrap();
    let d = s.draws();
    let u = RateUnit::DegPerHour.to_rad_per_s();
    let r_g = 0.15 / 9.80665;
    let n = 20_000;
    let (mut eg, mut et, mut ec) = (Vec::new(), Vec::new(), Vec::new());
    let mut max_eps: f64 = 0.0;
    for k in 0..n {
        let t = f64::from(k) * 1e-3;
        let row = s.step(0.5 * (TAU * 2.0 * t).sin());
        let w = row.omega_true.unwrap();
        assert_eq!(w, s.omega());
        max_eps = max_eps.max(s.epsilon().abs());
        eg.push(row.gyro.unwrap() - (1.00003 * w / u + 0.2 + d.gyro_bias));
        et.push(
            row.accel_tangential.unwrap()
                - (1.0002 * 0.998 * s.epsilon() * r_g + 2e-4 + d.tangential_bias),
        );
        ec.push(
            row.accel_centripetal.unwrap()
                - (0.9998 * 1.001 * w * w * r_g - 1e-4 + d.centripetal_bias),
        );
    }
    // The plant did move: the accelerometers saw signal, not only noise.
    assert!(max_eps > 0.5, "{max_eps}");
    for (what, e, sigma) in [
        ("gyro", &eg, 0.5),
        ("tangential", &et, 3e-5),
        ("centripetal", &ec, 3e-5),
    ] {
        assert_moments(what, e, sigma);
        let fit = ks(e.clone(), |x| phi(x / sigma));
        eprintln!("{what}: √n·D = {fit:.3} against N(0, σ²), n = {}", e.len());
        assert!(fit < KS_1PCT, "{what}: KS {fit}");
        // The statistic has power: a 20 % wrong sigma is rejected.
        let wrong = ks(e.clone(), |x| phi(x / (1.2 * sigma)));
        assert!(
            wrong > 3.0 * KS_1PCT,
            "{what}: KS against a wrong sigma {wrong}"
        );
    }
}

#[test]
fn per_run_biases_are_uniform_on_their_ranges_across_seeds() {
    let b = bench(BENCH);
    let sim = fast();
    let n = 3000;
    let (mut g, mut t, mut c) = (Vec::new(), Vec::new(), Vec::new());
    for seed in 0..n {
        let d = Simulator::new(&b, &sim, seed).unwrap().draws();
        g.push(d.gyro_bias);
        t.push(d.tangential_bias);
        c.push(d.centripetal_bias);
    }
    for (what, xs, range) in [
        ("gyro", &g, 0.05),
        ("tangential", &t, 5e-5),
        ("centripetal", &c, 5e-5),
    ] {
        assert!(xs.iter().all(|x| x.abs() <= range), "{what}");
        let cdf = |x: f64| ((x + range) / (2.0 * range)).clamp(0.0, 1.0);
        let fit = ks(xs.clone(), cdf);
        eprintln!("{what} bias: √n·D = {fit:.3} against U[-d, d], n = {n}");
        assert!(fit < KS_1PCT, "{what}: KS {fit}");
        // Not a Gaussian of the same variance (d²/3).
        let sd = range / 3f64.sqrt();
        let wrong = ks(xs.clone(), |x| phi(x / sd));
        assert!(
            wrong > 2.0 * KS_1PCT,
            "{what}: KS against a Gaussian {wrong}"
        );
    }
    // The channels' draws are independent of each other.
    let (mg, vg) = mean_var(&g);
    let (mt, vt) = mean_var(&t);
    let cov = g
        .iter()
        .zip(&t)
        .map(|(a, b)| (a - mg) * (b - mt))
        .sum::<f64>()
        / (n as f64 - 1.0);
    let rho = cov / (vg * vt).sqrt();
    assert!(rho.abs() < 4.0 / (n as f64).sqrt(), "correlation {rho}");
}

#[test]
fn encoder_error_follows_the_mixture_not_a_gaussian_of_the_same_variance() {
    let b = bench(BENCH);
    let mut s = Simulator::new(&b, &fast(), 5).unwrap();
    let mut e = Vec::new();
    for _ in 0..40_000 {
        let row = s.step(0.3);
        let a = row.encoder.unwrap();
        assert!((0.0..TAU).contains(&a), "{a}");
        e.push(wrap_pi(a - s.theta()));
    }
    assert!(s.theta() > TAU, "the table turned: {}", s.theta());
    let total = (0.85 * 1.2e-6f64.powi(2) + 0.15 * 2.6e-6f64.powi(2)).sqrt();
    assert_moments("encoder", &e, total);
    let fit = ks(e.clone(), mixture_cdf);
    let gauss = ks(e, |x| phi(x / total));
    eprintln!("encoder: √n·D = {fit:.3} against the mixture, {gauss:.3} against N(0, σ_total²)");
    assert!(fit < KS_1PCT, "KS {fit}");
    assert!(gauss > 2.0 * KS_1PCT, "KS against a Gaussian {gauss}");
}

#[test]
fn encoder_sigma_follows_the_angle() {
    let b = bench(BENCH);
    let mut sim = fast();
    sim.encoder.sigma_harmonics = vec![SigmaHarmonic {
        amplitude: 0.3,
        harmonic: 4,
        phase_rad: 0.5,
    }];
    let mut s = Simulator::new(&b, &sim, 6).unwrap();
    let total2 = 0.85 * 1.2e-6f64.powi(2) + 0.15 * 2.6e-6f64.powi(2);
    let mut scaled = Vec::new();
    // (Σe², Σf², count) where the sigma factor is above and below 1.
    let mut bins = [(0.0, 0.0, 0.0); 2];
    for _ in 0..30_000 {
        let row = s.step(0.5);
        let theta = s.theta();
        let e = wrap_pi(row.encoder.unwrap() - theta);
        let f = 1.0 + 0.3 * (4.0 * theta + 0.5).cos();
        scaled.push(e / f);
        let bin = &mut bins[usize::from(f < 1.0)];
        bin.0 += e * e;
        bin.1 += f * f;
        bin.2 += 1.0;
    }
    assert!(s.theta() > 10.0 * TAU, "{}", s.theta());
    let fit = ks(scaled, mixture_cdf);
    eprintln!("encoder / f(α): √n·D = {fit:.3} against the mixture");
    assert!(fit < KS_1PCT, "scaled by f(α): KS {fit}");
    // Where f > 1 the error is wider than where f < 1, each by its mean f².
    let var = |b: (f64, f64, f64)| b.0 / b.2;
    for b in bins {
        let expected = total2 * b.1 / b.2;
        assert!(
            (var(b) / expected - 1.0).abs() < 0.06,
            "{} vs {expected}",
            var(b)
        );
    }
    assert!(var(bins[0]) > 2.0 * var(bins[1]), "{bins:?}");
}

#[test]
fn encoder_applies_the_systematic_table_and_quantises_to_counts() {
    let text = BENCH.replace(
        "mixture = [ { weight = 0.85, sigma = 1.2e-6 }, { weight = 0.15, sigma = 2.6e-6 } ]",
        "sigma = 1e-12\ncounts_per_turn = 16777216\nsystematic_table = \"encoder_sys.csv\"",
    );
    let b = bench(&text);
    let table = b.encoder_systematic.clone().unwrap();
    let cpt = 16_777_216f64;
    let lsb = TAU / cpt;
    let mut s = Simulator::new(&b, &fast(), 2).unwrap();
    let mut max_sys: f64 = 0.0;
    for _ in 0..5000 {
        let row = s.step(2.0);
        let a = row.encoder.unwrap();
        let counts = a / lsb;
        assert!(
            (counts - counts.round()).abs() < 1e-6,
            "{a} is not on the count grid"
        );
        let theta = s.theta();
        let sys = table.error_at(theta);
        max_sys = max_sys.max(sys.abs());
        let residual = wrap_pi(a - theta - sys);
        assert!(
            residual.abs() <= 0.5 * lsb + 1e-11,
            "{residual} vs LSB {lsb}"
        );
        let count = s.encoder_count().unwrap();
        assert_eq!(count.rem_euclid(cpt as i64) as f64, counts.round());
        assert!((count as f64 * lsb - theta - sys).abs() <= 0.5 * lsb + 1e-9);
    }
    // The table's error (several ″) dwarfs the LSB, so the check above saw it applied.
    assert!(max_sys > 20.0 * lsb, "{max_sys}");
    assert!(s.theta() > 4.0 * TAU);
}

#[test]
fn gyro_random_walk_and_quantisation() {
    let b = bench(BENCH);
    let mut sim = fast();
    sim.gyro.bias_random_walk = 0.01;
    let mut s = Simulator::new(&b, &sim, 9).unwrap();
    let q = 0.01 * s.true_period().sqrt();
    let mut steps = Vec::new();
    let mut last = 0.0;
    for _ in 0..20_000 {
        s.step(0.0);
        steps.push(s.gyro_walk() - last);
        last = s.gyro_walk();
    }
    assert_moments("walk increments", &steps, q);
    let fit = ks(steps, |x| phi(x / q));
    assert!(fit < KS_1PCT, "KS {fit}");

    // Quantisation: every output on the LSB grid; error variance σ² + LSB²/12.
    let mut sim = fast();
    sim.gyro.quantisation = 0.4;
    let mut s = Simulator::new(&b, &sim, 10).unwrap();
    let d = s.draws();
    let mut e = Vec::new();
    for _ in 0..20_000 {
        let row = s.step(0.0);
        let y = row.gyro.unwrap();
        assert!((y / 0.4 - (y / 0.4).round()).abs() < 1e-9, "{y}");
        e.push(y - (0.2 + d.gyro_bias));
    }
    assert_moments("quantised gyro", &e, (0.25f64 + 0.16 / 12.0).sqrt());
}

#[test]
fn the_clock_runs_at_the_oscillator_scale() {
    let text = BENCH.replace("window_s = 0.1", "window_s = 0.1\noscillator_scale = 1.001");
    let b = bench(&text);
    let mut sim = SimConfig::default();
    sim.plant.inertia_kg_m2 = 0.5;
    let mut s = Simulator::new(&b, &sim, 1).unwrap();
    let mut row = None;
    for _ in 0..2000 {
        row = Some(s.step(1.0));
    }
    let row = row.unwrap();
    assert_eq!(row.t, 2.0);
    assert_eq!(s.device_time(), 2.0);
    assert_eq!(s.sample_index(), 2000);
    let t_true = 2.0 / 1.001;
    assert!((s.true_time() - t_true).abs() < 1e-12);
    // ω = τ/J·t in TRUE time.
    assert!((s.omega() - 2.0 * t_true).abs() < 1e-9 * t_true);
    assert!((s.theta() - t_true * t_true).abs() < 1e-9 * t_true * t_true);
}

#[test]
fn stiction_holds_the_table_under_a_small_command() {
    let b = bench(BENCH);
    let mut sim = SimConfig::default();
    sim.plant.coulomb_nm = 0.04;
    sim.plant.stiction_nm = 0.06;
    sim.plant.ripple = vec![TorqueHarmonic {
        amplitude_nm: 0.005,
        harmonic: 32,
        phase_rad: 0.7,
    }];
    let mut s = Simulator::new(&b, &sim, 3).unwrap();
    for _ in 0..1000 {
        let row = s.step(0.05);
        assert_eq!(row.omega_true, Some(0.0));
        assert!(s.is_stuck());
        assert_eq!(s.epsilon(), 0.0);
    }
    // 0.05 N·m plus the cogging at θ = 0 (0.005·sin 0.7 = 0.0032) stays below 0.06 N·m; 0.07
    // breaks away.
    for _ in 0..100 {
        s.step(0.07);
    }
    assert!(!s.is_stuck() && s.omega() > 0.0);
}

#[test]
fn closed_loop_run_tracks_a_constant_rate_and_writes_the_columns() {
    let b = bench(BENCH);
    let mut sim = SimConfig::default();
    sim.plant.viscous_nm_s_per_rad = 0.02;
    sim.plant.coulomb_nm = 0.04;
    sim.plant.stiction_nm = 0.06;
    sim.motor.bandwidth_hz = Some(300.0);
    let mut out = Vec::new();
    let summary =
        run_profile(&b, &sim, Profile::constant(0.5), 3.0, 4, &mut out, "buffer").unwrap();
    assert_eq!(summary.samples, 3000);
    let reader = SamplesReader::new(out.as_slice(), "buffer").unwrap();
    let names: Vec<&str> = reader.columns().iter().map(|c| c.name()).collect();
    assert_eq!(
        names,
        [
            "t",
            "gyro",
            "accel_tangential",
            "accel_centripetal",
            "encoder",
            "omega_true"
        ]
    );
    let rows: Vec<_> = reader.collect::<Result<_, _>>().unwrap();
    assert_eq!(rows.len(), 3000);
    assert_eq!(rows[0].t, 0.001);
    for r in rows.iter().filter(|r| r.t > 1.0) {
        let w = r.omega_true.unwrap();
        assert!((w - 0.5).abs() < 1e-3, "t = {}: ω = {w}", r.t);
    }
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let b = BenchConfig::load(&examples.join("bench.toml")).unwrap();
    let sim = SimConfig::from_section(&b.file, b.simulation.as_ref()).unwrap();
    let profile = Profile::load(&examples.join("profile.toml")).unwrap();
    let run = |seed| {
        let mut out = Vec::new();
        run_profile(&b, &sim, profile.clone(), 1.5, seed, &mut out, "buffer").unwrap();
        out
    };
    let (a, again, other) = (run(7), run(7), run(8));
    assert!(a.len() > 1500 * 50, "{}", a.len());
    assert_eq!(a, again);
    assert_ne!(a, other);
}

#[test]
fn the_example_bench_follows_the_example_profile() {
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let b = BenchConfig::load(&examples.join("bench.toml")).unwrap();
    let sim = SimConfig::from_section(&b.file, b.simulation.as_ref()).unwrap();
    assert_eq!(sim.plant.inertia_kg_m2, 0.5);
    assert!(b.encoder_systematic.is_some());
    let profile = Profile::load(&examples.join("profile.toml")).unwrap();
    let mut out = Vec::new();
    // The first 12 s: the ramp to 10 °/s and its hold.
    let summary = run_profile(&b, &sim, profile, 12.0, 7, &mut out, "buffer").unwrap();
    assert_eq!(summary.saturated, 0);
    let rows: Vec<_> = SamplesReader::new(out.as_slice(), "buffer")
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap();
    let target = 10f64.to_radians();
    let late: Vec<f64> = rows
        .iter()
        .filter(|r| r.t > 6.0)
        .map(|r| r.omega_true.unwrap())
        .collect();
    let (m, v) = mean_var(&late);
    assert!((m - target).abs() < 1e-5 * target, "{m}");
    assert!(v.sqrt() < 1e-4 * target, "{}", v.sqrt());
}

fn invalid_key(e: SimError) -> String {
    match e {
        SimError::Config(ConfigError::Invalid { key, .. }) => key,
        SimError::Config(ConfigError::Missing { key, .. }) => key,
        other => panic!("expected an invalid value, got {other:?}"),
    }
}

#[test]
fn refused_configurations_name_their_key() {
    let b = bench(&BENCH.replace("sigma = 0.5", "sigma = \"estimate\""));
    let e = Simulator::new(&b, &fast(), 1).unwrap_err();
    assert!(e.to_string().contains("\"estimate\""), "{e}");
    assert_eq!(invalid_key(e), "channels.gyro.sigma");

    let b = bench(&BENCH.replace(
        "mixture = [ { weight = 0.85, sigma = 1.2e-6 }, { weight = 0.15, sigma = 2.6e-6 } ]",
        "sigma = \"estimate\"",
    ));
    assert_eq!(
        invalid_key(Simulator::new(&b, &fast(), 1).unwrap_err()),
        "channels.encoder.sigma"
    );

    let b = bench(&format!(
        "{BENCH}\n[simulation.motor]\ntorque_limit_nm = -1\n"
    ));
    let e = Simulator::from_bench(&b, 1).unwrap_err();
    assert_eq!(
        e.to_string(),
        "test.toml: `simulation.motor.torque_limit_nm` = -1 is not allowed: expected a finite number > 0"
    );
    assert_eq!(invalid_key(e), "simulation.motor.torque_limit_nm");

    let mut sim = fast();
    sim.plant.inertia_kg_m2 = f64::NAN;
    assert_eq!(
        invalid_key(Simulator::new(&bench(BENCH), &sim, 1).unwrap_err()),
        "simulation.plant.inertia_kg_m2"
    );

    let b = bench(&format!("{BENCH}\n[simulation.plant]\ninertia = 0.5\n"));
    match Simulator::from_bench(&b, 1) {
        Err(SimError::Config(ConfigError::Parse { message, .. })) => {
            assert!(message.contains("inertia"), "{message}")
        }
        other => panic!("{other:?}"),
    }

    let e = run_profile(
        &bench(BENCH),
        &fast(),
        Profile::hold(),
        -1.0,
        1,
        Vec::new(),
        "buffer",
    )
    .unwrap_err();
    assert_eq!(invalid_key(e), "duration");
}

#[test]
fn the_truth_converges_far_below_the_sensors_noise() {
    // The example bench and profile (ramp to 10 °/s, then down to 0.01 °/s under stiction and
    // cogging), with the default 10 sub-steps and with 40: the truth must agree far below the
    // sensors' noise (gyro 0.5 °/h = 2.4e-6 rad/s, encoder 1.5e-6 rad).
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let b = BenchConfig::load(&examples.join("bench.toml")).unwrap();
    let sim = SimConfig::from_section(&b.file, b.simulation.as_ref()).unwrap();
    let profile = Profile::load(&examples.join("profile.toml")).unwrap();
    let run = |substeps: u32| {
        let sim = SimConfig {
            substeps,
            ..sim.clone()
        };
        let mut s = Simulator::new(&b, &sim, 3).unwrap();
        let mut runner =
            ratebench_core::profile::ProfileRunner::new(profile.clone(), 0.0, 0.0, 0.0);
        let mut ctl = ratebench_sim::RateController::new(
            sim.controller.clone(),
            sim.plant.inertia_kg_m2,
            sim.motor.torque_limit_nm,
            0.0,
        );
        let mut out = Vec::new();
        for k in 0..16_000 {
            let sp = runner.setpoint(f64::from(k) / 1000.0);
            let cmd = ctl.command(&sp, s.true_period(), s.theta(), s.omega());
            s.step(cmd);
            out.push((s.theta(), s.omega()));
        }
        out
    };
    let (coarse, fine) = (run(10), run(40));
    let (mut d_theta, mut d_omega): (f64, f64) = (0.0, 0.0);
    for ((t1, w1), (t2, w2)) in coarse.iter().zip(&fine) {
        d_theta = d_theta.max((t1 - t2).abs());
        d_omega = d_omega.max((w1 - w2).abs());
    }
    eprintln!("max |Δθ| = {d_theta:e} rad, max |Δω| = {d_omega:e} rad/s");
    assert!(d_theta < 1e-9, "{d_theta}");
    assert!(d_omega < 1e-9, "{d_omega}");
}

/// CDF of the erf law (bias uniform on [-d, d] plus N(0, σ²)):
/// `F(e) = σ/(2d)·[G((e+d)/σ) − G((e−d)/σ)]`, `G(x) = x·Φ(x) + φ(x)`.
fn erf_law_cdf(e: f64, d: f64, sigma: f64) -> f64 {
    let g = |x: f64| x * phi(x) + (-0.5 * x * x).exp() / (2.0 * PI).sqrt();
    sigma / (2.0 * d) * (g((e + d) / sigma) - g((e - d) / sigma))
}

#[test]
fn across_runs_the_gyro_error_follows_the_erf_law() {
    // One sample from each of many runs: bias and noise together are the paper's eq. 3 law.
    // d/σ = 5, where the law is far from a Gaussian of the same variance.
    let b = bench(&BENCH.replace("bias_range = 0.05", "bias_range = 2.5"));
    let sim = fast();
    let u = RateUnit::DegPerHour.to_rad_per_s();
    let n = 6000;
    let mut e = Vec::new();
    for seed in 0..n {
        let mut s = Simulator::new(&b, &sim, 1000 + seed).unwrap();
        let row = s.step(0.2);
        e.push(row.gyro.unwrap() - (1.00003 * row.omega_true.unwrap() / u + 0.2));
    }
    let fit = ks(e.clone(), |x| erf_law_cdf(x, 2.5, 0.5));
    let sd = (0.25f64 + 2.5 * 2.5 / 3.0).sqrt();
    let gauss = ks(e, |x| phi(x / sd));
    eprintln!(
        "gyro across runs: √n·D = {fit:.3} against the erf law, {gauss:.3} against N(0, σ² + d²/3)"
    );
    assert!(fit < KS_1PCT, "KS {fit}");
    assert!(gauss > KS_1PCT, "KS against a Gaussian {gauss}");
}

/// A sensor bank (what a virtual device samples at its own instants) follows the simulator's
/// laws at any true state given to it: the run's biases, each sigma (times the scale asked),
/// a new draw at every call (two calls at the same state differ), streams of its own (the
/// simulator's draws are the same with or without a bank), and the same draws for the same
/// seed and stream.
#[test]
fn a_sensor_bank_samples_the_laws_at_the_state_given_with_draws_of_its_own() {
    let b = bench(BENCH);
    let u = RateUnit::DegPerHour.to_rad_per_s();
    let r_g = 0.15 / 9.80665;
    let mut plain = Simulator::new(&b, &fast(), 21).unwrap();
    let mut with_bank = Simulator::new(&b, &fast(), 21).unwrap();
    let d = with_bank.draws();
    let mut bank = with_bank.sensors(3);
    let mut again = with_bank.sensors(3);
    let mut other = with_bank.sensors(4);
    let n = 20_000;
    let (mut eg, mut et, mut ec, mut ee) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut repeats = 0;
    for k in 0..n {
        // Any state, not the simulator's: the bank is sampled where the caller says.
        let w = 0.3 * (f64::from(k) * 1e-3).sin();
        let eps = 2.0 * (f64::from(k) * 7e-3).cos();
        let theta = 5.0 + f64::from(k) * 1e-4;
        let g = bank.gyro(w, 1e-3, 0.5).unwrap();
        eg.push(g - (1.00003 * w / u + 0.2 + d.gyro_bias));
        repeats += usize::from(g == bank.gyro(w, 1e-3, 0.5).unwrap());
        let t = bank.tangential(eps, 1.0).unwrap();
        et.push(t - (1.0002 * 0.998 * eps * r_g + 2e-4 + d.tangential_bias));
        let c = bank.centripetal(w, 1.0).unwrap();
        ec.push(c - (0.9998 * 1.001 * w * w * r_g - 1e-4 + d.centripetal_bias));
        ee.push(bank.encoder_unwrapped(theta).unwrap() - theta);
        assert_eq!(again.gyro(w, 1e-3, 0.5), Some(g), "same seed and stream");
        again.gyro(w, 1e-3, 0.5);
        assert_ne!(other.gyro(w, 1e-3, 0.5), Some(g), "another stream");
        assert_eq!(plain.step(0.1), with_bank.step(0.1), "step {k}");
    }
    assert!(repeats < 5, "{repeats} repeated gyro readings");
    for (what, e, sigma) in [
        ("gyro", &eg, 0.25),
        ("tangential", &et, 3e-5),
        ("centripetal", &ec, 3e-5),
    ] {
        assert_moments(what, e, sigma);
        let fit = ks(e.clone(), |x| phi(x / sigma));
        assert!(fit < KS_1PCT, "{what}: KS {fit}");
    }
    // The encoder (no counts in this bench): the mixture around the true angle, unwrapped.
    let fit = ks(ee.clone(), mixture_cdf);
    assert!(fit < KS_1PCT, "encoder: KS {fit}");
}

/// With counts per turn, the bank's encoder reading is a whole number of counts, unwrapped over
/// turns (a multi-turn count), within a count and the noise of the angle.
#[test]
fn a_sensor_banks_encoder_counts_whole_counts_over_turns() {
    let text = BENCH.replace(
        "[channels.encoder]\n",
        "[channels.encoder]\ncounts_per_turn = 65536\n",
    );
    let s = Simulator::new(&bench(&text), &fast(), 5).unwrap();
    let mut bank = s.sensors(0);
    let lsb = TAU / 65536.0;
    for theta in [-20.0, -0.1, 0.0, 3.0, 7.0, 100.0] {
        let r = bank.encoder_unwrapped(theta).unwrap();
        let counts = r / lsb;
        assert!((counts - counts.round()).abs() < 1e-6, "{theta}: {counts}");
        assert!((r - theta).abs() < lsb + 2e-5, "{theta}: {r}");
    }
}
