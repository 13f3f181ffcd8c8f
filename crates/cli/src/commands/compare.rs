//! `ratebench compare`: runs every method on the same samples, prints their errors against
//! `omega_true` where the input has it, and draws the paper's Figs. 7–9 for each method.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;
use ratebench_core::{Channel, SampleRow};
use ratebench_estimator::{ChannelStatus, Method, WindowEstimate, build, run_windows, windows};

use super::estimate::load;

/// Flags of `ratebench compare`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Samples CSV to read.
    #[arg(long)]
    pub input: PathBuf,
    /// PNG to draw (channel estimates and fused error per method).
    #[arg(long)]
    pub plot: Option<PathBuf>,
}

/// One method's run.
struct Run {
    method: Method,
    out: Vec<WindowEstimate>,
}

/// Error statistics of a method against the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stats {
    windows: usize,
    compared: usize,
    rms: f64,
    mean: f64,
    rms_normalised: f64,
}

fn stats(out: &[WindowEstimate], truth: &[Option<f64>]) -> Stats {
    let (mut n, mut s2, mut s1, mut z2) = (0usize, 0.0, 0.0, 0.0);
    for (w, t) in out.iter().zip(truth) {
        if let (Some(f), Some(t)) = (w.fused, t) {
            let e = f.omega - t;
            n += 1;
            s1 += e;
            s2 += e * e;
            z2 += (e / f.u).powi(2);
        }
    }
    let k = n.max(1) as f64;
    Stats {
        windows: out.iter().filter(|w| w.fused.is_some()).count(),
        compared: n,
        rms: (s2 / k).sqrt(),
        mean: s1 / k,
        rms_normalised: (z2 / k).sqrt(),
    }
}

/// The reference rate of each window: the mean of `omega_true` over its rows.
fn window_truth(rows: &[SampleRow], window_s: f64) -> Vec<Option<f64>> {
    windows(rows, window_s)
        .into_iter()
        .map(|w| {
            let v: Vec<f64> = rows[w.rows].iter().filter_map(|r| r.omega_true).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        })
        .collect()
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (config, rows) = load(&args.config, &args.input)?;
    let mut runs = Vec::new();
    for method in Method::ALL {
        match build(method, &config) {
            Ok(mut est) => runs.push(Run {
                method,
                out: run_windows(est.as_mut(), &rows, config.window_s),
            }),
            // The Kalman filter needs things the other methods do not (fixed sigmas, its own
            // section): that it cannot run on this config is reported, not fatal.
            Err(e) if method == Method::Kalman => {
                crate::out::note!("{method}: skipped: {e}");
            }
            Err(e) => return Err(e).with_context(|| format!("building method `{method}`")),
        }
    }
    let truth = window_truth(&rows, config.window_s);
    let has_truth = truth.iter().any(Option::is_some);
    crate::out::report(|w| {
        if has_truth {
            writeln!(
                w,
                "{:<10} {:>8} {:>8} {:>14} {:>14} {:>12}",
                "method", "windows", "compared", "rms_err", "mean_err", "rms(err/u)"
            )?;
            for r in &runs {
                let s = stats(&r.out, &truth);
                writeln!(
                    w,
                    "{:<10} {:>8} {:>8} {:>14.4e} {:>14.4e} {:>12.3}",
                    r.method.name(),
                    s.windows,
                    s.compared,
                    s.rms,
                    s.mean,
                    s.rms_normalised
                )?;
            }
            writeln!(
                w,
                "(rad/s; err = fused − mean of omega_true over the window; u = stated standard uncertainty)"
            )?;
        } else {
            writeln!(
                w,
                "{}: no omega_true column: no error table",
                args.input.display()
            )?;
            for r in &runs {
                let n = r.out.iter().filter(|w| w.fused.is_some()).count();
                writeln!(
                    w,
                    "{:<10} {n} of {} windows with an estimate",
                    r.method.name(),
                    r.out.len()
                )?;
            }
        }
        Ok(())
    })?;
    if let Some(p) = &args.plot {
        plot(p, &runs, &truth).with_context(|| format!("{}: cannot draw the plot", p.display()))?;
        crate::out::note!("wrote {}", p.display());
    }
    Ok(())
}

const COLOURS: [RGBColor; 4] = [
    RGBColor(214, 39, 40),   // gyro
    RGBColor(44, 160, 44),   // tangential
    RGBColor(148, 103, 189), // centripetal
    RGBColor(31, 119, 180),  // encoder
];

/// The `lo`..`hi` range holding the central 98 % of `v`, padded; a flat or empty set gets a
/// unit-free small range around its value.
fn robust_range(mut v: Vec<f64>) -> (f64, f64) {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return (-1.0, 1.0);
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    let (lo, hi) = (q(0.01), q(0.99));
    let pad = ((hi - lo) * 0.08).max(1e-12 * (1.0 + lo.abs().max(hi.abs())));
    (lo - pad, hi + pad)
}

/// Splits `(t, Option<y>)` into runs without gaps.
fn segments(points: impl Iterator<Item = (f64, Option<f64>)>) -> Vec<Vec<(f64, f64)>> {
    let mut out = vec![Vec::new()];
    for (t, y) in points {
        match y {
            Some(y) if y.is_finite() => out.last_mut().map(|s| s.push((t, y))).unwrap_or(()),
            _ => {
                if out.last().is_some_and(|s| !s.is_empty()) {
                    out.push(Vec::new());
                }
            }
        }
    }
    out.retain(|s| !s.is_empty());
    out
}

fn plot(path: &Path, runs: &[Run], truth: &[Option<f64>]) -> anyhow::Result<()> {
    let has_truth = truth.iter().any(Option::is_some);
    // Room for one strip per channel above the fused panel.
    let panel_h = 620u32;
    let root =
        BitMapBackend::new(path, (1400, panel_h * runs.len().max(1) as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((runs.len().max(1), 1));
    let t_lo = runs
        .iter()
        .flat_map(|r| r.out.first())
        .map(|w| w.t_start)
        .fold(f64::INFINITY, f64::min);
    let t_hi = runs
        .iter()
        .flat_map(|r| r.out.last())
        .map(|w| w.t_end)
        .fold(f64::NEG_INFINITY, f64::max);
    let (t_lo, t_hi) = if t_lo < t_hi {
        (t_lo, t_hi)
    } else {
        (0.0, 1.0)
    };
    for (area, run) in areas.iter().zip(runs) {
        let (upper, lower) = area.split_vertically(panel_h * 68 / 100);
        let view = View {
            run,
            truth,
            has_truth,
            t: (t_lo, t_hi),
        };
        plot_channels(&upper, &view)?;
        plot_fused(&lower, &view)?;
    }
    root.present()?;
    Ok(())
}

/// What one method's panels show.
struct View<'a> {
    run: &'a Run,
    truth: &'a [Option<f64>],
    has_truth: bool,
    /// The time axis, s.
    t: (f64, f64),
}

fn mid(w: &WindowEstimate) -> f64 {
    0.5 * (w.t_start + w.t_end)
}

/// One channel's plotted points, split at gaps.
type ChannelSeries = (Channel, Vec<Vec<(f64, f64)>>);

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// The upper panel: each channel's estimate (less the true rate where known).
fn plot_channels(upper: &Area<'_>, view: &View<'_>) -> anyhow::Result<()> {
    let View {
        run,
        truth,
        has_truth,
        t: (t_lo, t_hi),
    } = *view;
    let chan = |c: Channel| {
        run.out.iter().zip(truth).map(move |(w, t)| {
            let y = w.channel(c).and_then(|r| {
                (r.status == ChannelStatus::Used || r.u.is_finite())
                    .then_some(r.omega)
                    .filter(|_| r.status != ChannelStatus::Missing)
            });
            (
                mid(w),
                match (y, t, has_truth) {
                    (Some(y), Some(t), true) => Some(y - t),
                    (Some(_), None, true) => None,
                    (y, _, _) => y,
                },
            )
        })
    };
    let series: Vec<ChannelSeries> = Channel::ALL
        .into_iter()
        .map(|c| (c, segments(chan(c))))
        .filter(|(_, s)| !s.is_empty())
        .collect();
    let what = if has_truth {
        "estimate − true rate"
    } else {
        "estimate"
    };
    if series.is_empty() {
        upper.titled(
            &format!("{}: no channel estimate", run.method),
            ("sans-serif", 18),
        )?;
        return Ok(());
    }
    let ranges = channel_ranges(&series);
    let rows = upper.split_evenly((series.len(), 1));
    for ((area, (c, segs)), (_, (lo, hi))) in rows.iter().zip(&series).zip(ranges) {
        let colour = COLOURS[c.index()];
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!("{}: {c} {what}, rad/s", run.method),
                ("sans-serif", 15),
            )
            .margin(4)
            .x_label_area_size(18)
            .y_label_area_size(80)
            .build_cartesian_2d(t_lo..t_hi, lo..hi)?;
        chart
            .configure_mesh()
            .y_labels(4)
            .y_label_formatter(&|v| format!("{v:.2e}"))
            .draw()?;
        for s in segs {
            chart.draw_series(LineSeries::new(s.iter().copied(), colour.stroke_width(1)))?;
        }
    }
    Ok(())
}

/// Each channel's own y range (its central 98 %, [`robust_range`]): one imprecise channel (the
/// centripetal one, whose errors are orders of magnitude larger) must not flatten the others.
fn channel_ranges(series: &[ChannelSeries]) -> Vec<(Channel, (f64, f64))> {
    series
        .iter()
        .map(|(c, segs)| {
            let v = segs.iter().flatten().map(|p| p.1).collect();
            (*c, robust_range(v))
        })
        .collect()
}

/// The lower panel: the fused error with its ±u band (the fused rate where there is no truth).
fn plot_fused(lower: &Area<'_>, view: &View<'_>) -> anyhow::Result<()> {
    let View {
        run,
        truth,
        has_truth,
        t: (t_lo, t_hi),
    } = *view;
    let fused: Vec<(f64, Option<(f64, f64)>)> = run
        .out
        .iter()
        .zip(truth)
        .map(|(w, t)| {
            let v = match (w.fused, t, has_truth) {
                (Some(f), Some(t), true) => Some((f.omega - t, f.u)),
                (Some(_), None, true) => None,
                (Some(f), _, false) => Some((f.omega, f.u)),
                (None, _, _) => None,
            };
            (mid(w), v)
        })
        .collect();
    let mut vals = Vec::new();
    for (_, v) in &fused {
        if let Some((e, u)) = v {
            vals.extend([e - u, e + u]);
        }
    }
    let (lo, hi) = robust_range(vals);
    let what = if has_truth {
        "fused error ± u"
    } else {
        "fused rate ± u"
    };
    let mut chart = ChartBuilder::on(lower)
        .caption(format!("{}: {what}, rad/s", run.method), ("sans-serif", 16))
        .margin(6)
        .x_label_area_size(22)
        .y_label_area_size(80)
        .build_cartesian_2d(t_lo..t_hi, lo..hi)?;
    chart
        .configure_mesh()
        .x_desc("t, s")
        .y_label_formatter(&|v| format!("{v:.2e}"))
        .draw()?;
    for s in segments(fused.iter().map(|(t, v)| (*t, v.map(|x| x.0)))) {
        let lookup = |t: f64| fused.iter().find(|(x, _)| *x == t).and_then(|(_, v)| *v);
        let mut poly: Vec<(f64, f64)> = s
            .iter()
            .filter_map(|(t, _)| lookup(*t).map(|(e, u)| (*t, e + u)))
            .collect();
        poly.extend(
            s.iter()
                .rev()
                .filter_map(|(t, _)| lookup(*t).map(|(e, u)| (*t, e - u))),
        );
        chart.draw_series(std::iter::once(Polygon::new(poly, BLUE.mix(0.18).filled())))?;
        chart.draw_series(LineSeries::new(s, BLACK.stroke_width(1)))?;
    }
    if has_truth {
        chart.draw_series(LineSeries::new(
            vec![(t_lo, 0.0), (t_hi, 0.0)],
            RED.mix(0.5),
        ))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_are_computed_over_windows_with_both() {
        let w = |omega: Option<f64>| WindowEstimate {
            t_start: 0.0,
            t_end: 1.0,
            fused: omega.map(|omega| ratebench_estimator::Fused { omega, u: 0.5 }),
            channels: Default::default(),
            split: Default::default(),
        };
        let out = [w(Some(1.5)), w(Some(0.0)), w(None), w(Some(9.0))];
        let truth = [Some(1.0), Some(1.0), Some(1.0), None];
        let s = stats(&out, &truth);
        assert_eq!((s.windows, s.compared), (3, 2));
        assert!((s.mean - (-0.25)).abs() < 1e-12);
        assert!((s.rms - (0.625f64).sqrt()).abs() < 1e-12);
        assert!((s.rms_normalised - (2.5f64).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn compares_every_method_and_draws_the_png() {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("bench.toml");
        std::fs::write(
            &config,
            "[bench]\nradius_m = 0.2\nsample_rate_hz = 100\nwindow_s = 0.1\n\
             [channels.gyro]\nsigma = 0.01\n[channels.encoder]\nsigma = 1e-4\n",
        )
        .unwrap();
        let mut s = String::from("t,gyro,encoder,omega_true\n");
        for k in 0..200 {
            let t = k as f64 * 0.01;
            let w = 1.0 + 0.5 * t;
            let noise = if k % 2 == 0 { 0.005 } else { -0.005 };
            let a = (t + 0.25 * t * t).rem_euclid(std::f64::consts::TAU);
            s.push_str(&format!("{t},{},{a},{w}\n", w + noise));
        }
        let input = dir.path().join("samples.csv");
        std::fs::write(&input, s).unwrap();
        let plot = dir.path().join("out.png");
        run(Args {
            config,
            input,
            plot: Some(plot.clone()),
        })
        .unwrap();
        let png = std::fs::read(&plot).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert!(png.len() > 10_000, "{} bytes", png.len());
    }

    #[test]
    fn each_channel_gets_its_own_range() {
        // Centripetal errors of ±0.05 rad/s, encoder errors of ±1e-5: one shared range would
        // make the encoder a flat line.
        let strip = |amp: f64| -> Vec<Vec<(f64, f64)>> {
            vec![
                (0..200)
                    .map(|k| (k as f64, amp * ((k as f64) * 0.37).sin()))
                    .collect(),
            ]
        };
        let series = vec![
            (Channel::Encoder, strip(1e-5)),
            (Channel::Centripetal, strip(0.05)),
            (Channel::Gyro, strip(2e-4)),
        ];
        let r = channel_ranges(&series);
        let span = |i: usize| r[i].1.1 - r[i].1.0;
        assert_eq!(
            r.iter().map(|x| x.0).collect::<Vec<_>>(),
            vec![Channel::Encoder, Channel::Centripetal, Channel::Gyro]
        );
        // Each span is about 2.2 × its amplitude (98 % of a sine plus 8 % padding each side).
        for (i, amp) in [1e-5, 0.05, 2e-4].into_iter().enumerate() {
            assert!(
                span(i) > 1.8 * amp && span(i) < 2.4 * amp,
                "{:?}: span {} for amplitude {amp}",
                r[i].0,
                span(i)
            );
            assert!(r[i].1.0 < 0.0 && r[i].1.1 > 0.0);
        }
        assert!(span(1) / span(0) > 1e3);
    }

    #[test]
    fn segments_break_at_gaps() {
        let s = segments(
            [
                (0.0, Some(1.0)),
                (1.0, None),
                (2.0, Some(2.0)),
                (3.0, Some(f64::NAN)),
            ]
            .into_iter(),
        );
        assert_eq!(s, vec![vec![(0.0, 1.0)], vec![(2.0, 2.0)]]);
    }
}
