//! The closed loop of `ratebench run --virtual`, in real time: the KVH IMU over its pty, the
//! encoder, accelerometer and drive nodes behind the virtual slcan adapter over its pty, the
//! `ml` estimator at 100 Hz on 10 ms windows, the rate loop at 1 kHz, the profile changed over
//! HTTP (`POST /profile`). The simulated TRUE rate (the bench's physics, not what ratebench
//! estimates) must follow the command.
//!
//! # Tolerances, and why
//!
//! The sensors are not what limits the tracking: the fused estimate over a 10 ms window is good
//! to ~1e-6 rad/s (the FOG's 0.5 °/h white noise per 1 kHz sample averages to 0.16 °/h ≈
//! 8e-7 rad/s over 10 samples; its 0.2 ± 0.05 °/h bias is 1e-6 rad/s; the encoder, at 1.5 µrad
//! over 10 ms, is ~100 times worse and weighs little). What limits it is how well the loop
//! (PI with kp = 7.5 N·m/(rad/s), ki = 25 N·m/rad on J = 0.5 kg·m²: crossover ~15 rad/s, from
//! `DEFAULT_SERVICE`) rejects the bench's disturbances: the rate error for a torque disturbance
//! of angular frequency ω is τ_d / |jωJ + kp + ki/(jω)|.
//!
//! - 10 °/s: the motor's cogging (32nd harmonic, 3 mN·m) is then at 0.89 Hz, where that
//!   divisor is 7.7 N·m/(rad/s): 3.9e-4 rad/s amplitude; the 64th (1 mN·m, 1.8 Hz) adds
//!   1.2e-4; the once-per-turn ripple, mains pick-up and torque noise add < 1e-5. With the
//!   ~15 ms delay of the estimate (half a window, half an update period, the slcan round trip)
//!   eroding the phase margin, expect a few 1e-4 rad/s RMS. Bound: RMS error < 2e-3 rad/s
//!   (1.1 % of the rate) and |mean error| < 1e-3 rad/s: 4 to 5 times the expected figure, which
//!   covers a loaded machine's late control cycles, and still fails a loop that is unstable,
//!   mis-scaled (a 1 % scale error alone is 1.7e-3), or tracking a wrong unit. (Measured over
//!   slcan: RMS 2.3e-4 to 6.3e-4 rad/s, |mean| up to 2.9e-4 rad/s.)
//! - 0.01 °/s (1.75e-4 rad/s): the cogging is then at 9e-4 Hz, quasi-static, and the integral
//!   cancels it (error τ_d·ω/ki ≈ 1e-6 rad/s); the estimate's bias (1e-6) and noise remain.
//!   Bound: |mean error| < 2e-5 rad/s (11 % of the rate: the sign and size of the rate are
//!   right, so the table neither sticks nor runs away) and RMS < 5e-5 rad/s, over 2 s: at this
//!   rate the table turns only 1.7e-4 rad a second, and one hold-up of the machine (stalls of
//!   tens of ms, seen in CI and in the loop benchmark at any priority) lets stiction take a
//!   visible share of that: a clean-clone CI run and a full local test run each measured
//!   −2.5e-5 over 1 s, where runs on a quiet machine give a few 1e-6.
//! - 0.5 Hz sinusoid of 10 °/s amplitude (peak acceleration 0.55 rad/s², under the 5 rad/s²
//!   limit, so the reference is not clipped): with the inertia feedforward the loop has little
//!   to correct; the closed loop's response at π rad/s (well inside the 15 rad/s bandwidth) is
//!   within 1 % in amplitude. The loop closes on the estimate, which lags the truth by half a
//!   window, up to an update period and the transport (10 to 20 ms), so the TRUE rate leads the
//!   command by that much: ω·τ = 0.03 to 0.06 rad (measured: +0.033 to +0.054 rad). Fitted over
//!   one whole period: amplitude within 3 %; phase from −0.03 to +0.11 rad (a lead of up to
//!   25 ms, ±0.03 rad for the loop's own phase), widened by the uncertainty of when the service
//!   took the profile (half the POST's round trip); offset < 1e-3 rad/s; residual < 3e-3 rad/s
//!   RMS: the cogging as at 10 °/s, and the two reversals per period, where the bearings'
//!   friction flips sign (0.04 N·m Coulomb, 0.06 N·m stiction to break away: an error of up to
//!   0.1/kp ≈ 1.3e-2 rad/s for the few ms the loop needs) (measured: 1.1e-3 to 1.6e-3).
//!
//! Settling: the loop's time constant is 1/15 s, so 1 s after each change is 15 of them; the
//! measurement windows then span 1 s (10 °/s), 2 s (0.01 °/s) and one full 2 s period
//! (sinusoid).

use std::time::{Duration, Instant};

use ratebench_system_tests::{
    DEG_PER_S, System, SystemOptions, TruthSample, exclusive, fit_sinusoid, mean_rms,
};

fn rates(samples: &[TruthSample]) -> Vec<f64> {
    samples.iter().map(|s| s.state.omega_rad_s).collect()
}

/// Holds the profile `json` for 1 s of settling, then returns the truth over the next
/// `span`.
async fn hold_and_measure(sys: &System, json: &str, span: Duration) -> Vec<TruthSample> {
    sys.post_profile(json).await.expect("POST /profile");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let from = Instant::now();
    tokio::time::sleep(span).await;
    sys.truth
        .measured(from, Instant::now(), 100)
        .unwrap_or_else(|e| panic!("{e}"))
}

async fn start_running() -> System {
    System::start_running(SystemOptions::new(20_261_213)).await
}

/// 10 °/s, checked against the bounds of the module docs.
async fn track_10_deg_per_s(sys: &System) {
    let target = 10.0 * DEG_PER_S;
    let got = hold_and_measure(
        sys,
        r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#,
        Duration::from_secs(1),
    )
    .await;
    let (mean, rms) = mean_rms(&rates(&got), target);
    println!(
        "10 deg/s: mean error {:.3e} rad/s, rms {:.3e} rad/s over {} steps",
        mean - target,
        rms,
        got.len()
    );
    assert!(
        (mean - target).abs() < 1e-3 && rms < 2e-3,
        "10 °/s: mean error {:.3e} rad/s (bound 1e-3), RMS error {rms:.3e} rad/s (bound 2e-3)",
        mean - target
    );
}

async fn no_quick_stop_and_stop(sys: System) {
    let quick_stops = sys
        .scrape()
        .await
        .expect("scrape")
        .sum("ratebench_quick_stops_total", &[]);
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    assert_eq!(quick_stops, 0.0, "quick stops during the run");
    assert!(stopped.report.drive_disabled, "{:?}", stopped.report);
}

/// 10 °/s, then a 0.5 Hz sinusoid of 10 °/s amplitude from phase 0.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_over_ptys_and_slcan_tracks_10_deg_per_s_then_a_0_5_hz_sinusoid() {
    let _x = exclusive().await;
    let sys = start_running().await;
    track_10_deg_per_s(&sys).await;

    let amplitude = 10.0 * DEG_PER_S;
    let w = std::f64::consts::TAU * 0.5;
    // From phase 0 the sinusoid starts at rate 0: a 10 °/s step down first, within the
    // acceleration limit (35 ms at 5 rad/s²), then 0.5 s more to settle before the measured
    // period.
    let (t0, rtt) = sys
        .post_profile(
            r#"{"unit":"deg","segment":[{"kind":"sinusoid","amplitude":10.0,"frequency_hz":0.5}]}"#,
        )
        .await
        .expect("POST /profile");
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let from = Instant::now();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let got = sys
        .truth
        .measured(from, Instant::now(), 200)
        .unwrap_or_else(|e| panic!("{e}"));
    // Time base: the physics' own clock (true_time_s), which a late test task does not shift,
    // put on the host's clock by the median of the receipt times' offsets from it (receipts
    // come late, rarely early: the median is the typical delivery, well under 1 ms).
    let mut offsets: Vec<f64> = got
        .iter()
        .map(|s| s.at.duration_since(t0).as_secs_f64() - s.state.true_time_s)
        .collect();
    offsets.sort_by(f64::total_cmp);
    let offset_to_host = offsets[offsets.len() / 2];
    let t: Vec<f64> = got
        .iter()
        .map(|s| s.state.true_time_s + offset_to_host)
        .collect();
    let (amp, phase, offset, resid) = fit_sinusoid(&t, &rates(&got), w);
    println!(
        "sinusoid: amplitude {amp:.5} rad/s (commanded {amplitude:.5}), phase {phase:.4} rad, offset {offset:.3e}, residual {resid:.3e}, POST round trip {rtt:?}"
    );
    let when = w * rtt.as_secs_f64() / 2.0;
    let (phase_min, phase_max) = (-0.03 - when, 0.11 + when);
    no_quick_stop_and_stop(sys).await;
    assert!(
        (amp / amplitude - 1.0).abs() < 0.03,
        "sinusoid amplitude {amp:.5} rad/s, commanded {amplitude:.5} (bound 3 %)"
    );
    assert!(
        phase > phase_min && phase < phase_max,
        "sinusoid phase {phase:.4} rad against the command (bounds {phase_min:.4} to {phase_max:.4})"
    );
    assert!(
        offset.abs() < 1e-3,
        "sinusoid offset {offset:.3e} rad/s (bound 1e-3)"
    );
    assert!(
        resid < 3e-3,
        "sinusoid residual {resid:.3e} rad/s RMS (bound 3e-3)"
    );
}

/// 10 °/s, then 0.01 °/s.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_over_ptys_and_slcan_holds_0_01_deg_per_s_after_10_deg_per_s() {
    let _x = exclusive().await;
    let sys = start_running().await;
    track_10_deg_per_s(&sys).await;
    let target = 0.01 * DEG_PER_S;
    let got = hold_and_measure(
        &sys,
        r#"{"unit":"deg","segment":[{"kind":"constant","rate":0.01}]}"#,
        Duration::from_secs(2),
    )
    .await;
    let (mean, rms) = mean_rms(&rates(&got), target);
    println!(
        "0.01 deg/s: mean error {:.3e} rad/s, rms {:.3e} rad/s",
        mean - target,
        rms
    );
    no_quick_stop_and_stop(sys).await;
    assert!(
        (mean - target).abs() < 2e-5 && rms < 5e-5,
        "0.01 °/s = {target:.3e} rad/s: mean error {:.3e} rad/s (bound 2e-5), RMS error {rms:.3e} rad/s (bound 5e-5)",
        mean - target
    );
}
