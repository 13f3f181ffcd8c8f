//! `ratebench allan` on a turning table: the motion is detected and refused (or warned about),
//! and `--residual` gives the gyro's own noise, checked against the same gyro at rest and against
//! an independent computation with `allantools` (`pip install allantools`; SKIPPED without it,
//! a failure with RATEBENCH_REQUIRE_TOOLS=1).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn examples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../simulator/examples")
}

fn ratebench(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_ratebench"))
        .args(args)
        .output()
        .unwrap()
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// Simulates the example bench for 20 s on `profile` (a file in `dir`, or the example's).
fn simulate(dir: &Path, profile: &Path, seed: u32, name: &str) -> PathBuf {
    let out = dir.join(name);
    let o = ratebench(&[
        "simulate",
        "--config",
        examples().join("bench.toml").to_str().unwrap(),
        "--profile",
        profile.to_str().unwrap(),
        "--duration",
        "20",
        "--seed",
        &seed.to_string(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{:?}", text(&o));
    out
}

fn still_profile(dir: &Path) -> PathBuf {
    let p = dir.join("still.toml");
    std::fs::write(
        &p,
        "unit = \"deg\"\n[[segment]]\nkind = \"hold\"\nduration = 60.0\n",
    )
    .unwrap();
    p
}

fn allan(input: &Path, extra: &[&str]) -> Output {
    let bench = examples().join("bench.toml");
    let mut args = vec![
        "allan",
        "--config",
        bench.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    ratebench(&args)
}

/// `(tau, adev)` rows of the printed table, and the angle random walk.
fn parse(stdout: &str) -> (Vec<(f64, f64)>, f64) {
    let mut pts = Vec::new();
    let mut arw = f64::NAN;
    for l in stdout.lines() {
        let f: Vec<&str> = l.split_whitespace().collect();
        if f.len() == 4
            && let (Ok(_), Ok(t), Ok(a)) = (f[0].parse::<u64>(), f[1].parse(), f[2].parse())
        {
            pts.push((t, a));
        }
        if l.starts_with("angle random walk") {
            arw = l
                .split(": ")
                .nth(1)
                .unwrap()
                .split(' ')
                .next()
                .unwrap()
                .parse()
                .unwrap();
        }
    }
    (pts, arw)
}

#[test]
fn a_moving_file_is_refused_and_the_residual_is_the_sensor_noise() {
    let dir = tempfile::tempdir().unwrap();
    let moving = simulate(dir.path(), &examples().join("profile.toml"), 3, "move.csv");
    let still = simulate(dir.path(), &still_profile(dir.path()), 4, "still.csv");

    // Moving, plain: refused, naming the reason and the way out.
    let o = allan(&moving, &[]);
    let (out, err) = text(&o);
    assert!(!o.status.success(), "{out}");
    assert!(
        err.contains("the table moves") && err.contains("--residual"),
        "{err}"
    );
    assert!(err.contains("omega_true"), "{err}");
    // With --allow-motion: computed with a warning, and it is the motion's deviation.
    let o = allan(&moving, &["--allow-motion"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("WARN") && err.contains("the table moves"),
        "{err}"
    );
    assert!(out.contains("MOVING"), "{out}");
    let (motion_pts, _) = parse(&out);
    // The still file: no refusal, no warning, the unit is printed.
    let o = allan(&still, &[]);
    let (still_out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("moves"), "{err}");
    assert!(still_out.contains("adev deg/h"), "{still_out}");
    let (still_pts, still_arw) = parse(&still_out);
    // The residual of the moving file.
    let o = allan(&moving, &["--residual"]);
    let (res_out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(res_out.contains("residual against omega_true"), "{res_out}");
    let (res_pts, res_arw) = parse(&res_out);

    // The example gyro: white noise 0.5 deg/h per 1 kHz sample, so ARW = 0.5·sqrt(1e-3) =
    // 0.0158 deg/h·sqrt(s). The ARW is fitted over ~20 000 samples' worth of short-tau points:
    // its relative scatter between seeds is ~1 %, so 10 % is a loose but failing bound (the
    // motion's curve is 100 times higher).
    let arw_true = 0.5 * 1e-3f64.sqrt();
    for (name, arw) in [("still", still_arw), ("residual", res_arw)] {
        assert!(
            (arw / arw_true - 1.0).abs() < 0.10,
            "{name}: ARW {arw}, expected {arw_true}"
        );
    }
    assert!(
        (res_arw / still_arw - 1.0).abs() < 0.10,
        "{res_arw} vs {still_arw}"
    );
    // Point by point up to tau = 1 s (at least 19 000 terms each): residual and still within
    // 15 %, and the motion's curve far above both at tau = 1 s.
    let at = |pts: &[(f64, f64)], tau: f64| {
        pts.iter()
            .find(|p| (p.0 / tau - 1.0).abs() < 0.01)
            .unwrap_or_else(|| panic!("no tau {tau} in {pts:?}"))
            .1
    };
    for tau in [0.001, 0.008, 0.064, 0.512] {
        let (r, s) = (at(&res_pts, tau), at(&still_pts, tau));
        assert!(
            (r / s - 1.0).abs() < 0.15,
            "tau {tau}: residual {r}, still {s}"
        );
    }
    assert!(at(&motion_pts, 1.024) > 100.0 * at(&res_pts, 1.024));
}

fn require_tools() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

#[test]
fn the_residual_matches_allantools() {
    let ok = Command::new("python3")
        .args(["-c", "import allantools"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            !require_tools(),
            "allantools not installed (python3 -m pip install allantools) and RATEBENCH_REQUIRE_TOOLS=1"
        );
        eprintln!("SKIPPED: allantools not installed (python3 -m pip install allantools)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let moving = simulate(dir.path(), &examples().join("profile.toml"), 5, "move.csv");
    let o = allan(&moving, &["--residual"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let (pts, _) = parse(&out);
    assert!(pts.len() >= 10, "{out}");
    // Independently: the residual from the CSV (gyro − M_g·omega_true in deg/h, M_g = 1.00003
    // from the example bench), rate data at tau0 from the time span, allantools' oadev.
    let script = format!(
        "import csv, math, allantools\n\
         rows = list(csv.DictReader(open(r'{}')))\n\
         t = [float(r['t']) for r in rows]\n\
         y = [float(r['gyro']) - 1.00003 * float(r['omega_true']) * 180 / math.pi * 3600 for r in rows]\n\
         tau0 = (t[-1] - t[0]) / (len(t) - 1) / 1.000001\n\
         ms = [2 ** k for k in range(20) if 2 ** (k + 1) <= len(y)]\n\
         taus, ad, _, _ = allantools.oadev(y, rate=1 / tau0, data_type='freq', taus=[m * tau0 for m in ms])\n\
         for a, b in zip(taus, ad): print(a, b)\n",
        moving.display()
    );
    let py = Command::new("python3")
        .args(["-c", &script])
        .output()
        .unwrap();
    assert!(
        py.status.success(),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let theirs: Vec<(f64, f64)> = String::from_utf8_lossy(&py.stdout)
        .lines()
        .map(|l| {
            let mut f = l.split_whitespace().map(|v| v.parse::<f64>().unwrap());
            (f.next().unwrap(), f.next().unwrap())
        })
        .collect();
    let mut compared = 0;
    for (t, a) in &pts {
        if let Some((_, b)) = theirs.iter().find(|p| (p.0 / t - 1.0).abs() < 1e-6) {
            // Same estimator on the same numbers: the printed 7 digits.
            assert!(
                (a / b - 1.0).abs() < 1e-5,
                "tau {t}: ours {a}, allantools {b}"
            );
            compared += 1;
        }
    }
    assert!(
        compared >= 10,
        "compared {compared}: ours {pts:?}, theirs {theirs:?}"
    );
}
