//! One bad sample in one channel (issue 14): whatever it holds, the fused rate of every window
//! stays within 3 u of the fused rate without it, or the window has no fused rate and says why.
//! The data are the simulator's (the example bench, a ramp to 10 °/s at 20 °/s², then a hold),
//! the bad sample put mid-window in the ramp and in the hold, and on a window's first row.
//! Every bad value but a missing one and a sign flip (which may be small) must be counted.

use std::path::Path;

use ratebench_core::profile::Profile;
use ratebench_core::samples::read_samples;
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{ChannelStatus, Method, Rejections, WindowEstimate, build, run_windows};
use ratebench_sim::{SimConfig, run_profile};

const PROFILE: &str = r#"
unit = "deg"
[[segment]]
kind = "ramp"
rate = 10.0
accel = 20.0
duration = 3.0
"#;

fn bench() -> BenchConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../simulator/examples/bench.toml");
    BenchConfig::load(&path).unwrap()
}

/// 2 s of the example bench following [`PROFILE`].
fn simulated(bench: &BenchConfig) -> Vec<SampleRow> {
    let sim = SimConfig::from_section(&bench.file, bench.simulation.as_ref()).unwrap();
    let profile = Profile::from_toml(PROFILE, "profile.toml").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("samples.csv");
    let file = std::fs::File::create(&path).unwrap();
    run_profile(bench, &sim, profile, 2.0, 11, file, "samples.csv").unwrap();
    read_samples(&path).unwrap()
}

#[derive(Debug, Clone, Copy)]
enum Bad {
    Missing,
    Huge,
    F32Max,
    NotANumber,
    SignFlip,
    /// The value at the row repeated over the next 50 rows.
    Stuck50,
}

const KINDS: [Bad; 6] = [
    Bad::Missing,
    Bad::Huge,
    Bad::F32Max,
    Bad::NotANumber,
    Bad::SignFlip,
    Bad::Stuck50,
];

fn slot(r: &mut SampleRow, c: Channel) -> &mut Option<f64> {
    match c {
        Channel::Gyro => &mut r.gyro,
        Channel::Tangential => &mut r.accel_tangential,
        Channel::Centripetal => &mut r.accel_centripetal,
        Channel::Encoder => &mut r.encoder,
    }
}

/// `(with the bad sample, the reference without it)`.
fn corrupt(
    rows: &[SampleRow],
    c: Channel,
    at: usize,
    bad: Bad,
) -> (Vec<SampleRow>, Vec<SampleRow>) {
    let mut with = rows.to_vec();
    let mut without = rows.to_vec();
    let v = slot(&mut with[at], c).unwrap();
    match bad {
        Bad::Missing => {
            // The reference is the sample present; the bad case lacks it.
            *slot(&mut with[at], c) = None;
        }
        Bad::Huge | Bad::F32Max | Bad::NotANumber | Bad::SignFlip => {
            *slot(&mut with[at], c) = Some(match bad {
                Bad::Huge => 1e308,
                Bad::F32Max => f64::from(f32::MAX),
                Bad::NotANumber => f64::NAN,
                _ => -v,
            });
            *slot(&mut without[at], c) = None;
        }
        Bad::Stuck50 => {
            for k in at + 1..=at + 50 {
                *slot(&mut with[k], c) = Some(v);
                *slot(&mut without[k], c) = None;
            }
        }
    }
    (with, without)
}

fn run(bench: &BenchConfig, rows: &[SampleRow]) -> (Vec<WindowEstimate>, Rejections) {
    let mut est = build(Method::Ml, bench).unwrap();
    let out = run_windows(est.as_mut(), rows, bench.window_s);
    (out, est.rejections())
}

#[test]
fn one_bad_sample_in_any_channel_cannot_carry_the_fused_rate() {
    let bench = bench();
    let rows = simulated(&bench);
    // Mid-window in the ramp (0.25 s) and in the hold (1.25 s); a window's first row (1.401 s).
    let places = [249usize, 1249, 1400];
    let mut failures = Vec::new();
    let mut checked = 0;
    for c in Channel::ALL {
        for at in places {
            for bad in KINDS {
                let (with, without) = corrupt(&rows, c, at, bad);
                let (got, rej) = run(&bench, &with);
                let (want, rej_ref) = run(&bench, &without);
                let refused = rej.total(c) > rej_ref.total(c);
                // A sign flip of a value near zero (the tangential accelerometer in the hold
                // reads little more than its bias) can fall below the spike threshold: it
                // then changes the rate by less than the rule allows, uncounted.
                if !matches!(bad, Bad::Missing | Bad::SignFlip) && !refused {
                    failures.push(format!("{c} {bad:?} at row {at}: not counted ({rej:?})"));
                }
                for (g, w) in got.iter().zip(&want) {
                    checked += 1;
                    match (g.fused, w.fused) {
                        (Some(g_f), Some(w_f)) => {
                            let z = (g_f.omega - w_f.omega) / g_f.u;
                            if z.is_nan() || z.abs() > 3.0 {
                                failures.push(format!(
                                    "{c} {bad:?} at row {at}, window {:.3} s: {:.9e} ± {:.2e} \
                                     against {:.9e} without it ({z:.1} u)",
                                    g.t_start, g_f.omega, g_f.u, w_f.omega
                                ));
                            }
                        }
                        (None, _) => {
                            let says = g.channels.iter().flatten().any(|r| {
                                matches!(&r.status, ChannelStatus::Rejected(why) if !why.is_empty())
                            });
                            if !says {
                                failures.push(format!(
                                    "{c} {bad:?} at row {at}, window {:.3} s: no estimate and \
                                     no reason",
                                    g.t_start
                                ));
                            }
                        }
                        (Some(_), None) => {}
                    }
                }
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {checked} windows:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn a_value_beyond_the_range_is_refused_at_input_and_counted() {
    let mut bench = bench();
    // The gyro reads °/h: 1000 °/s of full scale.
    bench.channels.gyro.as_mut().unwrap().range = Some(3.6e6);
    let rows = simulated(&bench);
    let (with, _) = corrupt(&rows, Channel::Gyro, 1249, Bad::F32Max);
    let (_, rej) = run(&bench, &with);
    assert_eq!(rej.out_of_range[Channel::Gyro.index()], 1, "{rej:?}");
    assert_eq!(rej.spikes[Channel::Gyro.index()], 0, "{rej:?}");
    // Clean data: nothing refused but a window's rows.
    let (_, rej) = run(&bench, &rows);
    assert_eq!(rej.samples(Channel::Gyro), 0, "{rej:?}");
}
