//! Faults on the virtual bench, with the service of `ratebench run --virtual` running the table
//! at 10 °/s: a sensor link that vanishes and comes back, every sensor link gone, a drive fault
//! with EMCY, and SIGTERM to the real `ratebench run --virtual` process.
//!
//! Timing is checked on the service's own clock, from its recording (`--record`): the CAN log
//! stamps every frame received and sent in µs since the run's epoch, `estimates.csv` every
//! window, `serial-kvh.cap` every serial read. "Within 2 control cycles" is then exact whatever
//! the machine's load does to the test's own tasks: the quick stop's send time minus the time
//! the trigger arose must be at most 2 periods (2 ms at 1 kHz), plus only the lateness of the
//! control thread itself around that moment, which the same log shows (the SYNCs it sends
//! every 4th cycle, 4 ms apart when on time).

use std::path::Path;
use std::time::{Duration, Instant};

use ratebench_canopen::cia402::{DriveState, controlword as cw};
use ratebench_system_tests::{
    DEG_PER_S, LoggedFrame, Scrape, System, SystemOptions, TEST_TIMEOUTS, controlword, exclusive,
    free_port, http, is_quick_stop, mean_rms, ratebench_binary, read_can_log, read_estimates,
    service_section, std_id, write_bench_files,
};

/// The control period of `DEFAULT_SERVICE` (1 kHz), µs.
const PERIOD_US: u64 = 1000;
/// The SYNC period (250 Hz), µs.
const SYNC_US: u64 = 4000;
/// The channel timeout of [`TEST_TIMEOUTS`], µs.
const CHANNEL_TIMEOUT_US: u64 = 1_000_000;
/// The estimate timeout of [`TEST_TIMEOUTS`], µs.
const ESTIMATE_TIMEOUT_US: u64 = 1_000_000;

async fn running_at_10_deg_per_s(options: SystemOptions) -> System {
    let sys = System::start_running(options).await;
    sys.post_profile(r#"{"unit":"deg","segment":[{"kind":"constant","rate":10.0}]}"#)
        .await
        .expect("POST /profile");
    // 15 loop time constants (module docs of system_loop.rs).
    tokio::time::sleep(Duration::from_secs(1)).await;
    sys
}

/// True rates over the last `span`.
fn recent_rates(sys: &System, span: Duration) -> Vec<f64> {
    let now = Instant::now();
    sys.truth
        .between(now - span, now)
        .iter()
        .map(|s| s.state.omega_rad_s)
        .collect()
}

/// The median uncertainty of the newest `n` certified windows (`GET /estimates`).
async fn median_recent_u(sys: &System, n: u64) -> f64 {
    let head = sys.get("/estimates?max=1").await.expect("GET /estimates");
    let newest = head.json().expect("json")["newest_seq"]
        .as_u64()
        .expect("newest_seq");
    let r = sys
        .get(&format!("/estimates?after={}", newest.saturating_sub(n)))
        .await
        .expect("GET /estimates");
    let mut u: Vec<f64> = r.json().expect("json")["windows"]
        .as_array()
        .expect("windows")
        .iter()
        .filter_map(|w| w["uncertainty_rad_s"].as_f64())
        .collect();
    assert!(!u.is_empty(), "no certified window in the last {n}");
    u.sort_by(f64::total_cmp);
    u[u.len() / 2]
}

fn state_is(s: &Scrape, channel: &str, state: &str) -> bool {
    s.get(
        "ratebench_channel_state",
        &[("channel", channel), ("state", state)],
    ) == Some(1.0)
}

/// The gyro's link (the KVH IMU's pty) vanishes for 2.5 s: the gyro goes stale and the rest
/// (encoder, accelerometers) carry the fusion, without a quick stop, the true rate within the
/// 10 °/s bounds of `system_loop.rs` widened by three times the uncertainty the service reports
/// without the gyro (see below); then the pty comes back, the service reopens it and the gyro
/// is fused again, with the weight it had (the FOG is ~100 times better than the encoder over a
/// window, so it carries nearly all of it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gyro_link_vanishes_fusion_goes_on_then_the_gyro_is_used_again() {
    let _x = exclusive().await;
    let rec = tempfile::tempdir().expect("temp dir");
    let mut options = SystemOptions::new(31);
    options.record = Some(rec.path().to_path_buf());
    // The bounds below are predicted from the bench's config, `time_jitter_s` included; the
    // encoder's own time uncertainty from each TPDO's round trip (on for the virtual bench)
    // follows the host's load, which no config predicts, so it is off here. Whether it is
    // honest against the truth is `system_honesty`'s live test.
    options
        .service
        .push("[can]\nencoder_time_u = \"off\"\n".into());
    let sys = running_at_10_deg_per_s(options).await;
    let before = sys.scrape().await.expect("scrape");
    assert!(
        state_is(&before, "gyro", "ok"),
        "gyro not ok before:\n{}",
        before.text
    );
    let w_before = before
        .get("ratebench_channel_weight_ratio", &[("channel", "gyro")])
        .unwrap_or(0.0);
    assert!(w_before > 0.5, "gyro weight {w_before} before the fault");
    let reconnects_before = before
        .get("ratebench_link_reconnects_total", &[("link", "kvh")])
        .unwrap_or(f64::NAN);

    let imu = sys
        .bench
        .faults()
        .imu
        .clone()
        .expect("the bench has an IMU");
    let vanished_at = Instant::now();
    imu.vanish(Duration::from_millis(2500));
    // The timeout (1 s) and a margin for a loaded machine.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    // One scrape shows the newest window only, which on a loaded machine may have been left
    // without a fused rate (a starved estimator with one sample a channel, or two channels at
    // odds); the next few windows are given the chance (30 ms apart), and the recording's
    // check below counts every window of the outage.
    let others_sum = |s: &Scrape| -> f64 {
        ["encoder", "tangential", "centripetal"]
            .iter()
            .map(|c| {
                s.get("ratebench_channel_weight_ratio", &[("channel", c)])
                    .unwrap_or(0.0)
            })
            .sum()
    };
    let mut during = sys.scrape().await.expect("scrape");
    let mut status = sys.status().await.expect("status");
    for _ in 0..10 {
        if (others_sum(&during) - 1.0).abs() < 1e-9 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(30)).await;
        during = sys.scrape().await.expect("scrape");
        status = sys.status().await.expect("status");
    }
    assert!(
        state_is(&during, "gyro", "stale"),
        "ratebench_channel_state{{channel=\"gyro\",state=\"stale\"}} is not 1 while the IMU is gone:\n{}",
        during.text
    );
    assert_eq!(status["channels"]["gyro"]["state"], "stale", "{status}");
    assert!(
        status["quick_stop"].is_null(),
        "quick stop {} while the IMU is gone: {status}",
        status["quick_stop"]
    );
    assert!(status["rate_rad_s"].is_number(), "no fused rate: {status}");
    // Without the gyro there is no fresh rate: the loop acts on the control windows (or, when
    // they are refused, on the certified windows), and says so.
    assert_ne!(status["rate_source"], "fresh", "{status}");
    let by_source = |s: &ratebench_system_tests::Scrape, source: &str| {
        s.get(
            "ratebench_control_cycles_by_source_total",
            &[("source", source)],
        )
        .unwrap_or(f64::NAN)
    };
    assert!(
        by_source(&before, "fresh") > 0.0,
        "no cycle on the fresh rate before the fault"
    );
    assert!(
        by_source(&during, "control_window") > by_source(&before, "control_window"),
        "no cycle on a control window while the gyro is gone:\n{}",
        during.text
    );
    assert_eq!(
        during.get("ratebench_channel_weight_ratio", &[("channel", "gyro")]),
        Some(0.0),
        "a stale gyro keeps a weight"
    );
    let others = others_sum(&during);
    assert!(
        (others - 1.0).abs() < 1e-9,
        "the other channels' weights sum to {others}, not 1: {}",
        ["gyro", "tangential", "centripetal", "encoder"]
            .iter()
            .map(|c| format!(
                "{c} {} {:?} w {:?}",
                status["channels"][c]["state"],
                status["channels"][c]["reason"],
                during.get("ratebench_channel_weight_ratio", &[("channel", c)])
            ))
            .collect::<Vec<_>>()
            .join("; ")
    );
    assert!(
        during.get(
            "ratebench_channel_rejections_total",
            &[("channel", "gyro"), ("reason", "stale")]
        ) >= Some(1.0),
        "the stale gyro is not counted"
    );
    let target = 10.0 * DEG_PER_S;
    let (mean, rms) = mean_rms(&recent_rates(&sys, Duration::from_millis(300)), target);
    let weights: Vec<String> = ["gyro", "tangential", "centripetal", "encoder"]
        .iter()
        .map(|c| {
            format!(
                "{c} {} {:.3}",
                status["channels"][c]["state"],
                during
                    .get("ratebench_channel_weight_ratio", &[("channel", c)])
                    .unwrap_or(f64::NAN)
            )
        })
        .collect();
    // Without the FOG the fused rate rests on the encoder over a 10 ms window, of a u the
    // bench's own config predicts (its angle error, quantisation and the time stamps' jitter
    // read as angle, `encoder_alone_u`), and on the tangential accelerometer's integral
    // re-anchored on the previous fused rate (its residual per-run bias accumulates until the
    // encoder's weight balances it). The true rate must then stay within the loop's own
    // tolerance at 10 °/s (1e-3 rad/s mean, 2e-3 RMS, as `system_loop.rs` holds it with every
    // sensor) plus three times the reported uncertainty (its median over the newest windows).
    // So that a degraded fusion cannot pass by claiming a larger u, that u is bounded by the
    // model, not by a number tied to one `time_jitter_s`: here by the encoder alone's predicted
    // u (a fusion that adds nothing to its one independent channel is no fusion), and window by
    // window from the recording (after the stop, below) by the weighted mean of the u of the
    // channels it used, whose encoder u must itself match the config's prediction.
    // The median over the windows of the span judged, not `/status`'s newest window alone: a
    // window the estimator got few samples for (a starved machine) rightly reports more.
    let u = median_recent_u(&sys, 30).await;
    let enc = encoder_alone_u(target);
    println!(
        "without the gyro: mean error {:.3e}, rms {rms:.3e} rad/s, reported uncertainty {u:.3e} \
         (encoder alone, from the config: {:.3e} to {:.3e}); channels {weights:?}",
        mean - target,
        enc.most_samples,
        enc.fewest_samples
    );
    assert!(
        u <= enc.fewest_samples,
        "without the gyro the service reports u = {u:.3e} rad/s, more than the encoder alone \
         would give ({:.3e} with its fewest samples a window, {enc:?})",
        enc.fewest_samples
    );
    assert!(
        (mean - target).abs() < 1e-3 + 3.0 * u && rms < 2e-3 + 3.0 * u,
        "without the gyro: mean error {:.3e} rad/s (bound 1e-3 + 3u = {:.3e}), RMS {rms:.3e} (bound {:.3e})",
        mean - target,
        1e-3 + 3.0 * u,
        2e-3 + 3.0 * u
    );

    // Back after 2.5 s; the service's back-off is at most 2 s after a few failures.
    let back = sys
        .wait_status(Duration::from_secs(5), |s| {
            s["channels"]["gyro"]["state"] == "ok"
                && s["channels"]["gyro"]["weight"].as_f64().unwrap_or(0.0) > 0.5
        })
        .await
        .expect("status");
    let after = sys.scrape().await.expect("scrape");
    let fresh_again = sys
        .wait_status(Duration::from_secs(2), |s| s["rate_source"] == "fresh")
        .await
        .expect("status");
    // The loop settles within about 0.1 s of the gyro's return (at idle); the 300 ms judged
    // start 0.5 s after the return was seen, so that they hold none of the outage's error
    // (under load the degraded loop is off by several 1e-3 rad/s until the gyro is back).
    tokio::time::sleep(Duration::from_millis(800)).await;
    let (mean, rms) = mean_rms(&recent_rates(&sys, Duration::from_millis(300)), target);
    let trace: Vec<String> = sys
        .truth
        .between(vanished_at, Instant::now())
        .chunks(100)
        .map(|c| {
            let rates: Vec<f64> = c.iter().map(|s| s.state.omega_rad_s).collect();
            let (m, _) = mean_rms(&rates, target);
            format!(
                "{:.2} s {:+.1e}",
                (c[0].at - vanished_at).as_secs_f64(),
                m - target
            )
        })
        .collect();
    println!("true rate's error by 100 steps from the fault: {trace:?}");
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    assert!(
        back.is_some(),
        "the gyro was not fused again within 5 s of the IMU's return"
    );
    assert!(state_is(&after, "gyro", "ok"), "{}", after.text);
    assert!(
        fresh_again.is_some(),
        "the loop did not act on the fresh rate again within 2 s of the gyro's return"
    );
    assert!(
        after.get("ratebench_link_reconnects_total", &[("link", "kvh")])
            >= Some(reconnects_before + 1.0),
        "the KVH link's reopening is not counted"
    );
    assert_eq!(after.sum("ratebench_quick_stops_total", &[]), 0.0);
    assert!(
        (mean - target).abs() < 1e-3 && rms < 2e-3,
        "after the gyro's return: mean error {:.3e}, RMS {rms:.3e}",
        mean - target
    );
    assert_eq!(stopped.report.quick_stops, 0);

    // Window by window, from the recording: the windows fused without the gyro.
    let rows = estimate_columns(&rec.path().join("estimates.csv"));
    let used = |r: &Row, c: &str| {
        r.get(&format!("weight_{c}")).is_some_and(|w| *w > 0.0)
            && r.get(&format!("u_{c}")).is_some_and(|u| u.is_finite())
    };
    // The outage: the longest run of windows without the gyro after it was first fused (a
    // window may miss the gyro now and then on a loaded machine: a run of one or two).
    let first = rows
        .iter()
        .position(|r| used(r, "gyro"))
        .expect("a window with the gyro");
    let span: Vec<&Row> = rows[first..]
        .split(|r| used(r, "gyro"))
        .max_by_key(|run| run.len())
        .map(|run| run.iter().collect())
        .unwrap_or_default();
    let outage: Vec<&Row> = span
        .iter()
        .copied()
        .filter(|r| r.contains_key("u_omega") && used(r, "encoder"))
        .collect();
    let unfused = span.iter().filter(|r| !r.contains_key("u_omega")).count();
    let odd_weights: Vec<f64> = span
        .iter()
        .filter(|r| r.contains_key("u_omega"))
        .map(|r| {
            ["tangential", "centripetal", "encoder"]
                .iter()
                .filter(|c| used(r, c))
                .map(|c| r[&format!("weight_{c}")])
                .sum::<f64>()
        })
        .filter(|w| (w - 1.0).abs() > 1e-9)
        .collect();
    println!(
        "the outage's {} windows: {unfused} without a fused rate, {} fused with the encoder",
        span.len(),
        outage.len()
    );
    assert!(
        odd_weights.is_empty(),
        "fused windows of the outage whose channels' weights do not sum to 1: {odd_weights:?}"
    );
    assert!(
        unfused * 10 <= span.len(),
        "{unfused} of the outage's {} windows without a fused rate",
        span.len()
    );
    let mut enc_u: Vec<f64> = outage.iter().map(|r| r["u_encoder"]).collect();
    let mut fused_u: Vec<f64> = outage.iter().map(|r| r["u_omega"]).collect();
    assert!(
        enc_u.len() >= 100,
        "{} windows fused without the gyro in a 2.5 s outage",
        enc_u.len()
    );
    // The fusion weighs the channels by the least-variance, non-negative weights under their
    // full covariance (the tangential channel carries the previous fused rate's errors and bias
    // sensitivities; `crates/estimator/src/methods/weights.rs`), and reports the u of that
    // combination. The best channel alone is one such combination, so the fused u cannot
    // exceed the best channel's; nor the weighted mean of the channels' u (|C_ij| <= u_i·u_j,
    // so Σ w_i w_j C_ij <= (Σ w_i u_i)²), whatever the correlations.
    let (mut worse, mut above_best, mut most_above) = (Vec::new(), 0usize, 1.0f64);
    let mut margins = Vec::new();
    for r in &outage {
        let (mut mean_u, mut best) = (0.0, f64::INFINITY);
        for c in ["tangential", "centripetal", "encoder"] {
            if used(r, c) {
                mean_u += r[&format!("weight_{c}")] * r[&format!("u_{c}")];
                best = best.min(r[&format!("u_{c}")]);
            }
        }
        let u = r["u_omega"];
        if mean_u / u > 1.0 + 1e-9 {
            margins.push(mean_u / u);
        }
        if u > best * (1.0 + 1e-9) {
            above_best += 1;
            most_above = most_above.max(u / best);
        }
        if u > mean_u * (1.0 + 1e-9) {
            worse.push(format!(
                "t_end {:.3}: fused u {u:.3e} > the channels' weighted mean u {mean_u:.3e}",
                r["t_end"]
            ));
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (enc_median, fused_median) = (median(&mut enc_u), median(&mut fused_u));
    let margin = if margins.is_empty() {
        f64::NAN
    } else {
        median(&mut margins)
    };
    println!(
        "recorded, {} windows without the gyro: median encoder u {enc_median:.3e} (predicted \
         {:.3e} to {:.3e} for {:.0} ms windows, angle error {:.3e} rad), median fused u \
         {fused_median:.3e}; fused u above its weighted mean channel u in {}, above its best \
         channel's in {above_best} (by up to {:.1} %); the weighted mean over the fused u, median \
         over the windows of several channels: {margin:.3}",
        outage.len(),
        enc.most_samples,
        enc.fewest_samples,
        enc.window_s * 1e3,
        enc.sigma_angle,
        worse.len(),
        (most_above - 1.0) * 100.0
    );
    assert!(
        worse.is_empty(),
        "the fused u is above the weighted mean of its channels' u: {worse:?}"
    );
    assert_eq!(
        above_best,
        0,
        "the fused u is above its best channel's in {above_best} windows (by up to {:.2} %)",
        (most_above - 1.0) * 100.0
    );
    // The independent check of the prediction: the encoder's own u, as the service reports it,
    // between the config's figures for its most and fewest samples a window (a fifth either
    // side: the ML fit's law is the mixture, not a Gaussian, and the last sample carried over).
    assert!(
        enc_median >= 0.8 * enc.most_samples && enc_median <= 1.2 * enc.fewest_samples,
        "the encoder's median u {enc_median:.3e} rad/s is not what the bench's config predicts \
         ({enc:?})"
    );
}

/// One row of a recording's `estimates.csv`, by column name (empty fields left out).
type Row = std::collections::HashMap<String, f64>;

/// A recording's `estimates.csv`, every row by column name.
fn estimate_columns(path: &Path) -> Vec<Row> {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("a header").split(',').collect();
    lines
        .filter(|l| l.split(',').count() == header.len())
        .map(|l| {
            header
                .iter()
                .zip(l.split(','))
                .filter_map(|(h, v)| Some((h.to_string(), v.parse::<f64>().ok()?)))
                .collect()
        })
        .collect()
}

/// The encoder alone's u over one of the service's windows at `omega` (rad/s), as the bench's
/// own config predicts it (`devices/bench.toml`, `[channels.encoder]`; the window from
/// `DEFAULT_SERVICE`'s `[estimator] rate_hz`; a TPDO every SYNC, [`SYNC_US`]).
#[derive(Debug, Clone, Copy)]
struct EncoderAlone {
    /// One angle's error, rad: `sqrt(σ_mix² + q²/12 + (ω·σ_t)²)`.
    sigma_angle: f64,
    /// The window, s.
    window_s: f64,
    /// The slope's u with the most samples a fit has: those of the window and the previous
    /// window's last (the estimator starts each fit there).
    most_samples: f64,
    /// ... with the fewest.
    fewest_samples: f64,
}

/// See [`EncoderAlone`]. The fit's slope on `k` samples `T` apart has variance
/// `σ²/Σ(t − t̄)²` (the quadratic's mean derivative on three samples is that slope; on more,
/// the tangential channel's ε constrains its curvature).
fn encoder_alone_u(omega: f64) -> EncoderAlone {
    let bench: toml::Table = ratebench_system_tests::BENCH_FILES
        .iter()
        .find(|(n, _)| *n == "bench.toml")
        .map(|(_, t)| t.parse().expect("bench.toml"))
        .expect("bench.toml among the bench files");
    let e = &bench["channels"]["encoder"];
    let num = |v: &toml::Value| {
        v.as_float()
            .or_else(|| v.as_integer().map(|i| i as f64))
            .expect("a number")
    };
    let q = std::f64::consts::TAU / num(&e["counts_per_turn"]);
    let (mut m1, mut m2) = (0.0, 0.0);
    for c in e["mixture"].as_array().expect("the encoder's mixture") {
        let (w, mu, s) = (num(&c["weight"]), num(&c["mean"]), num(&c["sigma"]));
        m1 += w * mu;
        m2 += w * (s * s + mu * mu);
    }
    let jitter = e.get("time_jitter_s").map_or(0.0, num);
    let sigma_angle = (m2 - m1 * m1 + q * q / 12.0 + (omega * jitter).powi(2)).sqrt();
    let service: toml::Table = ratebench_virtual::DEFAULT_SERVICE
        .parse()
        .expect("DEFAULT_SERVICE");
    let window_s = 1.0 / num(&service["estimator"]["rate_hz"]);
    let period = SYNC_US as f64 * 1e-6;
    // samples inside a window: floor or ceil of W/T; one more carried over
    let inside = window_s / period;
    let slope_u = |k: usize| {
        let mid = (k as f64 - 1.0) / 2.0;
        let sxx: f64 = (0..k).map(|i| ((i as f64 - mid) * period).powi(2)).sum();
        sigma_angle / sxx.sqrt()
    };
    EncoderAlone {
        sigma_angle,
        window_s,
        most_samples: slope_u(inside.ceil() as usize + 1),
        fewest_samples: slope_u((inside.floor() as usize).max(1) + 1),
    }
}

/// The control thread's lateness around `[from, to]`: the longest gap between the SYNCs it
/// sent, less the SYNC period (0 when on time).
fn lateness_us(log: &[LoggedFrame], from: u64, to: u64) -> u64 {
    let syncs: Vec<u64> = log
        .iter()
        .filter(|f| f.sent && std_id(&f.frame) == Some(0x080))
        .map(|f| f.t_us)
        .filter(|&t| t + 50_000 >= from && t <= to + 50_000)
        .collect();
    syncs
        .windows(2)
        .map(|w| w[1] - w[0])
        .max()
        .unwrap_or(0)
        .saturating_sub(SYNC_US)
}

fn sent_cw(f: &LoggedFrame) -> Option<u16> {
    if f.sent { controlword(&f.frame) } else { None }
}

/// The last serial read of the recording before `before`, µs.
fn last_serial_read(path: &Path, before: u64) -> u64 {
    let text = std::fs::read_to_string(path).expect("the serial capture");
    text.lines()
        .filter_map(|l| l.split_once(' '))
        .filter(|(_, rest)| *rest != "reopen")
        .filter_map(|(t, _)| t.parse::<u64>().ok())
        .filter(|&t| t < before)
        .max()
        .expect("serial reads before the quick stop")
}

/// Every sensor link vanishes (the KVH's pty, the encoder and accelerometer nodes; the drive
/// and the CAN adapter stay, so the command can still reach the drive): the service has no
/// fused estimate any more and commands quick stop within 2 control cycles of that; the drive
/// receives controlword quick stop and brakes the table; `ratebench_quick_stops_total` counts
/// it once, with reason `no_estimate`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_sensor_link_gone_quick_stop_within_2_control_cycles() {
    let _x = exclusive().await;
    let rec = tempfile::tempdir().expect("temp dir");
    let mut options = SystemOptions::new(32);
    options.record = Some(rec.path().to_path_buf());
    let sys = running_at_10_deg_per_s(options).await;
    let faults = sys.bench.faults().clone();
    for dev in ["imu", "encoder", "accelerometer"] {
        faults
            .get(dev)
            .unwrap_or_else(|| panic!("the bench has no {dev}"))
            .vanish(Duration::from_secs(6));
    }
    let stopped_status = sys
        .wait_status(Duration::from_secs(5), |s| s["quick_stop"] == "no_estimate")
        .await
        .expect("status");
    // The drive's quick stop (1 N·m on 0.5 kg·m²) takes the table from 0.17 rad/s to rest in
    // ~90 ms.
    let at_rest = sys
        .bench
        .wait_until(Duration::from_secs(2), |t| {
            t.omega_rad_s.abs() < 1e-4
                && matches!(
                    t.drive_state,
                    Some(DriveState::QuickStopActive | DriveState::SwitchOnDisabled)
                )
        })
        .await;
    let metrics = sys.scrape().await.expect("scrape");
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    assert!(
        stopped_status.is_some(),
        "/status never showed quick_stop = no_estimate"
    );
    assert!(
        at_rest.is_some(),
        "the table was not braked to rest by the drive's quick stop: {:?}",
        stopped.last
    );
    assert_eq!(
        metrics.get("ratebench_quick_stops_total", &[("reason", "no_estimate")]),
        Some(1.0),
        "{}",
        metrics.text
    );
    assert_eq!(metrics.sum("ratebench_quick_stops_total", &[]), 1.0);
    assert!(
        stopped
            .truth
            .iter()
            .any(|s| s.state.drive_state == Some(DriveState::QuickStopActive)),
        "the drive never entered quick stop active"
    );
    // What the drive received: a quick stop controlword on the bench's bus.
    let bus = &stopped.bus;
    assert!(
        bus.iter()
            .filter_map(|f| controlword(&f.frame))
            .any(is_quick_stop),
        "no quick-stop controlword reached the drive's bus"
    );

    // Timing, on the service's clock.
    let log = read_can_log(&rec.path().join("can-can0.log")).expect("CAN log");
    let est = read_estimates(&rec.path().join("estimates.csv")).expect("estimates");
    let t_q = log
        .iter()
        .find(|f| sent_cw(f).is_some_and(is_quick_stop))
        .map(|f| f.t_us)
        .expect("a quick stop sent in the CAN log");
    let last_rx = |id: u16| {
        log.iter()
            .filter(|f| !f.sent && std_id(&f.frame) == Some(id) && f.t_us < t_q)
            .map(|f| f.t_us)
            .max()
            .unwrap_or_else(|| panic!("no frame {id:#x} received before the quick stop"))
    };
    let last_gyro = last_serial_read(&rec.path().join("serial-kvh.cap"), t_q);
    let last_sample = [last_gyro, last_rx(0x185), last_rx(0x186)];
    // No channel fresh: every channel's last sample older than its timeout.
    let t_stale = last_sample.iter().max().copied().unwrap_or(0) + CHANNEL_TIMEOUT_US;
    // Or the newest fused estimate older than the estimate timeout (the service keeps the last
    // one while windows come out empty).
    let t_old = est
        .iter()
        .filter(|r| r.omega.is_some() && r.t_end * 1e6 < t_q as f64)
        .map(|r| (r.t_end * 1e6).round() as u64)
        .max()
        .expect("a fused estimate before the quick stop")
        + ESTIMATE_TIMEOUT_US;
    let t_trigger = t_stale.min(t_old);
    // The service times a CAN sample by the SYNC it answers (moved later by part of its round
    // trip), not by its receipt: its channel can go stale up to a round trip before the
    // receipt-timed trigger. So the earliest trigger takes each TPDO's last SYNC sent before it.
    let sync_before = |t: u64| {
        log.iter()
            .filter(|f| f.sent && std_id(&f.frame) == Some(0x080) && f.t_us <= t)
            .map(|f| f.t_us)
            .max()
            .unwrap_or(t)
    };
    let earliest_sample = [
        last_gyro,
        sync_before(last_sample[1]),
        sync_before(last_sample[2]),
    ];
    let t_earliest =
        (earliest_sample.iter().max().copied().unwrap_or(0) + CHANNEL_TIMEOUT_US).min(t_old);
    let late = lateness_us(&log, t_trigger, t_q);
    println!(
        "last samples {last_sample:?} µs (their SYNCs {earliest_sample:?}), no channel fresh from {t_stale} (at the earliest {t_earliest}), newest estimate too old from {t_old}, quick stop sent {t_q}: {} µs after the trigger (control thread up to {late} µs late)",
        t_q as i64 - t_trigger as i64
    );
    assert!(
        t_q + PERIOD_US >= t_earliest,
        "the quick stop went out at {t_q} µs, before its earliest trigger at {t_earliest} µs \
         (the CAN samples timed by their SYNC)"
    );
    assert!(
        t_q <= t_trigger + 2 * PERIOD_US + late,
        "the quick stop went out {} µs after its trigger (bound: 2 cycles = {} µs, + {late} µs the control thread ran late)",
        t_q - t_trigger,
        2 * PERIOD_US
    );
}

/// The drive raises a fault (EMCY 0x2310, overcurrent): the service commands quick stop (or,
/// the drive being in fault already, disable voltage: it no longer asks for operation) within 2
/// control cycles of hearing of it, and reports the fault in `/status` and the metrics.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn drive_fault_with_emcy_quick_stop_and_fault_reported() {
    let _x = exclusive().await;
    let rec = tempfile::tempdir().expect("temp dir");
    let mut options = SystemOptions::new(33);
    options.record = Some(rec.path().to_path_buf());
    let sys = running_at_10_deg_per_s(options).await;
    sys.bench
        .faults()
        .drive
        .clone()
        .expect("the bench has a drive")
        .raise_fault(0x2310)
        .expect("raise a drive fault");
    let reported = sys
        .wait_status(Duration::from_secs(3), |s| {
            s["drive_state"] == "fault"
                && (s["quick_stop"] == "emcy" || s["quick_stop"] == "drive_fault")
        })
        .await
        .expect("status");
    let metrics = sys.scrape().await.expect("scrape");
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    let status = reported.unwrap_or_else(|| panic!("/status never reported the drive fault"));
    let reason = status["quick_stop"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    assert_eq!(
        metrics.get("ratebench_drive_state", &[("state", "fault")]),
        Some(1.0),
        "{}",
        metrics.text
    );
    assert_eq!(
        metrics.get("ratebench_quick_stops_total", &[("reason", &reason)]),
        Some(1.0),
        "{}",
        metrics.text
    );
    assert_eq!(metrics.sum("ratebench_quick_stops_total", &[]), 1.0);
    assert!(stopped.report.quick_stops >= 1);

    let log = read_can_log(&rec.path().join("can-can0.log")).expect("CAN log");
    let t_emcy = log
        .iter()
        .find(|f| {
            !f.sent
                && std_id(&f.frame) == Some(0x081)
                && embedded_can::Frame::data(&f.frame).get(..2) != Some(&[0, 0][..])
        })
        .map(|f| f.t_us)
        .expect("the drive's EMCY in the CAN log");
    let t_fault = log
        .iter()
        .find(|f| {
            !f.sent
                && std_id(&f.frame) == Some(0x181)
                && embedded_can::Frame::data(&f.frame)
                    .get(..2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .and_then(|sw| DriveState::from_statusword(sw).ok())
                    .is_some_and(|s| {
                        matches!(s, DriveState::Fault | DriveState::FaultReactionActive)
                    })
        })
        .map(|f| f.t_us)
        .unwrap_or(u64::MAX);
    let t_trigger = t_emcy.min(t_fault);
    // The first controlword that no longer asks for operation. (A frame stamped just after the
    // EMCY's receipt may still be 0x0F: its cycle began before the reader handed the EMCY on.)
    let (t_cmd, cw_first) = log
        .iter()
        .filter(|f| f.t_us >= t_trigger)
        .find_map(|f| {
            sent_cw(f)
                .filter(|&c| c != cw::ENABLE_OPERATION)
                .map(|c| (f.t_us, c))
        })
        .expect("a controlword other than enable operation after the fault");
    let late = lateness_us(&log, t_trigger, t_cmd);
    println!(
        "EMCY at {t_emcy} µs, fault statusword at {t_fault} µs, controlword {cw_first:#06x} at {t_cmd} µs (control thread up to {late} µs late)"
    );
    assert!(
        cw_first == cw::QUICK_STOP || cw_first == cw::DISABLE_VOLTAGE,
        "after the fault the drive was sent {cw_first:#06x}, not quick stop (0x02) or disable voltage (0x00)"
    );
    assert!(
        t_cmd <= t_trigger + 2 * PERIOD_US + late,
        "the drive was told to stop {} µs after the fault arrived (bound: 2 cycles = {} µs, + {late} µs late)",
        t_cmd - t_trigger,
        2 * PERIOD_US
    );
}

/// Recovery from a drive fault without a restart: the drive raises a fault (EMCY 0x2310); a
/// profile is refused naming it; `POST /reset` is refused while the table coasts or while the
/// fault's cause holds (the fault reset is sent, the drive stays in fault: 409 naming the
/// error); once the cause is gone (EMCY 0x0000), `POST /reset` sends the fault reset, the drive
/// leaves fault, the latch clears, and a new profile runs at its rate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_fault_is_cleared_by_post_reset_and_a_new_profile_runs() {
    let _x = exclusive().await;
    let sys = running_at_10_deg_per_s(SystemOptions::new(35)).await;
    let drive = sys
        .bench
        .faults()
        .drive
        .clone()
        .expect("the bench has a drive");
    drive.raise_fault(0x2310).expect("raise a drive fault");
    let faulted = sys
        .wait_status(Duration::from_secs(3), |s| {
            s["drive_state"] == "fault" && s["drive_error"]["code"] == "0x2310"
        })
        .await
        .expect("status")
        .unwrap_or_else(|| panic!("/status never showed the fault and its error code"));
    assert!(faulted["quick_stop"].is_string(), "{faulted}");
    // A profile during the fault: 409 naming the drive's error.
    let r = sys
        .post(
            "/profile",
            r#"{"unit":"deg","segment":[{"kind":"constant","rate":5.0}]}"#,
        )
        .await
        .expect("POST /profile");
    assert_eq!(r.status, 409, "{}", r.body);
    assert!(r.body.contains("0x2310"), "{}", r.body);
    // At once, the table still coasting from 10 °/s (or, stopped already, the fault's cause
    // still there): refused.
    let r = sys.post("/reset", "").await.expect("POST /reset");
    assert_eq!(r.status, 409, "{}", r.body);
    assert!(
        r.body.contains("not at rest") || r.body.contains("stays in fault"),
        "{}",
        r.body
    );
    let rest = sys
        .wait_status(Duration::from_secs(10), |s| {
            s["rate_rad_s"].as_f64().is_some_and(|w| w.abs() < 1e-4)
        })
        .await
        .expect("status");
    assert!(
        rest.is_some(),
        "the table never came to rest after the fault"
    );
    // At rest, the cause still there: the fault reset goes out, the drive stays in fault.
    let r = sys.post("/reset", "").await.expect("POST /reset");
    assert_eq!(r.status, 409, "{}", r.body);
    assert!(
        r.body.contains("stays in fault") && r.body.contains("0x2310"),
        "{}",
        r.body
    );
    // The cause removed: the reset takes the drive out of fault and clears the latch.
    drive.clear_fault().expect("clear the fault");
    let r = sys.post("/reset", "").await.expect("POST /reset");
    assert_eq!(r.status, 202, "{}", r.body);
    let s = sys.status().await.expect("status");
    assert!(s["quick_stop"].is_null(), "{s}");
    let r = sys
        .post(
            "/profile",
            r#"{"unit":"deg","segment":[{"kind":"constant","rate":5.0}]}"#,
        )
        .await
        .expect("POST /profile");
    assert_eq!(r.status, 202, "{}", r.body);
    let running = sys
        .wait_status(Duration::from_secs(5), |s| {
            s["drive_state"] == "operation_enabled"
                && s["rate_rad_s"]
                    .as_f64()
                    .is_some_and(|w| (w - 5.0 * DEG_PER_S).abs() < 2e-3)
        })
        .await
        .expect("status");
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    let running = running.unwrap_or_else(|| panic!("the new profile never ran at 5 °/s"));
    assert!(running["drive_error"].is_null(), "{running}");
    assert!(running["quick_stop"].is_null(), "{running}");
    assert_eq!(stopped.report.quick_stops, 1, "{:?}", stopped.report);
    assert!(stopped.report.drive_disabled);
}

/// SIGTERM to the real `ratebench run --virtual`: the table, at 2 rad/s, is brought to rest by
/// a ramp (checked on the drive's own velocity, TPDO2 at 250 Hz in the recording, in mrad/s:
/// 0.4 s at the 5 rad/s² limit; not a quick stop, not a coast, which friction alone would
/// make last ~12 s), the drive is disabled, and the process exits 0. That the ramp keeps under
/// the limit is checked on the truth at 1 kHz by
/// `controlled_stop_decelerates_under_the_acceleration_limit` (the same shutdown path, in
/// process), where it can be measured to 1 %; here it is reported.
///
/// The executable comes from [`ratebench_binary`]: `cargo build -p ratebench` (a no-op when up
/// to date) and its artifact path, or `RATEBENCH_BIN`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_to_ratebench_run_virtual_ramps_to_rest_disables_the_drive_and_exits_0() {
    let _x = exclusive().await;
    let exe = tokio::task::spawn_blocking(ratebench_binary)
        .await
        .expect("join")
        .expect("the ratebench executable");
    let dir = tempfile::tempdir().expect("temp dir");
    let profile = write_bench_files(dir.path(), 34).expect("bench files");
    std::fs::write(
        dir.path().join("rate.toml"),
        "[[segment]]\nkind = \"constant\"\nrate = 2.0\n",
    )
    .expect("profile");
    // `--config` with `--virtual` supplies the [service] table: the test timeouts, and the
    // profile 2 rad/s from the start. It is a bench config, so the bench's own file with it.
    let bench = std::fs::read_to_string(dir.path().join("bench.toml")).expect("bench.toml");
    let service = service_section(&format!("profile = \"rate.toml\"\n{TEST_TIMEOUTS}"))
        .expect("service section");
    let config = dir.path().join("service.toml");
    std::fs::write(&config, format!("{bench}\n{service}")).expect("service config");
    let rec = dir.path().join("rec");
    let port = free_port().expect("a free port");
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let log_path = dir.path().join("ratebench.log");
    let log_file = std::fs::File::create(&log_path).expect("log file");
    let mut child = tokio::process::Command::new(&exe)
        .arg("run")
        .arg("--virtual")
        .arg("--virtual-config")
        .arg(&profile)
        .arg("--config")
        .arg(&config)
        .arg("--listen")
        .arg(addr.to_string())
        .arg("--record")
        .arg(&rec)
        // Its log to a file: a pipe nobody reads until the end would fill and block it.
        .stdout(std::process::Stdio::null())
        .stderr(log_file.try_clone().expect("log file"))
        .kill_on_drop(true)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", exe.display()));
    let pid = child.id().expect("the child's pid");

    // At 2 rad/s: the profile ramps there at 5 rad/s² in 0.4 s once the drive is enabled.
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut last = String::new();
    let mut at_speed = false;
    while Instant::now() < deadline && !at_speed {
        tokio::time::sleep(Duration::from_millis(100)).await;
        if let Ok(r) = http(addr, "GET", "/status", None, None).await
            && let Ok(s) = r.json()
        {
            at_speed = s["drive_state"] == "operation_enabled"
                && s["rate_rad_s"]
                    .as_f64()
                    .is_some_and(|r| (r - 2.0).abs() < 0.01);
            last = s.to_string();
        }
    }
    if !at_speed {
        let _ = child.start_kill();
        let _ = child.wait().await;
        panic!(
            "ratebench run --virtual never reached 2 rad/s; last /status {last}\nits log:\n{}",
            std::fs::read_to_string(&log_path).unwrap_or_default()
        );
    }
    let kill = std::process::Command::new("kill")
        .arg("-TERM")
        .arg(pid.to_string())
        .status()
        .expect("run kill");
    assert!(kill.success(), "kill -TERM {pid} failed");
    let status = tokio::time::timeout(Duration::from_secs(20), child.wait())
        .await
        .expect("ratebench did not exit within 20 s of SIGTERM")
        .expect("waiting for ratebench");
    assert!(
        status.success(),
        "ratebench run exited with {status} after SIGTERM\nits log:\n{}",
        std::fs::read_to_string(&log_path).unwrap_or_default()
    );

    let log = read_can_log(&rec.join("can-can0.log")).expect("CAN log");
    // The drive's velocity actual (TPDO2 bytes 4..8, i32, 1000 units per rad/s).
    let vel: Vec<(f64, f64)> = log
        .iter()
        .filter(|f| !f.sent && std_id(&f.frame) == Some(0x281))
        .filter_map(|f| {
            let d = embedded_can::Frame::data(&f.frame);
            let b: [u8; 4] = d.get(4..8)?.try_into().ok()?;
            Some((
                f.t_us as f64 * 1e-6,
                f64::from(i32::from_le_bytes(b)) / 1000.0,
            ))
        })
        .collect();
    let top = vel
        .iter()
        .rposition(|(_, v)| (v - 2.0).abs() < 0.01)
        .expect("the drive at 2 rad/s in the recording");
    let stop = &vel[top..];
    // The steepest deceleration over 100 ms (25 TPDOs), a least-squares slope, for the log.
    let mut steepest = 0.0f64;
    for w in stop.windows(25) {
        let n = w.len() as f64;
        let tm = w.iter().map(|p| p.0).sum::<f64>() / n;
        let vm = w.iter().map(|p| p.1).sum::<f64>() / n;
        let sxy: f64 = w.iter().map(|p| (p.0 - tm) * (p.1 - vm)).sum();
        let sxx: f64 = w.iter().map(|p| (p.0 - tm).powi(2)).sum();
        steepest = steepest.max(-sxy / sxx);
    }
    let end_v = stop.last().map_or(f64::NAN, |p| p.1);
    let decel_s = stop
        .iter()
        .find(|p| p.1.abs() < 0.01)
        .map_or(f64::NAN, |p| p.0 - stop[0].0);
    let sent: Vec<u16> = log.iter().filter_map(sent_cw).collect();
    let last_cw = sent.last().copied();
    let last_state = log
        .iter()
        .rev()
        .find(|f| !f.sent && std_id(&f.frame) == Some(0x181))
        .and_then(|f| {
            let d = embedded_can::Frame::data(&f.frame);
            DriveState::from_statusword(u16::from_le_bytes([*d.first()?, *d.get(1)?])).ok()
        });
    println!(
        "SIGTERM: steepest deceleration {steepest:.3} rad/s², 2 rad/s to rest in {decel_s:.3} s, final velocity {end_v} rad/s, last controlword {last_cw:#06x?}, last drive state {last_state:?}"
    );
    // A ramp (0.4 s at the limit), not a quick stop (1 N·m: 1 s) or a coast (~12 s)... the
    // quick stop's 2 rad/s² would take 1 s too, so the bound is on the controlword (below) and
    // on the duration: at least 0.3 s (a step would be ~0.1 s at the torque limit), at most 3 s.
    assert!(
        decel_s > 0.3 && decel_s < 3.0,
        "2 rad/s to rest in {decel_s:.3} s (0.4 s at the limit)"
    );
    assert!(end_v.abs() <= 0.003, "final velocity {end_v} rad/s");
    assert!(
        !sent.iter().any(|&c| is_quick_stop(c)),
        "a quick stop was sent: SIGTERM asks for a controlled stop"
    );
    assert!(
        matches!(last_cw, Some(cw::SHUTDOWN | cw::DISABLE_VOLTAGE)),
        "the last controlword is {last_cw:#06x?}, not a disable (0x06 shutdown or 0x00 disable voltage)"
    );
    assert!(
        matches!(
            last_state,
            Some(DriveState::SwitchOnDisabled | DriveState::ReadyToSwitchOn)
        ),
        "the drive's last state is {last_state:?}, not disabled"
    );
}

/// The controlled stop (the `shutdown` future, as SIGTERM triggers it) from 2 rad/s: the true
/// deceleration, at 1 kHz from the physics, stays under the 5 rad/s² limit of `DEFAULT_SERVICE`
/// (bound: + 5 % over any 50 ms, for the loop's ripple; the truth is exact), and the drive is
/// disabled at the end.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn controlled_stop_decelerates_under_the_acceleration_limit() {
    let _x = exclusive().await;
    let sys = System::start_running(SystemOptions::new(35)).await;
    sys.post_profile(r#"{"segment":[{"kind":"constant","rate":2.0}]}"#)
        .await
        .expect("POST /profile");
    tokio::time::sleep(Duration::from_secs(2)).await;
    let stopped = sys.stop(Duration::from_secs(15)).await.expect("stop");
    let v: Vec<(f64, f64)> = stopped
        .truth
        .iter()
        .map(|s| (s.state.true_time_s, s.state.omega_rad_s))
        .collect();
    let top = v
        .iter()
        .rposition(|p| (p.1 - 2.0).abs() < 0.005)
        .expect("the table at 2 rad/s");
    let mut steepest = 0.0f64;
    for w in v[top..].windows(50) {
        let (a, b) = (w[0], w[w.len() - 1]);
        steepest = steepest.max(-(b.1 - a.1) / (b.0 - a.0));
    }
    let peak = stopped.truth[top..]
        .iter()
        .map(|s| -s.state.epsilon_rad_s2)
        .fold(0.0, f64::max);
    println!("controlled stop: steepest 50 ms deceleration {steepest:.3} rad/s², peak {peak:.3}");
    assert!(stopped.report.drive_disabled, "{:?}", stopped.report);
    assert!(stopped.last.omega_rad_s.abs() < 0.003, "{:?}", stopped.last);
    assert!(
        steepest <= 5.0 * 1.05,
        "the table decelerated at {steepest:.3} rad/s² over 50 ms (peak {peak:.3}), above the 5 rad/s² limit"
    );
}
