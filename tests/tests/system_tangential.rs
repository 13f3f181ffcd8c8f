//! Issue 14's measurement of the tangential accelerometer's scatter, live on the virtual bench:
//! each reading the accelerometer node latched against the simulated table's true angular
//! acceleration at the instant it latched it.
//!
//! The service runs on the virtual bench (slcan over a pty, as `ratebench run --virtual`) at
//! rest, then at 1, 10 and 100 °/s. Beside it the test collects:
//! - the node's latches, from the devices' trace (`ratebench_devices::latch`): the instant, the
//!   truth the readings were made from (ε, ω), the readings, and how far that truth was carried
//!   past the physics' newest step;
//! - the truth at each latch's instant once the physics has stepped past it (the bench's
//!   history, interpolated between steps), and every state the physics published (the motor's
//!   torque, the angle for the ripple);
//! - the accelerometer's TPDOs on the bench's bus, decoded as the service decodes them.
//!
//! For each level it prints the scatter of the readings (second differences, and the residuals
//! of a quadratic over blocks of 10 samples, 40 ms) beside that of the true ε at the same
//! instants (in g, through the channel's gain `M_τ·K_τ·r/g`), of the readings less the truth,
//! and of ε's parts (the motor's torque, the ripple, the rest), the gain and bias the readings
//! show against the truth, and whether the TPDOs carry the readings unchanged; then checks
//! that the readings follow the true ε within their noise ([`judge`]).
//!
//! Ignored: ~75 s in real time; run it with
//! `cargo test -p ratebench-system-tests --test system_tangential -- --ignored --nocapture`.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ratebench_devices::TruthHistory;
use ratebench_system_tests::{
    DEG_PER_S, LatchEvent, System, SystemOptions, TruthSample, collect_latches, exclusive,
};

/// One latch of the accelerometer node, as traced, with the truth resolved afterwards.
#[derive(Debug, Clone, Copy, Default)]
struct Latch {
    at: Option<Instant>,
    /// The truth the readings were made from.
    epsilon: f64,
    omega: f64,
    /// The readings, g.
    tangential: f64,
    centripetal: f64,
    /// How far the latch was past the physics' newest step, ns.
    ahead_ns: u64,
    /// The truth at the latch's instant, once the physics has stepped past it.
    true_epsilon: Option<f64>,
    true_omega: Option<f64>,
}

impl Latch {
    /// The accelerometer's latch of a traced event (`None` for the encoder's, or one without
    /// a truth).
    fn of(e: &LatchEvent) -> Option<Latch> {
        e.int("behind_ns")?;
        Some(Latch {
            at: e.at,
            epsilon: e.float("epsilon")?,
            omega: e.float("omega")?,
            tangential: e.float("tangential")?,
            centripetal: e.float("centripetal")?,
            ahead_ns: e.int("ahead_ns")?,
            true_epsilon: None,
            true_omega: None,
        })
    }
}

/// Resolves the truth of the latches at least 100 ms old (the physics has stepped past them),
/// moving them from `pending` to `done`.
fn resolve(pending: &Mutex<Vec<Latch>>, done: &Mutex<Vec<Latch>>, truth: &TruthHistory) {
    let cut = Instant::now() - Duration::from_millis(100);
    let mut p = pending.lock().unwrap_or_else(|e| e.into_inner());
    let (old, young): (Vec<Latch>, Vec<Latch>) =
        p.drain(..).partition(|l| l.at.is_some_and(|a| a < cut));
    *p = young;
    drop(p);
    let mut d = done.lock().unwrap_or_else(|e| e.into_inner());
    for mut l in old {
        if let Some(t) = l.at.and_then(|a| truth.at(a)) {
            l.true_epsilon = Some(t.epsilon_rad_s2);
            l.true_omega = Some(t.omega_rad_s);
        }
        d.push(l);
    }
}

/// The channel's constants from the bench configuration text.
#[derive(Debug, Clone, Copy)]
struct Bench {
    /// g per rad/s² (tangential), g per rad²/s² (centripetal).
    gain_t: f64,
    gain_c: f64,
    sigma_t: f64,
    sigma_c: f64,
    bias_t: f64,
    inertia: f64,
    lsb_t: f64,
}

fn bench_of(config_text: &str) -> Bench {
    let t: toml::Table = config_text.parse().expect("the bench config");
    let num = |path: &[&str]| -> f64 {
        let mut v = &toml::Value::Table(t.clone());
        for k in path {
            v = v.get(k).unwrap_or_else(|| panic!("{path:?}"));
        }
        v.as_float()
            .or_else(|| v.as_integer().map(|i| i as f64))
            .unwrap_or_else(|| panic!("{path:?} = {v}"))
    };
    let r_g = num(&["bench", "radius_m"]) / num(&["bench", "g_m_s2"]);
    let ch = |c: &str, k: &str| num(&["channels", c, k]);
    Bench {
        gain_t: ch("tangential", "scale") * ch("tangential", "mount_factor") * r_g,
        gain_c: ch("centripetal", "scale") * ch("centripetal", "mount_factor") * r_g,
        sigma_t: ch("tangential", "sigma"),
        sigma_c: ch("centripetal", "sigma"),
        bias_t: ch("tangential", "bias"),
        inertia: num(&["simulation", "plant", "inertia_kg_m2"]),
        lsb_t: num(&["simulation", "tangential", "quantisation"]),
    }
}

/// Whether three latches are consecutive SYNCs' (2 to 6 ms apart each, the SYNC at 250 Hz).
fn consecutive(a: &Latch, b: &Latch, c: &Latch) -> bool {
    let gap = |x: &Latch, y: &Latch| match (x.at, y.at) {
        (Some(p), Some(q)) => q.saturating_duration_since(p).as_secs_f64(),
        _ => 0.0,
    };
    let ok = |g: f64| (2e-3..6e-3).contains(&g);
    ok(gap(a, b)) && ok(gap(b, c))
}

/// The second differences of `f` over consecutive latches.
fn d2(ls: &[Latch], f: &dyn Fn(&Latch) -> Option<f64>) -> Vec<f64> {
    ls.windows(3)
        .filter(|w| consecutive(&w[0], &w[1], &w[2]))
        .filter_map(|w| Some(f(&w[2])? - 2.0 * f(&w[1])? + f(&w[0])?))
        .collect()
}

/// The standard deviation of the second differences of `f` over consecutive latches.
fn d2_sd(ls: &[Latch], f: &dyn Fn(&Latch) -> Option<f64>) -> f64 {
    sd(&d2(ls, f))
}

/// 1.4826 × the median absolute deviation from the median: a standard deviation that a few
/// steps of the acceleration do not hold up.
fn robust_sd(x: &[f64]) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let m = median(&mut x.to_vec());
    1.4826 * median(&mut x.iter().map(|v| (v - m).abs()).collect())
}

fn sd(x: &[f64]) -> f64 {
    if x.len() < 2 {
        return f64::NAN;
    }
    let n = x.len() as f64;
    let m = x.iter().sum::<f64>() / n;
    (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

/// The residuals' pooled standard deviation of a quadratic in time fitted to `f` over blocks
/// of `BLOCK` latches (the sum of squares over the degrees of freedom).
fn fit_sd(ls: &[Latch], f: &dyn Fn(&Latch) -> Option<f64>) -> f64 {
    const BLOCK: usize = 10;
    let (mut ss, mut dof) = (0.0, 0usize);
    for b in ls.chunks_exact(BLOCK) {
        let Some(t0) = b[0].at else { continue };
        let pts: Option<Vec<(f64, f64)>> = b
            .iter()
            .map(|l| Some((l.at?.saturating_duration_since(t0).as_secs_f64(), f(l)?)))
            .collect();
        let Some(pts) = pts else { continue };
        if pts.last().is_none_or(|p| p.0 > 0.06) {
            continue; // a gap in the block
        }
        ss += quadratic_ss(&pts);
        dof += BLOCK - 3;
    }
    (ss / dof.max(1) as f64).sqrt()
}

/// The residual sum of squares of the least-squares quadratic through `pts` (t, y).
fn quadratic_ss(pts: &[(f64, f64)]) -> f64 {
    let n = pts.len() as f64;
    let tm = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let ym = pts.iter().map(|p| p.1).sum::<f64>() / n;
    // Normal equations in (t − tm) for y − ym = a·τ + b·(τ² − mean τ²).
    let tau: Vec<f64> = pts.iter().map(|p| p.0 - tm).collect();
    let q2 = tau.iter().map(|t| t * t).sum::<f64>() / n;
    let (mut s11, mut s12, mut s22, mut s1y, mut s2y) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (t, p) in tau.iter().zip(pts) {
        let (x1, x2, y) = (*t, t * t - q2, p.1 - ym);
        s11 += x1 * x1;
        s12 += x1 * x2;
        s22 += x2 * x2;
        s1y += x1 * y;
        s2y += x2 * y;
    }
    let det = s11 * s22 - s12 * s12;
    let (a, b) = if det.abs() > 0.0 {
        ((s1y * s22 - s2y * s12) / det, (s2y * s11 - s1y * s12) / det)
    } else {
        (0.0, 0.0)
    };
    tau.iter()
        .zip(pts)
        .map(|(t, p)| (p.1 - ym - a * t - b * (t * t - q2)).powi(2))
        .sum()
}

/// The least-squares line `y = a + b·x`: (a, b, standard error of b).
fn line(x: &[f64], y: &[f64]) -> (f64, f64, f64) {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let b = sxy / sxx;
    let a = my - b * mx;
    let ss: f64 = x.iter().zip(y).map(|(p, q)| (q - a - b * p).powi(2)).sum();
    (a, b, (ss / (n - 2.0) / sxx).sqrt())
}

/// The state the physics published last at or before `at` (within 2 ms).
fn state_at(states: &[TruthSample], at: Instant) -> Option<&TruthSample> {
    let i = states.partition_point(|s| s.state.at.is_some_and(|a| a <= at));
    let s = states.get(i.checked_sub(1)?)?;
    (at.saturating_duration_since(s.state.at?) < Duration::from_millis(2)).then_some(s)
}

/// ε's parts at each latch, g: the motor's torque over J, the ripple's, and the rest (friction,
/// disturbance, and the motor's lag inside the step), from the published states.
fn parts(ls: &[Latch], states: &[TruthSample], b: &Bench, ripple: &Ripple) -> [f64; 3] {
    let part = |k: usize| {
        move |l: &Latch| {
            let s = state_at(states, l.at?)?.state;
            let motor = s.motor_torque_nm / b.inertia;
            let rip = ripple.at(s.theta_rad) / b.inertia;
            let v = [motor, -rip, s.epsilon_rad_s2 - motor + rip][k];
            Some(b.gain_t * v)
        }
    };
    [
        d2_sd(ls, &part(0)),
        d2_sd(ls, &part(1)),
        d2_sd(ls, &part(2)),
    ]
}

/// The ripple torque of the bench (`[simulation.plant] ripple`), N·m.
struct Ripple(Vec<(f64, f64, f64)>);

impl Ripple {
    fn of(config_text: &str) -> Ripple {
        let t: toml::Table = config_text.parse().expect("the bench config");
        let list = t["simulation"]["plant"]["ripple"]
            .as_array()
            .cloned()
            .unwrap_or_default();
        let f = |v: &toml::Value, k: &str| {
            v[k].as_float()
                .or_else(|| v[k].as_integer().map(|i| i as f64))
                .unwrap_or(0.0)
        };
        Ripple(
            list.iter()
                .map(|h| (f(h, "amplitude_nm"), f(h, "harmonic"), f(h, "phase_rad")))
                .collect(),
        )
    }

    fn at(&self, theta: f64) -> f64 {
        self.0
            .iter()
            .map(|(a, n, p)| a * (n * theta + p).sin())
            .sum()
    }
}

/// What a level's readings say against the truth.
#[derive(Debug, Clone, Copy)]
struct Verdict {
    /// The readings less the ε they were made from: d2 scatter over σ·√6 (the noise law).
    noise: f64,
    /// The readings less the true ε at their instants: d2 scatter over σ·√6.
    against_truth: f64,
    /// The readings' gain against g·(true ε), and its standard error (`NaN` at rest).
    gain: (f64, f64),
}

/// Prints one level's figures and returns what they say.
fn report(level: f64, ls: &[Latch], states: &[TruthSample], b: &Bench, ripple: &Ripple) -> Verdict {
    let g = b.gain_t;
    let n = ls.len();
    let carried = ls.iter().filter(|l| l.ahead_ns > 0).count();
    let mut ahead: Vec<f64> = ls.iter().map(|l| l.ahead_ns as f64 * 1e-6).collect();
    ahead.sort_by(f64::total_cmp);
    let worst = ahead.last().copied().unwrap_or(0.0);
    let y = |l: &Latch| Some(l.tangential);
    let truth = |l: &Latch| Some(g * l.true_epsilon?);
    let latched = |l: &Latch| Some(g * l.epsilon);
    let noise = |l: &Latch| Some(l.tangential - g * l.epsilon);
    let err = |l: &Latch| Some(l.tangential - g * l.true_epsilon?);
    let stale = |l: &Latch| Some(g * (l.epsilon - l.true_epsilon?));
    let white = b.sigma_t * 6f64.sqrt();
    println!(
        "{level:>6} °/s: {n} latches, {carried} carried past the physics (worst {worst:.1} ms); white noise σ√6 = {white:.3e} g, quantisation q/√12 = {:.1e} g",
        b.lsb_t / 12f64.sqrt()
    );
    let row = |name: &str, f: &dyn Fn(&Latch) -> Option<f64>| {
        let (d, r) = (d2_sd(ls, f), fit_sd(ls, f));
        let robust = robust_sd(&d2(ls, f));
        println!(
            "  {name:<34} d2 sd {d:.3e} g ({:>5.2} × σ√6, robust {robust:.3e})   quadratic/40 ms residual sd {r:.3e} g",
            d / white
        );
        d
    };
    row("readings", &y);
    row("true ε at the latch (g)", &truth);
    row("ε the reading was made from (g)", &latched);
    let own = row("readings − that ε (the noise)", &noise);
    let against_truth = row("readings − true ε", &err);
    row("latched ε − true ε (carried)", &stale);
    let [m, r, rest] = parts(ls, states, b, ripple);
    println!("  ε's parts, d2 sd: motor torque/J {m:.3e} g, ripple/J {r:.3e} g, rest {rest:.3e} g");
    let pairs: Vec<(f64, f64)> = ls
        .iter()
        .filter_map(|l| Some((g * l.true_epsilon?, l.tangential)))
        .collect();
    let (x, yy): (Vec<f64>, Vec<f64>) = pairs.into_iter().unzip();
    let (a, slope, u) = line(&x, &yy);
    let cen: Vec<f64> = ls
        .iter()
        .filter_map(|l| Some(l.centripetal - b.gain_c * l.true_omega?.powi(2)))
        .collect();
    println!(
        "  readings against g·true ε: slope {slope:.4} ± {u:.4}, offset {a:.3e} g (b0 {:.1e}); centripetal − g·ω² sd {:.3e} g (σ {:.0e})",
        b.bias_t,
        sd(&cen),
        b.sigma_c
    );
    Verdict {
        noise: own / white,
        against_truth: against_truth / white,
        gain: (slope, u),
    }
}

/// A latch's readings as a TPDO's f32 fields carry them: both, as one reading alone (1e-7 g
/// steps, ~3e-5 g of noise) repeats many times in a run.
fn key(l: &Latch) -> (u32, u32) {
    key_of(l.tangential, l.centripetal)
}

fn key_of(t: f64, c: f64) -> (u32, u32) {
    ((t as f32).to_bits(), (c as f32).to_bits())
}

/// The accelerometer's TPDOs on the bench's bus, decoded as the service decodes them
/// (`ratebench_canopen::accel::AccelConfig`, the layout of the service's `[can.accelerometer]`),
/// against the readings latched: how many carry a latched pair of readings exactly (as f32).
fn check_tpdos(
    bus: &[ratebench_system_tests::BusFrame],
    ls: &[Latch],
    cfg: &ratebench_canopen::accel::AccelConfig,
) -> (usize, usize) {
    let latched: std::collections::HashSet<(u32, u32)> = ls.iter().map(key).collect();
    let mut n = 0;
    let mut matched = 0;
    for f in bus {
        if ratebench_canopen::standard_data_id(&f.frame) != Some(cfg.cob_id()) {
            continue;
        }
        if let Ok(Some(r)) = cfg.decode(&f.frame) {
            n += 1;
            if latched.contains(&key_of(r.tangential, r.centripetal)) {
                matched += 1;
            }
        }
    }
    (n, matched)
}

/// The tangential samples as the service received them (the recorded CAN log's accelerometer
/// TPDOs, decoded as the service decodes them, in their order of receipt) that carry the
/// readings of the latches `ls` (a level's): the standard deviation of their second
/// differences over TPDOs received 2 to 6 ms apart, and how many there were.
fn service_view(
    log: &[ratebench_system_tests::LoggedFrame],
    ls: &[Latch],
    cfg: &ratebench_canopen::accel::AccelConfig,
) -> (f64, usize) {
    let ours: std::collections::HashSet<(u32, u32)> = ls.iter().map(key).collect();
    let got: Vec<(u64, f64)> = log
        .iter()
        .filter(|f| !f.sent && ratebench_canopen::standard_data_id(&f.frame) == Some(cfg.cob_id()))
        .filter_map(|f| cfg.decode(&f.frame).ok().flatten().map(|r| (f.t_us, r)))
        .filter(|(_, r)| ours.contains(&key_of(r.tangential, r.centripetal)))
        .map(|(t, r)| (t, r.tangential))
        .collect();
    let ok = |a: u64, b: u64| (2000..6000).contains(&b.saturating_sub(a));
    let d: Vec<f64> = got
        .windows(3)
        .filter(|w| ok(w[0].0, w[1].0) && ok(w[1].0, w[2].0))
        .map(|w| w[2].1 - 2.0 * w[1].1 + w[0].1)
        .collect();
    (sd(&d), got.len())
}

/// The levels, °/s (0: at rest), and how long each is held, s.
const LEVELS: [f64; 4] = [0.0, 1.0, 10.0, 100.0];
const HOLD_S: f64 = 15.0;
/// The part of each hold analysed: after the ramp and the settling, before the next ramp.
const SETTLE_S: f64 = 4.0;

#[ignore = "a measurement (~75 s in real time): run with --ignored --nocapture"]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tangential_readings_against_the_true_acceleration() {
    let pending = collect_latches(Latch::of);
    let _x = exclusive().await;
    let dir = tempfile::tempdir().expect("temp dir");
    let rec = dir.path().join("rec");
    let mut options = SystemOptions::new(64);
    options.record = Some(rec.clone());
    let sys = System::start_running(options).await;
    let b = bench_of(&sys.config_text);
    let ripple = Ripple::of(&sys.config_text);
    println!("{b:?}");
    let done = Arc::new(Mutex::new(Vec::<Latch>::new()));
    let (p, d, h) = (pending.clone(), done.clone(), sys.bench.truth());
    let resolver = tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(500)).await;
            resolve(&p, &d, &h);
        }
    });
    let segments: Vec<String> = LEVELS
        .iter()
        .map(|r| {
            let accel = r.max(1.0);
            format!(r#"{{"kind":"ramp","rate":{r},"accel":{accel},"duration":{HOLD_S}}}"#)
        })
        .collect();
    let profile = format!(
        r#"{{"unit":"deg","segment":[{},{{"kind":"ramp","rate":0,"accel":100}}]}}"#,
        segments.join(",")
    );
    let (t0, _) = sys.post_profile(&profile).await.expect("POST /profile");
    tokio::time::sleep(Duration::from_secs_f64(HOLD_S * LEVELS.len() as f64 + 1.0)).await;
    resolve(&pending, &done, &sys.bench.truth());
    resolver.abort();
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let text = sys.config_text.clone();
    let stopped = sys.stop(Duration::from_secs(30)).await.expect("stop");
    let cfg = accel_config(&text, stopped.config_dir.path());
    assert_eq!(stopped.report.quick_stops, 0, "a quick stop");
    let all = done.lock().unwrap().clone();
    println!("load {}; {} latches", load.trim(), all.len());
    let (n, matched) = check_tpdos(&stopped.bus, &all, &cfg);
    println!("accelerometer TPDOs on the bus: {n}, {matched} carrying a latched reading exactly");
    let log = ratebench_system_tests::read_can_log(&rec.join("can-can0.log")).expect("CAN log");
    let mut states = stopped.truth.clone();
    states.sort_by_key(|s| s.state.at);
    let settle = Duration::from_secs_f64(SETTLE_S);
    let mut verdicts = Vec::new();
    for (k, level) in LEVELS.iter().enumerate() {
        let from = t0 + Duration::from_secs_f64(k as f64 * HOLD_S + SETTLE_S);
        let to = t0 + Duration::from_secs_f64((k + 1) as f64 * HOLD_S - 0.5);
        let ls: Vec<Latch> = all
            .iter()
            .filter(|l| l.at.is_some_and(|a| a >= from && a < to))
            .filter(|l| (l.omega - level * DEG_PER_S).abs() < 0.1 * level.max(0.1) * DEG_PER_S)
            .copied()
            .collect();
        if ls.len() < 500 {
            println!("{level} °/s: {} latches (too few)", ls.len());
            continue;
        }
        let v = report(*level, &ls, &states, &b, &ripple);
        verdicts.push((*level, v));
        let hold: Vec<Latch> = all
            .iter()
            .filter(|l| l.at.is_some_and(|a| a >= from - settle && a < to))
            .copied()
            .collect();
        let y = |l: &Latch| Some(l.tangential);
        let dh = d2(&hold, &y);
        println!(
            "  the whole hold, ramp's end and settling included: d2 sd {:.3e} g (robust {:.3e}), |d2| > 1e-3 g: {}",
            sd(&dh),
            robust_sd(&dh),
            dh.iter().filter(|v| v.abs() > 1e-3).count()
        );
        let (d, n) = service_view(&log, &ls, &cfg);
        println!(
            "  as the service received them: {n} TPDOs, d2 sd {d:.3e} g over those 2-6 ms apart"
        );
    }
    judge(&verdicts);
}

/// The accelerometer follows the true ε within its noise at every level: the readings less
/// the ε they were made from scatter as the noise law (d2 within 0.9-1.1 × σ·√6), the
/// readings less the true ε at their instants hardly more (at most 1.15 × σ·√6: a few latches
/// carried past a late physics; 1.23-1.38 when every latch was, before the physics stepped
/// ahead), and their gain against the truth is 1 within 3 standard errors (or 0.03).
fn judge(verdicts: &[(f64, Verdict)]) {
    assert_eq!(
        verdicts.len(),
        LEVELS.len(),
        "a level without enough latches"
    );
    let mut bad = Vec::new();
    for (level, v) in verdicts {
        if !(0.9..=1.1).contains(&v.noise) {
            bad.push(format!(
                "{level} °/s: the noise's d2 is {:.2} × σ√6",
                v.noise
            ));
        }
        if v.against_truth > 1.15 {
            bad.push(format!(
                "{level} °/s: the readings less the true ε scatter {:.2} × σ√6",
                v.against_truth
            ));
        }
        let (g, u) = v.gain;
        if *level > 0.0 && (g - 1.0).abs() > (3.0 * u).max(0.03) {
            bad.push(format!(
                "{level} °/s: gain {g:.4} ± {u:.4} against the truth"
            ));
        }
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

/// The service's accelerometer layout, as the virtual bench configured it (`dir`: the folder
/// of the bench's files).
fn accel_config(config_text: &str, dir: &std::path::Path) -> ratebench_canopen::accel::AccelConfig {
    let bench = ratebench_core::BenchConfig::from_toml(config_text, "(virtual bench)", dir)
        .expect("the bench config");
    let settings = ratebench_service::config::Settings::from_bench(bench).expect("the settings");
    settings
        .service
        .can
        .and_then(|c| c.accelerometer)
        .expect("an accelerometer node")
}
