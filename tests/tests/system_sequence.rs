//! `ratebench sequence run --virtual`: a rate-test sequence run by the service on the virtual
//! bench, with the virtual DUT (`ratebench_devices::VirtualDut`) in place of the sequence's DUT
//! link, and analysed at the end. The DUT's true parameters are known here, so the results can
//! be judged against them:
//!
//! - the fitted scale factor against the DUT's true one, within its stated u (|z| < 4);
//! - the bias against the bias the same York fit gives on the noise-free model at the measured
//!   input rates (an asymmetric DUT's best line has a bias shifted by `SF·a/2·mean|ω|`), within
//!   its u;
//! - the asymmetry against the configured one, within its u, with its sign;
//! - the records: every step's dwell inside the run, the DUT's lines at its rate, the table's
//!   windows on the same time base.
//!
//! `RATEBENCH_BIN=target/release/ratebench RATEBENCH_SEQUENCE_SEEDS=20 cargo test -p
//! ratebench-system-tests --test system_sequence repeated -- --ignored --nocapture` runs the
//! issue's honesty test (its DUT: +500 ppm, 100 ppm FS nonlinearity, 50 ppm asymmetry) on a
//! reduced sequence, about 30 s a seed, and prints the coverage and the RMS z of each figure.

use std::path::{Path, PathBuf};
use std::process::Output;

use ratebench_devices::DutConfig;
use ratebench_devices::dut::DutNoise;
use ratebench_sequence::FitPoint;
use ratebench_sequence::WindowRate;
use ratebench_sequence::analysis::{
    asymmetry_fit, fit_summary, reference_gaps, reference_residuals, steady_windows, york_fit,
};
use ratebench_system_tests::sequence::{f, json, run_virtual_sequence};
use ratebench_system_tests::{exclusive, ratebench_binary, write_bench_files};

/// A sequence's file: steps at `rates` (°/s, in order), each held `dwell_s`, reached at
/// `accel` °/s² and settled `settle_s`; the DUT `name` (nominal SF 1, full scale 100 °/s) read
/// as `t,rate` lines.
fn sequence_toml(name: &str, accel: f64, settle_s: f64, rates: &[f64], dwell_s: f64) -> String {
    let mut text = format!(
        "\nunit = \"deg/s\"\naccel = {accel:?}\nsettle_s = {settle_s:?}\n\n[dut]\n\
         name = \"{name}\"\nscale_factor = 1.0\nfull_scale = 100.0\noutput_unit = \"deg/s\"\n\
         link = {{ kind = \"ascii\", path = \"/dev/null\", columns = \"t,rate\" }}\n\n"
    );
    for r in rates {
        text.push_str(&format!("[[step]]\nrate = {r:?}\ndwell_s = {dwell_s:?}\n"));
    }
    text
}

/// Six steps, both signs, 4 s dwells: about 41 s on the table. No step at rest: at rest, on a
/// loaded machine, the service has latched "uncertainty" quick stops (a window with no gyro
/// sample and one encoder sample leaves the centripetal channel, whose u at rest is huge).
fn sequence() -> String {
    let rates = [20.0, -20.0, 50.0, -50.0, 90.0, -90.0];
    sequence_toml("virtual-dut", 60.0, 1.0, &rates, 4.0)
}

/// A DUT 500 ppm off its nominal SF, with 2000 ppm asymmetry (large enough to be seen in 4 s
/// dwells), a bias, white noise and a bias instability with a correlation time inside a dwell.
fn dut(seed: u64) -> String {
    format!(
        "scale_factor = 1.0005\nasymmetry = 2e-3\nbias = 0.02\nwhite_noise = 0.02\n\
         bias_instability = 0.001\nbias_correlation_s = 0.5\nrate_hz = 100.0\nseed = {seed}\n"
    )
}

/// One run's judged figures.
#[derive(Debug)]
struct Judged {
    sf_z: f64,
    bias_z: f64,
    asym_z: f64,
}

/// The table without its gyro: the virtual bench's IMU and the bench's gyro channel removed, so
/// the fused rate comes from the encoder and the accelerometers.
fn remove_gyro(dir: &Path, profile: &Path) {
    let edit = |p: &Path, f: &dyn Fn(&mut toml::Table)| {
        let mut t: toml::Table = std::fs::read_to_string(p).unwrap().parse().unwrap();
        f(&mut t);
        std::fs::write(p, toml::to_string(&t).unwrap()).unwrap();
    };
    edit(profile, &|t| {
        t.remove("imu");
    });
    edit(&dir.join("bench.toml"), &|t| {
        for section in ["channels", "simulation"] {
            if let Some(s) = t.get_mut(section).and_then(|v| v.as_table_mut()) {
                s.remove("gyro");
            }
        }
    });
}

async fn run_sequence(dir: &Path, seed: u64, coarse: bool, sequence: &str) -> (Output, PathBuf) {
    run_sequence_with(dir, seed, coarse, sequence, &dut(seed)).await
}

async fn run_sequence_with(
    dir: &Path,
    seed: u64,
    coarse: bool,
    sequence: &str,
    dut_toml: &str,
) -> (Output, PathBuf) {
    let profile = write_bench_files(dir, seed).expect("bench files");
    if coarse {
        remove_gyro(dir, &profile);
    }
    std::fs::write(dir.join("seq.toml"), sequence).unwrap();
    std::fs::write(dir.join("dut.toml"), dut_toml).unwrap();
    run_virtual_sequence(dir, &profile).await
}

/// The `run.json` and `results.json` of the run in `out`, checked complete with its six
/// steps recorded and analysed.
fn complete_run(out: &Path) -> (serde_json::Value, serde_json::Value) {
    let run = json(&out.join("run.json"));
    assert_eq!(run["complete"], true, "{run}");
    assert_eq!(run["steps_recorded"], 6, "{run}");
    let r = json(&out.join("results.json"));
    assert_eq!(r["steps"].as_array().map(Vec::len), Some(6), "{r}");
    (run, r)
}

/// The noise-free DUT `truth` at each step's measured input rate, with the stated u: the
/// points the fits would be given without the DUT's noise.
fn noise_free_points(steps: &[serde_json::Value], truth: &DutConfig) -> Vec<FitPoint> {
    steps
        .iter()
        .map(|s| FitPoint {
            x: f(s, "input_rate"),
            ux: f(s, "input_rate_u"),
            y: truth.output(f(s, "input_rate")),
            uy: f(s, "dut_mean_u"),
        })
        .collect()
}

/// Checks the records and judges the results against the DUT's truth.
fn judge(out: &Path, seed: u64) -> Judged {
    let (_, r) = complete_run(out);
    let truth = DutConfig::from_toml(&dut(seed), "dut.toml").unwrap();
    let steps = r["steps"].as_array().unwrap();
    for s in steps {
        // 4 s of DUT lines at 100 Hz (a starved DUT thread skips lines rather than bursting),
        // and the table's windows through the whole dwell.
        let n = s["dut_samples"].as_u64().unwrap();
        assert!((300..=401).contains(&n), "DUT samples in a dwell: {s}");
        // Every 10 ms window of the dwell (400 bar the ones across its ends, and those the
        // estimator skips when the machine starves it), not one in five (80).
        let w = s["windows"].as_u64().unwrap();
        assert!(w >= 300, "table windows in a 4 s dwell: {s}");
        assert!(f(s, "reference_coverage") > 0.75, "{s}");
        // The table's mean over the dwell is the nominal rate (the loop follows the profile).
        let (x, nominal) = (f(s, "input_rate"), f(s, "nominal_rate"));
        assert!(
            (x - nominal).abs() < 0.05,
            "input rate {x} against {nominal}"
        );
    }
    // The noise-free DUT at the measured input rates, with the stated u: the line and the
    // asymmetry the fit would give without noise.
    let points = noise_free_points(steps, &truth);
    let ideal = york_fit(&points).unwrap();
    let ideal_asym = asymmetry_fit(&points).unwrap();
    let (sf, sf_u) = (f(&r, "scale_factor"), f(&r, "scale_factor_u"));
    let (bias, bias_u) = (f(&r, "bias"), f(&r, "bias_u"));
    let (asym, asym_u) = (f(&r, "asymmetry_ppm"), f(&r, "asymmetry_u_ppm"));
    // With steps symmetric in sign and equal weights, the asymmetry does not move the SF.
    if (ideal.slope - truth.scale_factor).abs() > 0.2 * sf_u {
        println!(
            "seed {seed}: noise-free SF {} against the true {}; steps (x, u_x, y, u_y): {:?}",
            ideal.slope,
            truth.scale_factor,
            points
                .iter()
                .map(|p| (p.x, p.ux, p.y, p.uy))
                .collect::<Vec<_>>()
        );
    }
    let judged = Judged {
        sf_z: (sf - truth.scale_factor) / sf_u,
        bias_z: (bias - ideal.intercept) / bias_u,
        asym_z: (asym - ideal_asym.asymmetry_ppm) / asym_u,
    };
    println!(
        "seed {seed}: SF {sf:.7} ± {sf_u:.2e} (true {}), bias {bias:.5} ± {bias_u:.1e} \
         (noise-free fit {:.5}), asymmetry {asym:.0} ± {asym_u:.0} ppm (true {:.0}, \
         noise-free fit {:.0}); table's share: u_SF {sf_u:.3e} vs {:.3e} with the table \
         exact; {judged:?}",
        truth.scale_factor,
        ideal.intercept,
        truth.asymmetry * 1e6,
        ideal_asym.asymmetry_ppm,
        f(&r, "scale_factor_u_without_table"),
    );
    judged
}

fn show(output: &Output) -> String {
    format!(
        "status {}\nstderr (tail):\n{}",
        output.status,
        String::from_utf8_lossy(&output.stderr)
            .lines()
            .rev()
            .take(30)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .collect::<Vec<_>>()
            .join("\n")
    )
}

/// One short sequence on the virtual bench: SF and bias within their u of the truth, the
/// asymmetry recovered with its sign, every record in place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_sequence_recovers_the_virtual_duts_scale_factor_bias_and_asymmetry() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().unwrap();
    let (output, out) = run_sequence(dir.path(), 3, false, &sequence()).await;
    assert!(output.status.success(), "{}", show(&output));
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("step 6 of 6"),
        "progress on stderr: {stderr}"
    );
    for f in [
        "sequence.toml",
        "steps.csv",
        "dut.csv",
        "reference.csv",
        "results.json",
        "report.md",
        "output_vs_rate.png",
        "residuals_ppm.png",
        "dut_allan.png",
    ] {
        assert!(out.join(f).is_file(), "no {f}");
    }
    let j = judge(&out, 3);
    assert!(j.sf_z.abs() < 4.0, "{j:?}");
    assert!(j.bias_z.abs() < 4.0, "{j:?}");
    assert!(j.asym_z.abs() < 4.0, "{j:?}");
    let r = json(&out.join("results.json"));
    assert!(f(&r, "asymmetry_ppm") > 0.0, "the asymmetry's sign: {r}");
}

/// The rates of [`honesty_sequence`]'s steps, °/s, in order.
const HONESTY_RATES: [f64; 6] = [90.0, 50.0, 20.0, -20.0, -50.0, -90.0];

/// The issue's honesty test, reduced: six steps of 1.5 s (±20, ±50, ±90 °/s, ordered to keep
/// the ramps short, 200 °/s² (the service's limit is 286), 0.5 s settle), about 14 s of
/// profile.
fn honesty_sequence() -> String {
    sequence_toml("honesty-dut", 200.0, 0.5, &HONESTY_RATES, 1.5)
}

/// One seed of the issue's DUT through [`honesty_sequence`], its records kept
/// (`keep_records`, as `seed-<seed>`) and judged; `Err` with the run's output when the service
/// did not finish it.
async fn honesty_run(seed: u64) -> Result<Honesty, String> {
    let dir = tempfile::tempdir().unwrap();
    let dut_toml = issue_dut::toml(&HONESTY_RATES, seed);
    let (output, out) =
        run_sequence_with(dir.path(), seed, false, &honesty_sequence(), &dut_toml).await;
    keep_records(&out, &format!("seed-{seed}"));
    if output.status.success() {
        Ok(judge_honesty(&out, seed, &dut_toml))
    } else {
        Err(show(&output))
    }
}

/// The issue's DUT: its best line over the steps has SF = 1 + 500 ppm; it has 100 ppm of
/// full-scale output of nonlinearity (the largest residual of that line over the steps) from
/// a quadratic and a cubic term, and 50 ppm asymmetry (the joint fit's `(SF₊ − SF₋)/SF`).
mod issue_dut {
    /// SF of the best line, asymmetry, nonlinearity (ppm of full-scale output), full scale °/s.
    pub const SF: f64 = 1.0005;
    pub const ASYMMETRY: f64 = 50e-6;
    pub const NL_PPM: f64 = 100.0;
    pub const FS: f64 = 100.0;
    pub const BIAS: f64 = 0.02;

    /// The virtual DUT's parameters for steps at `rates` (°/s, symmetric in sign). The
    /// nonlinearity is `k·(0.6·q2(u) + q3(u))`, `u = ω/FS`, with `q2 = u² − a2·|u| − b2`
    /// orthogonal to {1, |u|} and `q3 = u³ − a3·u` orthogonal to u over the steps, so it moves
    /// neither the line nor the asymmetry; the DUT's own SF, asymmetry and bias take back the
    /// parts of u² and u³ along them.
    pub fn toml(rates: &[f64], seed: u64) -> String {
        let us: Vec<f64> = rates.iter().map(|r| r / FS).collect();
        let n = us.len() as f64;
        let a3 = us.iter().map(|u| u.powi(4)).sum::<f64>() / us.iter().map(|u| u * u).sum::<f64>();
        let sa: f64 = us.iter().map(|u| u.abs()).sum();
        let sa2: f64 = us.iter().map(|u| u * u).sum();
        let sa3: f64 = us.iter().map(|u| u.abs().powi(3)).sum();
        let a2 = (n * sa3 - sa * sa2) / (n * sa2 - sa * sa);
        let b2 = (sa2 - a2 * sa) / n;
        let shape = |u: f64| 0.6 * (u * u - a2 * u.abs() - b2) + (u.powi(3) - a3 * u);
        let peak = us.iter().map(|&u| shape(u).abs()).fold(0.0, f64::max);
        let k = NL_PPM * 1e-6 * SF * FS / peak;
        // y = BIAS + SF·ω + d·|ω| + k·shape(ω/FS), d = SF·ASYMMETRY/2, as the DUT's terms:
        let quadratic = 0.6 * k / (FS * FS);
        let cubic = k / FS.powi(3);
        let sf = SF - k * a3 / FS;
        let d = SF * ASYMMETRY / 2.0 - 0.6 * k * a2 / FS;
        let asymmetry = 2.0 * d / sf;
        let bias = BIAS - 0.6 * k * b2;
        // A quiet DUT (0.005 °/s per sample at 100 Hz, 5e-4 °/s/√Hz) with a bias instability
        // whose correlation time is well inside a dwell's Allan curve.
        format!(
            "scale_factor = {sf:e}\nasymmetry = {asymmetry:e}\nquadratic = {quadratic:e}\n\
             cubic = {cubic:e}\nbias = {bias:e}\nwhite_noise = 0.005\nbias_instability = 0.0005\n\
             bias_correlation_s = 0.05\nrate_hz = 100.0\nseed = {seed}\n"
        )
    }
}

/// One seed of the honesty test, judged against the issue's DUT.
#[derive(Debug)]
struct Honesty {
    seed: u64,
    /// (SF − 1.0005)/u_SF.
    sf_z: f64,
    /// Bias, asymmetry and nonlinearity against the same fits of the noise-free DUT at the
    /// measured input rates with the stated u (the estimand), in their u.
    bias_z: f64,
    asym_z: f64,
    nl_z: f64,
    asym_ppm: f64,
    asym_u_ppm: f64,
    nl_ppm: f64,
    nl_u_ppm: f64,
    nl_noise_ppm: f64,
    /// The estimand against the injected values (SF in its u, ppm for the others).
    estimand_sf_z: f64,
    estimand_asym_ppm: f64,
    estimand_nl_ppm: f64,
    /// The steps the analysis flagged as short of the table's windows (coverage below 95 %:
    /// windows without a fused rate, or dropped before they were read; see the test's doc).
    starved: Vec<u64>,
    /// Per step, in order: the DUT mean less the noise-free DUT at the measured input rate, in
    /// the combined u of the two (`√(u_y² + SF²·u_x²)`): what a reader needs to find which
    /// step, if any, carries an error that neither u holds.
    step_z: Vec<f64>,
    /// `step_z` split ([`split_dwell_errors`]): the DUT's own noise (its draws, rebuilt from
    /// its seed, averaged over the dwell's lines) and the rest (what the table, the time bases
    /// and the dwell cut add), both in the same combined u.
    noise_z: Vec<f64>,
    system_z: Vec<f64>,
    /// The SF's z had the DUT's mean at each step been the noise-free DUT at the measured rate
    /// plus its own noise only (the same fit, the stated u): what the seed's noise realisation
    /// alone gives.
    noise_sf_z: f64,
    /// The bias's z likewise (against the noise-free DUT's fit at the measured rates).
    noise_bias_z: f64,
}

/// The error of each dwell's DUT mean against the noise-free DUT at the measured input rate,
/// split into the DUT's own noise and the rest, in output units: `(noise, rest)` per step.
///
/// The virtual DUT's line `k` carries the `k`-th draw of its noise ([`DutNoise`]). The lines
/// in `dut.csv` are on the run's time base, 1/rate_hz apart on the DUT's clock (mapped
/// through its offset and drift), so their draw numbers are known up to one offset (the
/// lines written before the reader opened the port): the offset that best matches the
/// residuals `y − output(x)` of the dwells' samples (those the analysis averages: not those in
/// the reference's long gaps) to the draws, checked to match far better than any other (a
/// starved DUT skips lines and draws their noise, so a gap keeps the numbering). The
/// rest, `mean(y − draw) − output(x)`, is the table's rate over the DUT's samples against its
/// fused mean, plus any time base or dwell cut error: what the whole system adds.
fn split_dwell_errors(out: &Path, truth: &DutConfig) -> Result<Vec<(f64, f64)>, String> {
    let csv = |name: &str| -> Vec<Vec<f64>> {
        std::fs::read_to_string(out.join(name))
            .unwrap_or_else(|e| panic!("{name}: {e}"))
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
            .collect()
    };
    let lines = csv("dut.csv");
    let dwells: Vec<(f64, f64)> = csv("steps.csv").iter().map(|r| (r[2], r[3])).collect();
    let reference: Vec<WindowRate> = csv("reference.csv")
        .iter()
        .map(|r| WindowRate {
            t: r[0],
            window_s: r[1],
            rate: r[2],
            u: r[3],
        })
        .collect();
    // the samples the analysis averages: the dwell's, less those in the long gaps of the
    // windows where the table is at its steady rate
    let holes: Vec<Vec<(f64, f64)>> = dwells
        .iter()
        .map(|&(a, b)| reference_gaps(&steady_windows(&reference, a, b).0, a, b))
        .collect();
    let r = json(&out.join("results.json"));
    let xs: Vec<f64> = r["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| f(s, "input_rate"))
        .collect();
    let t0 = lines.first().ok_or("no DUT lines")?[0];
    // (step, the line's draw number less the offset, y − output(x), the line less the table's
    // windows interpolated at its time, less that over the dwell: what is matched)
    let mut pts: Vec<(usize, usize, f64, f64)> = Vec::new();
    // output per rad/s (the nominal SF in °/s: close enough to take the table's motion off)
    let scale = issue_dut::SF * 180.0 / std::f64::consts::PI;
    for (s, &(a, b)) in dwells.iter().enumerate() {
        let mine: Vec<(f64, f64)> = lines
            .iter()
            .filter(|l| l[0] >= a && l[0] <= b)
            .filter(|l| !holes[s].iter().any(|&(p, q)| l[0] > p && l[0] < q))
            .map(|l| (l[0], l[1]))
            .collect();
        let Some(against) = reference_residuals(&mine, &reference, (a, b), scale) else {
            return Err(format!(
                "step {}: no window to take the table's motion off",
                s + 1
            ));
        };
        let m = against.iter().map(|p| p.1).sum::<f64>() / against.len().max(1) as f64;
        for ((t, y), (_, r)) in mine.iter().zip(&against) {
            let k = ((t - t0) * truth.rate_hz).round() as usize;
            pts.push((s, k, y - truth.output(xs[s]), r - m));
        }
    }
    const SEARCH: usize = 30_000;
    let kmax = pts
        .iter()
        .map(|p| p.1)
        .max()
        .ok_or("no DUT line in a dwell")?;
    let mut noise = DutNoise::new(truth);
    let draws: Vec<f64> = (0..kmax + SEARCH).map(|_| noise.next_draw()).collect();
    // Matched on the quiet dwells: one whose table was disturbed beyond what its windows follow
    // (seed 110's step 5: 3e-2 °/s RMS against the reference) is not used to find the offset.
    let spread: Vec<f64> = (0..dwells.len())
        .map(|s| {
            let v: Vec<f64> = pts.iter().filter(|p| p.0 == s).map(|p| p.3 * p.3).collect();
            (v.iter().sum::<f64>() / v.len().max(1) as f64).sqrt()
        })
        .collect();
    let mut sorted = spread.clone();
    sorted.sort_by(f64::total_cmp);
    let typical = sorted[sorted.len() / 2];
    let matched: Vec<&(usize, usize, f64, f64)> = pts
        .iter()
        .filter(|p| spread[p.0] <= 1.5 * typical)
        .collect();
    // the draws less their mean over each dwell's lines at an offset, as the lines are
    let cost = |off: usize| -> f64 {
        let mut mean = vec![(0.0, 0.0); dwells.len()];
        for p in &matched {
            mean[p.0].0 += draws[off + p.1];
            mean[p.0].1 += 1.0;
        }
        matched
            .iter()
            .map(|p| (p.3 - (draws[off + p.1] - mean[p.0].0 / mean[p.0].1)).powi(2))
            .sum::<f64>()
            / matched.len() as f64
    };
    let costs: Vec<f64> = (0..SEARCH).map(cost).collect();
    let (best, c) = costs
        .iter()
        .copied()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    let next = costs
        .iter()
        .enumerate()
        .filter(|(i, _)| i.abs_diff(best) > 2)
        .map(|(_, c)| *c)
        .fold(f64::INFINITY, f64::min);
    // The right offset leaves what of the table's motion its windows do not follow, and the
    // windows' own noise (about 1e-3 °/s here), a wrong one twice the DUT's noise on top
    // (about 7e-3 °/s). (Matched on y − output(x) instead, a dwell whose table was disturbed,
    // 3e-2 °/s RMS over seed 110's step 5, hid the match.)
    if c.sqrt() > 0.5 * next.sqrt() {
        return Err(format!(
            "the DUT's lines do not match its draws: RMS {:.2e} at offset {best}, {:.2e} at the \
             next best",
            c.sqrt(),
            next.sqrt()
        ));
    }
    Ok((0..dwells.len())
        .map(|s| {
            let mine: Vec<&(usize, usize, f64, f64)> = pts.iter().filter(|p| p.0 == s).collect();
            let n = mine.len().max(1) as f64;
            let noise = mine.iter().map(|p| draws[best + p.1]).sum::<f64>() / n;
            let rest = mine.iter().map(|p| p.2 - draws[best + p.1]).sum::<f64>() / n;
            (noise, rest)
        })
        .collect())
}

fn judge_honesty(out: &Path, seed: u64, dut_toml: &str) -> Honesty {
    let (run, r) = complete_run(out);
    let truth = DutConfig::from_toml(dut_toml, "dut.toml").unwrap();
    let steps = r["steps"].as_array().unwrap();
    let points = noise_free_points(steps, &truth);
    let step_z = points
        .iter()
        .map(|p| (p.uy.hypot(issue_dut::SF * p.ux), p.y))
        .zip(steps)
        .map(|((u, truth_y), s)| (f(s, "dut_mean") - truth_y) / u)
        .collect();
    let step_u: Vec<f64> = points
        .iter()
        .map(|p| p.uy.hypot(issue_dut::SF * p.ux))
        .collect();
    let split = split_dwell_errors(out, &truth).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
    let noise_z: Vec<f64> = split.iter().zip(&step_u).map(|(p, u)| p.0 / u).collect();
    let system_z: Vec<f64> = split.iter().zip(&step_u).map(|(p, u)| p.1 / u).collect();
    let noise_only: Vec<FitPoint> = points
        .iter()
        .zip(&split)
        .map(|(p, sp)| FitPoint {
            y: p.y + sp.0,
            ..*p
        })
        .collect();
    let noise_fit = fit_summary(&noise_only, issue_dut::FS).unwrap();
    let ideal = fit_summary(&points, issue_dut::FS).unwrap();
    let ideal_asym = ideal.asymmetry.unwrap().asymmetry_ppm;
    let (sf, sf_u) = (f(&r, "scale_factor"), f(&r, "scale_factor_u"));
    let (asym, asym_u) = (f(&r, "asymmetry_ppm"), f(&r, "asymmetry_u_ppm"));
    let (nl, nl_u) = (f(&r, "nonlinearity_ppm"), f(&r, "nonlinearity_u_ppm"));
    let starved = steps
        .iter()
        .filter(|s| s["reference_incomplete"] == true)
        .map(|s| s["step"].as_u64().unwrap())
        .collect();
    // Every window was read: none dropped by the service's ring.
    assert_eq!(run["reference_windows_missed"], 0, "{run}");
    let h = Honesty {
        starved,
        seed,
        sf_z: (sf - issue_dut::SF) / sf_u,
        bias_z: (f(&r, "bias") - ideal.fit.intercept) / f(&r, "bias_u"),
        asym_z: (asym - ideal_asym) / asym_u,
        nl_z: (nl - ideal.nonlinearity_ppm) / nl_u,
        asym_ppm: asym,
        asym_u_ppm: asym_u,
        nl_ppm: nl,
        nl_u_ppm: nl_u,
        nl_noise_ppm: f(&r, "nonlinearity_noise_ppm"),
        estimand_sf_z: (ideal.fit.slope - issue_dut::SF) / sf_u,
        estimand_asym_ppm: ideal_asym,
        estimand_nl_ppm: ideal.nonlinearity_ppm,
        step_z,
        noise_z,
        system_z,
        noise_sf_z: (noise_fit.fit.slope - issue_dut::SF) / sf_u,
        noise_bias_z: (noise_fit.fit.intercept - ideal.fit.intercept) / f(&r, "bias_u"),
    };
    println!(
        "seed {seed}: SF {sf:.7} ± {sf_u:.2e} (u with the table exact {:.2e}), asymmetry \
         {asym:.1} ± {asym_u:.1} ppm (estimand {ideal_asym:.1}), nonlinearity {nl:.1} ± {nl_u:.1} \
         ppm FS (estimand {:.1}, noise floor {:.1}); z: SF {:+.2}, bias {:+.2}, asymmetry \
         {:+.2}, nonlinearity {:+.2}; steps with a starved recording {:?}; the steps' z \
         against the noise-free DUT {:.2?}: the DUT's own noise {:.2?}, the rest {:.2?}; SF z \
         from the DUT's noise alone {:+.2}",
        f(&r, "scale_factor_u_without_table"),
        ideal.nonlinearity_ppm,
        h.nl_noise_ppm,
        h.sf_z,
        h.bias_z,
        h.asym_z,
        h.nl_z,
        h.starved,
        h.step_z,
        h.noise_z,
        h.system_z,
        h.noise_sf_z,
    );
    if [h.sf_z, h.bias_z, h.asym_z, h.nl_z]
        .iter()
        .any(|z| z.abs() > 2.0)
    {
        // what a reader needs to find the cause of an outlier
        for s in steps {
            println!(
                "  step {}: x {:.6} ± {:.2e} ({} windows, worth {:.1}, coverage {:.3}; \
                 fluctuation {:.2e}), DUT {:.6} ± {:.2e} (own {:.2e}, raw {:.2e}, {} \
                 samples{}), residual {:+.2} ± {:.2} ppm",
                s["step"],
                f(s, "input_rate"),
                f(s, "input_rate_u"),
                s["windows"],
                f(s, "effective_windows"),
                f(s, "reference_coverage"),
                f(s, "input_rate_fluctuation"),
                f(s, "dut_mean"),
                f(s, "dut_mean_u"),
                f(s, "dut_mean_u_own"),
                f(s, "dut_mean_u_raw"),
                s["dut_samples"],
                if s["dut_noise_outlier"] == true {
                    ", an outlier dwell"
                } else {
                    ""
                },
                f(s, "residual_ppm"),
                f(s, "residual_u_ppm"),
            );
        }
    }
    h
}

/// With `RATEBENCH_SEQUENCE_KEEP=DIR`, copies the run's records (`dut.csv`, `reference.csv`,
/// `results.json`, `run.json`, ...) from `out` into `DIR/name`, to look at.
fn keep_records(out: &Path, name: &str) {
    if let Ok(keep) = std::env::var("RATEBENCH_SEQUENCE_KEEP") {
        let to = Path::new(&keep).join(name);
        std::fs::create_dir_all(&to).unwrap();
        for e in std::fs::read_dir(out).into_iter().flatten().flatten() {
            let _ = std::fs::copy(e.path(), to.join(e.file_name()));
        }
    }
}

/// The issue's "honesty of the results" on the virtual bench: a DUT 500 ppm off, with
/// 100 ppm of full-scale nonlinearity and 50 ppm asymmetry, over `RATEBENCH_SEQUENCE_SEEDS`
/// finished seeds (default 20; up to a quarter more are tried when the service stops a run):
///
/// - the true SF (1.0005) inside `scale_factor ± 2·scale_factor_u` in at least 90 % of seeds;
/// - the asymmetry and the nonlinearity "recovered within their u": `|estimate − truth| <=
///   2u` in at least as many seeds as an honest u gives with 99.5 % probability (16 of 20;
///   see the test's last lines for why not 90 % for these too), the truth being the same
///   fits of the noise-free DUT at the measured rates with the stated u (which the test checks is the injected 50 ppm and
///   100 ppm). The nonlinearity is a largest residual, biased up by noise by less than its u
///   here (it is far above its noise floor, `nonlinearity_noise_ppm`, also checked);
/// - the bias likewise.
///
/// Every finished seed is judged. A seed with a dwell the analysis flags
/// `reference_incomplete` (the table's windows cover less than 95 % of it, as when on this
/// 2-core machine at load averages of 10 and more the estimator is starved and skips ticks)
/// is listed: the sampling error of the missing windows is in that step's `u_x`. A seed the
/// service stops is not judged (a tester would repeat it); up to half as many seeds again are
/// tried.
///
/// About 20 s a seed with the release binary (`RATEBENCH_BIN=target/release/ratebench`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "about 20 s a seed, 20 seeds; run with --ignored"]
async fn repeated_sequences_give_honest_scale_factor_nonlinearity_and_asymmetry() {
    let _x = exclusive().await;
    let seeds: usize = std::env::var("RATEBENCH_SEQUENCE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let started = std::time::Instant::now();
    let mut judged: Vec<Honesty> = Vec::new();
    // Seeds with a dwell short of windows: judged too (the sampling error is in u_x), listed.
    let mut starved: Vec<u64> = Vec::new();
    let mut unfinished = Vec::new();
    let mut seed = 100;
    while judged.len() < seeds && seed < 100 + (seeds + seeds / 2) as u64 {
        match honesty_run(seed).await {
            Ok(h) => {
                if !h.starved.is_empty() {
                    starved.push(h.seed);
                }
                judged.push(h);
            }
            Err(why) => {
                println!("seed {seed}: did not finish: {why}");
                unfinished.push(seed);
            }
        }
        seed += 1;
    }
    judge_seeds(
        &judged,
        seeds,
        &unfinished,
        &starved,
        started.elapsed().as_secs_f64(),
    );
}

/// The summary of the honesty test's judged seeds (`seeds` wanted; `unfinished` and `starved`
/// listed), and its assertions.
fn judge_seeds(
    judged: &[Honesty],
    seeds: usize,
    unfinished: &[u64],
    starved: &[u64],
    elapsed_s: f64,
) {
    let n = judged.len();
    let rms = |g: &dyn Fn(&Honesty) -> f64| {
        (judged.iter().map(|j| g(j).powi(2)).sum::<f64>() / n as f64).sqrt()
    };
    let inside = |g: &dyn Fn(&Honesty) -> f64| judged.iter().filter(|j| g(j).abs() <= 2.0).count();
    let mean = |g: &dyn Fn(&Honesty) -> f64| judged.iter().map(g).sum::<f64>() / n as f64;
    println!(
        "{n} seeds judged ({} tried, unfinished {unfinished:?}; with a dwell short of windows \
         {starved:?}) in {:.0} s; inside ±2u: SF \
         {}/{n}, bias {}/{n}, asymmetry {}/{n}, nonlinearity {}/{n}; RMS z: SF {:.2}, bias {:.2}, \
         asymmetry {:.2}, nonlinearity {:.2}; mean z of the nonlinearity {:+.2}; mean \
         asymmetry {:.1} ± {:.1} ppm, nonlinearity {:.1} ± {:.1} ppm FS (noise floor {:.1})",
        n + unfinished.len(),
        elapsed_s,
        inside(&|j| j.sf_z),
        inside(&|j| j.bias_z),
        inside(&|j| j.asym_z),
        inside(&|j| j.nl_z),
        rms(&|j| j.sf_z),
        rms(&|j| j.bias_z),
        rms(&|j| j.asym_z),
        rms(&|j| j.nl_z),
        mean(&|j| j.nl_z),
        mean(&|j| j.asym_ppm),
        mean(&|j| j.asym_u_ppm),
        mean(&|j| j.nl_ppm),
        mean(&|j| j.nl_u_ppm),
        mean(&|j| j.nl_noise_ppm),
    );
    let outliers: Vec<u64> = judged
        .iter()
        .filter(|j| {
            [j.sf_z, j.bias_z, j.asym_z, j.nl_z]
                .iter()
                .any(|z| z.abs() > 2.0)
        })
        .map(|j| j.seed)
        .collect();
    println!("seeds with a |z| > 2: {outliers:?}");
    // Each step's z over the seeds: an error neither u holds shows as an RMS above 1 at the
    // steps it touches (about 1 ± 0.16 over 20 seeds when the u are honest).
    let per_step: Vec<String> = (0..judged.first().map_or(0, |j| j.step_z.len()))
        .map(|k| {
            let z: Vec<f64> = judged
                .iter()
                .filter_map(|j| j.step_z.get(k).copied())
                .collect();
            let m = z.iter().sum::<f64>() / z.len() as f64;
            let r = (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64).sqrt();
            format!("step {}: mean {m:+.2}, RMS {r:.2}", k + 1)
        })
        .collect();
    println!("the steps' z against the noise-free DUT, over the seeds: {per_step:?}");
    let over_seeds = |g: &dyn Fn(&Honesty) -> &Vec<f64>, k: usize| {
        let z: Vec<f64> = judged.iter().filter_map(|j| g(j).get(k).copied()).collect();
        let m = z.iter().sum::<f64>() / z.len() as f64;
        let r = (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64).sqrt();
        (m, r)
    };
    let steps = judged.first().map_or(0, |j| j.step_z.len());
    let split: Vec<String> = (0..steps)
        .map(|k| {
            let (mn, rn) = over_seeds(&|j| &j.noise_z, k);
            let (ms, rs) = over_seeds(&|j| &j.system_z, k);
            format!(
                "step {}: the DUT's noise mean {mn:+.2}, RMS {rn:.2}; the rest mean {ms:+.2}, \
                 RMS {rs:.2}",
                k + 1
            )
        })
        .collect();
    println!("the steps' z split, over the seeds: {split:?}");
    let all_rest: Vec<f64> = judged.iter().flat_map(|j| j.system_z.clone()).collect();
    let rest_rms = (all_rest.iter().map(|z| z * z).sum::<f64>() / all_rest.len() as f64).sqrt();
    println!(
        "the rest (the system's part of the dwells' errors) over {} dwells: RMS z {rest_rms:.3}; \
         SF z from the DUT's noise alone: {:.2?} (inside ±2: {}/{n}); bias z likewise {:.2?} \
         (inside ±2: {}/{n})",
        all_rest.len(),
        judged.iter().map(|j| j.noise_sf_z).collect::<Vec<_>>(),
        judged.iter().filter(|j| j.noise_sf_z.abs() <= 2.0).count(),
        judged.iter().map(|j| j.noise_bias_z).collect::<Vec<_>>(),
        judged
            .iter()
            .filter(|j| j.noise_bias_z.abs() <= 2.0)
            .count()
    );
    assert!(
        n >= seeds,
        "{n} of {seeds} seeds judged: unfinished {unfinished:?}"
    );
    for j in judged {
        // the estimand is the issue's DUT (the weights are near equal, so the nonlinearity
        // stays nearly orthogonal to the line and to |x|; the steps' u_x differ by up to a
        // few per cent of their weight, which moves the largest residual by about 1 ppm)
        assert!(j.estimand_sf_z.abs() < 0.2, "{j:?}");
        assert!(
            (j.estimand_asym_ppm - 50.0).abs() < 0.2 * j.asym_u_ppm,
            "{j:?}"
        );
        assert!(
            (j.estimand_nl_ppm - 100.0).abs() < 0.5 * j.nl_u_ppm,
            "{j:?}"
        );
    }
    // What the whole system feeds the analysis: every dwell's error is the DUT's own noise
    // (which the analysis's u is for, its coverage checked by the Monte Carlo of
    // `crates/sequence/tests/short_dwells.rs`) and a rest well inside the u, with no step
    // carrying a systematic part (a quarter of a u on one step moves the SF by about a tenth
    // of its u).
    assert!(
        rest_rms < 0.25,
        "the system's part of the dwells' errors: RMS z {rest_rms}"
    );
    for k in 0..steps {
        let (m, _) = over_seeds(&|j| &j.system_z, k);
        assert!(
            m.abs() < 0.25,
            "step {}: the system's part has a mean z {m}",
            k + 1
        );
    }
    let need = (0.9 * n as f64).ceil() as usize;
    // the nonlinearity is the DUT's, not noise: far above its noise floor, but in a run with
    // a disturbed dwell (every step's u raised with it)
    let clear = judged
        .iter()
        .filter(|j| j.nl_noise_ppm < 0.2 * j.nl_ppm)
        .count();
    assert!(
        clear >= need,
        "nonlinearity above 5 times its noise floor in {clear}/{n}"
    );
    // The SF by the issue's rule (at least 90 % inside ±2u). An honest ±2u interval covers
    // 95.45 %, so over 20 seeds three or more fall outside 6 % of the time: judging four
    // figures each by that rule would fail an honest analysis about one run in five. The
    // other three are judged by what an honest u could give: fewer inside than the 0.5 %
    // tail of the binomial count is a failure (16 of 20).
    let inside_sf = inside(&|j| j.sf_z);
    assert!(
        inside_sf >= need,
        "SF inside ±2u in {inside_sf}/{n}, need {need}"
    );
    let least = least_honest_count(n, 0.9545, 0.005);
    for (name, k) in [
        ("bias", inside(&|j| j.bias_z)),
        ("asymmetry", inside(&|j| j.asym_z)),
        ("nonlinearity", inside(&|j| j.nl_z)),
    ] {
        assert!(
            k >= least,
            "{name} inside ±2u in {k}/{n}: an honest u gives at least {least} with 99.5 % probability"
        );
    }
}

/// The smallest count `k` of `n` trials, each a success with probability `p`, such that
/// fewer than `k` successes happen with probability at most `tail`.
fn least_honest_count(n: usize, p: f64, tail: f64) -> usize {
    let pmf = |k: usize| {
        let ln_choose: f64 = (1..=k).map(|i| ((n - k + i) as f64 / i as f64).ln()).sum();
        (ln_choose + k as f64 * p.ln() + (n - k) as f64 * (1.0 - p).ln()).exp()
    };
    let mut below = 0.0;
    for k in 0..=n {
        if below + pmf(k) > tail {
            return k;
        }
        below += pmf(k);
    }
    n
}

#[test]
fn the_least_honest_count_is_the_binomial_tail() {
    // Binomial(20, 0.9545): P(X <= 15) = 0.17 %, P(X <= 16) = 1.16 %.
    assert_eq!(least_honest_count(20, 0.9545, 0.005), 16);
    assert_eq!(least_honest_count(20, 0.9545, 0.02), 17);
    assert_eq!(least_honest_count(20, 0.5, 0.5), 10);
}

/// The short form of the honesty test, for CI: `RATEBENCH_SEQUENCE_SPLIT_SEEDS` seeds of the
/// issue's DUT (default 3, from 100, as the long test; about 17 s each with the release
/// binary), each dwell's error against the noise-free DUT split into the DUT's own noise and
/// the rest ([`split_dwell_errors`]). The 90 % rule over 20 seeds is a statistical test of the
/// analysis (its coverage over thousands of seeds is the Monte Carlo's,
/// `crates/sequence/tests/short_dwells.rs`); what the whole system adds to the dwells is
/// measured here directly, seed by seed: its RMS over the dwells, in the dwells' combined u,
/// must stay below 0.25, and no dwell's above 0.75 (measured: RMS 0.041, the largest 0.10
/// over 18 dwells, 54 s, load below 1; over the 120 dwells of a 20-seed run RMS 0.047).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "about 17 s a seed with the release binary; run with --ignored"]
async fn what_the_system_adds_to_the_dwells_is_well_inside_their_u() {
    let _x = exclusive().await;
    let seeds: u64 = std::env::var("RATEBENCH_SEQUENCE_SPLIT_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let mut rest: Vec<f64> = Vec::new();
    let mut tried = 0;
    let mut seed = 100;
    while (rest.len() as u64) < 6 * seeds && tried < 2 * seeds {
        tried += 1;
        match honesty_run(seed).await {
            Ok(h) => rest.extend(h.system_z),
            // a run the service stopped (a quick stop on a starved machine) is repeated
            Err(why) => println!("seed {seed}: did not finish: {why}"),
        }
        seed += 1;
    }
    assert!(
        rest.len() as u64 >= 6 * seeds,
        "{} dwells judged of {}",
        rest.len(),
        6 * seeds
    );
    let rms = (rest.iter().map(|z| z * z).sum::<f64>() / rest.len() as f64).sqrt();
    let worst = rest.iter().fold(0.0f64, |m, z| m.max(z.abs()));
    println!(
        "the system's part of {} dwells' errors: RMS z {rms:.3}, largest |z| {worst:.2}",
        rest.len()
    );
    assert!(rms < 0.25, "RMS z of the system's part {rms}");
    assert!(worst < 0.75, "a dwell's system part at {worst} of its u");
}

/// Judges again the records the honesty test kept (`RATEBENCH_SEQUENCE_KEEP=DIR`, every
/// `DIR/seed-N`), without running anything: for looking at a run's seeds after the fact.
#[test]
#[ignore = "reads the records of RATEBENCH_SEQUENCE_KEEP; run with --ignored"]
fn kept_honesty_records_judged_again() {
    let Ok(keep) = std::env::var("RATEBENCH_SEQUENCE_KEEP") else {
        println!("SKIPPED: RATEBENCH_SEQUENCE_KEEP is not set");
        return;
    };
    let mut dirs: Vec<(u64, PathBuf)> = std::fs::read_dir(&keep)
        .unwrap()
        .flatten()
        .filter_map(|e| {
            let seed = e
                .file_name()
                .to_str()?
                .strip_prefix("seed-")?
                .parse()
                .ok()?;
            e.path()
                .join("results.json")
                .exists()
                .then(|| (seed, e.path()))
        })
        .collect();
    dirs.sort();
    assert!(!dirs.is_empty(), "no seed-N records in {keep}");
    let judged: Vec<Honesty> = dirs
        .iter()
        .map(|(seed, dir)| judge_honesty(dir, *seed, &issue_dut::toml(&HONESTY_RATES, *seed)))
        .collect();
    let starved: Vec<u64> = judged
        .iter()
        .filter(|h| !h.starved.is_empty())
        .map(|h| h.seed)
        .collect();
    judge_seeds(&judged, judged.len(), &[], &starved, 0.0);
}

/// The table's u matters: without the gyro the table's fused u per window is larger, and the
/// SF's u grows over the table-exact fit's by `sqrt(1 + SF²·u_x²/u_y²)` (`docs/sequence.md`,
/// "How much the table's u adds to the SF's u"), with the steps' mean `u_x²` and `u_y²`.
///
/// The ratio is checked against the formula with each step's own `input_rate_u` and
/// `dut_mean_u` from `results.json`: the fit uses exactly those (a fit built on other `u` fails
/// it). The coarseness itself depends on `u_y`, which is the DUT's noise measured on its
/// residual against the table: it must be at least the DUT's own (the virtual DUT's configured
/// white and Gauss-Markov noise over the step's samples), and at most that plus the table's
/// whole `u_x` (the table's noise can put into the residual no more than `u_x` claims). A
/// residual taken against coarse windows at full value once made `u_y` 0.93 °/s here (the
/// ratio then 1.0013, "not coarse"); `docs/sequence.md`, "The DUT's noise against the table's
/// reference", says what of the table's noise is still in `u_y` without the gyro.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_the_gyro_the_tables_u_grows_the_scale_factors_u_as_predicted() {
    let _x = exclusive().await;
    let dir = tempfile::tempdir().unwrap();
    // Up to ±50 °/s: at -90 °/s without the gyro the fused rate has been seen to jump to
    // -11 rad/s (u 0.3 rad/s), which the service stopped as an "uncertainty" quick stop.
    let sequence = sequence()
        .replace("rate = 90.0", "rate = 35.0")
        .replace("rate = -90.0", "rate = -35.0");
    let (output, out) = run_sequence(dir.path(), 4, true, &sequence).await;
    keep_records(&out, "no-gyro");
    assert!(output.status.success(), "{}", show(&output));
    let r = json(&out.join("results.json"));
    let steps = r["steps"].as_array().unwrap();
    let mean = |k: &str| steps.iter().map(|s| f(s, k).powi(2)).sum::<f64>() / steps.len() as f64;
    let (ux2, uy2) = (mean("input_rate_u"), mean("dut_mean_u"));
    let sf = f(&r, "scale_factor");
    let equal_u = (1.0 + sf * sf * ux2 / uy2).sqrt();
    // The docs' formula with each step's own u (the steps' u_x differ by rate here):
    // u_SF² = 1/Σ W_i (x_i − x̄_W)², W_i = 1/(u_yi² + SF²·u_xi²), against W_i = 1/u_yi².
    let spread = |w: &dyn Fn(&serde_json::Value) -> f64| {
        let sw: f64 = steps.iter().map(w).sum();
        let xbar = steps.iter().map(|s| w(s) * f(s, "input_rate")).sum::<f64>() / sw;
        steps
            .iter()
            .map(|s| w(s) * (f(s, "input_rate") - xbar).powi(2))
            .sum::<f64>()
    };
    let with_table =
        spread(&|s| 1.0 / (f(s, "dut_mean_u").powi(2) + (sf * f(s, "input_rate_u")).powi(2)));
    let exact = spread(&|s| 1.0 / f(s, "dut_mean_u").powi(2));
    let predicted = (exact / with_table).sqrt();
    let (with, without) = (
        f(&r, "scale_factor_u"),
        f(&r, "scale_factor_u_without_table"),
    );
    let ratio = with / without;
    println!(
        "no gyro: u_x {:.3e}, u_y {:.3e} deg/s (RMS over steps); u_SF {with:.3e}, table exact \
         {without:.3e}: ratio {ratio:.4}, predicted {predicted:.4} (equal-u rule with the RMS u: \
         {equal_u:.4})",
        ux2.sqrt(),
        uy2.sqrt()
    );
    // The DUT's own noise over each step: white `σ²/n`, and the Gauss-Markov bias's
    // (an AR(1) of `φ = e^(−τ0/τ)` sampled at the DUT's rate) `V_n`.
    let truth = DutConfig::from_toml(&dut(4), "dut.toml").unwrap();
    let own_u = |n: f64| {
        let phi = (-1.0 / (truth.rate_hz * truth.bias_correlation_s)).exp();
        let gm = truth.bias_instability.powi(2) / n
            * ((1.0 + phi) / (1.0 - phi)
                - 2.0 * phi * (1.0 - phi.powf(n)) / (n * (1.0 - phi).powi(2)));
        (truth.white_noise.powi(2) / n + gm).sqrt()
    };
    let mut worst = (f64::INFINITY, 0.0f64);
    for st in steps {
        let (uy, ux, own) = (
            f(st, "dut_mean_u"),
            f(st, "input_rate_u"),
            own_u(f(st, "dut_samples")),
        );
        let most = own.hypot(sf * ux);
        println!(
            "step {}: u_y {uy:.3e} deg/s = {:.2} of the DUT's own {own:.3e} (at most {most:.3e} \
             with the table's u_x {ux:.3e}); input_rate_gap_u {:.2e}, {} windows, {} disturbed",
            st["step"],
            uy / own,
            f(st, "input_rate_gap_u"),
            st["windows"],
            st["reference_disturbed_windows"]
        );
        worst = (worst.0.min(uy / own), worst.1.max(uy / most));
        assert!(
            uy >= 0.8 * own && uy <= 1.1 * most,
            "step {}: the DUT's u {uy:.3e} deg/s is not between its own noise's {own:.3e} and \
             that with all the table's u_x {most:.3e}: {st}",
            st["step"]
        );
    }
    println!(
        "u_y over the DUT's own: at least {:.2}; over own ⊕ SF·u_x: at most {:.3}",
        worst.0, worst.1
    );
    // The coarser table matters here (it would not with the gyro: u_x << u_y).
    assert!(predicted > 1.05, "the table's u is not coarse: {predicted}");
    assert!(
        (ratio / predicted - 1.0).abs() < 0.05,
        "ratio {ratio} against {predicted}"
    );
    let z = (sf - truth.scale_factor) / with;
    assert!(z.abs() < 4.0, "SF {sf} ± {with}: z = {z}");
}

/// A step beyond the service's rate limit is refused before the service starts, naming the
/// step and the limit; nothing moved and no record was written.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_step_beyond_the_services_rate_limit_is_refused_before_anything_moves() {
    let _x = exclusive().await;
    let exe = tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench binary");
    let dir = tempfile::tempdir().unwrap();
    // 600 °/s = 10.47 rad/s, within the DUT's full scale, beyond max_rate_rad_s = 10.
    let seq = sequence()
        .replace("full_scale = 100.0", "full_scale = 1000.0")
        .replace("rate = -90.0", "rate = -600.0");
    std::fs::write(dir.path().join("seq.toml"), seq).unwrap();
    let out = dir.path().join("out");
    let output = tokio::process::Command::new(exe)
        .args(["sequence", "run", "--virtual", "--sequence"])
        .arg(dir.path().join("seq.toml"))
        .arg("--output")
        .arg(&out)
        .output()
        .await
        .unwrap();
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{err}");
    assert!(
        err.contains("step 6") && err.contains("rate = -600") && err.contains("max_rate_rad_s"),
        "{err}"
    );
    assert!(
        !err.contains("service starting"),
        "the service started: {err}"
    );
    assert!(!out.join("dut.csv").exists() && !out.join("results.json").exists());
}

/// The table's reference against a noise-free DUT (SF 1, no bias, no noise: its dwell mean is
/// the true rate as it samples it, at 100 Hz): on the honesty test's steps, `x − y` over the
/// dwells against the stated `u_x`. Before every window was read (one in five, from
/// `/status`), the RMS was 9.5e-5 °/s against a stated 4.6e-5 (24 dwells). Now every window
/// of a dwell is averaged: the RMS of `(y − x)/u_x` must be below 2 (it printed about 2.1
/// before, with the sampling error not in `u_x`). A dwell may still lack a few windows (the
/// estimator, starved on a loaded machine, skips ticks): their sampling error is in `u_x`.
/// `RATEBENCH_NOISE_FREE_RUNS` runs (default 2), about 20 s each.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "about 20 s a run; run with --ignored"]
async fn a_noise_free_dut_agrees_with_the_reference_within_its_u() {
    let _x = exclusive().await;
    let runs: u64 = std::env::var("RATEBENCH_NOISE_FREE_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let (mut d2, mut u2, mut z2, mut n) = (0.0, 0.0, 0.0, 0.0);
    for seed in 0..runs {
        let dir = tempfile::tempdir().unwrap();
        let dut = format!("scale_factor = 1.0\nrate_hz = 100.0\nseed = {seed}\n");
        let (output, out) =
            run_sequence_with(dir.path(), 200 + seed, false, &honesty_sequence(), &dut).await;
        keep_records(&out, &format!("noise-free-{seed}"));
        assert!(output.status.success(), "{}", show(&output));
        let run = json(&out.join("run.json"));
        assert_eq!(run["reference_windows_missed"], 0, "{run}");
        let r = json(&out.join("results.json"));
        for s in r["steps"].as_array().unwrap() {
            let (x, ux, y) = (f(s, "input_rate"), f(s, "input_rate_u"), f(s, "dut_mean"));
            println!(
                "seed {seed} step {}: y − x = {:+.2e} °/s, u_x {ux:.2e} (gap u {:.1e}, \
                 coverage {:.4}, {} windows), u_y {:.2e}",
                s["step"],
                y - x,
                f(s, "input_rate_gap_u"),
                f(s, "reference_coverage"),
                s["windows"],
                f(s, "dut_mean_u"),
            );
            d2 += (y - x).powi(2);
            u2 += ux * ux;
            z2 += ((y - x) / ux).powi(2);
            n += 1.0;
        }
    }
    let (rms, u, z) = ((d2 / n).sqrt(), (u2 / n).sqrt(), (z2 / n).sqrt());
    println!(
        "noise-free DUT, {n} dwells: RMS(y − x) {rms:.2e} °/s against RMS u_x {u:.2e}; RMS z \
         {z:.2}"
    );
    assert!(z < 2.0, "RMS (y − x)/u_x = {z}");
}
