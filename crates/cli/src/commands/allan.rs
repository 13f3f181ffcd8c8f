//! `ratebench allan`: overlapping Allan deviation of one channel, its angle random walk and bias
//! instability, as a table and optionally a log-log PNG.
//!
//! **Motion.** The Allan deviation of a channel on a turning table is that of the motion (on the
//! example profile ~1e4 °/h at τ = 1 s), not of the sensor. Before computing, the table's rate
//! is taken from `omega_true` (simulated files) or else from the encoder, averaged over blocks
//! of 1 s (a tenth of the record if shorter; for the encoder the angle difference across the
//! block); the table moves when those block rates span more than [`MOTION_THRESHOLD_RAD_S`]
//! peak to peak. A moving file is refused unless `--residual` (or `--allow-motion`, which
//! computes the deviation of the motion with a warning). With neither column, motion cannot be
//! checked, and a warning says so.
//!
//! **`--residual`** (gyro only, needs `--config`): the deviation of the gyro's residual
//! `gyro − M_g·ω_ref` (channel unit; a constant bias does not change an Allan deviation):
//! - where the file has `omega_true` (simulated), `ω_ref` is `omega_true`, per sample;
//! - otherwise `ω_ref` is the table's fused rate that the estimator (the config's method)
//!   computes over the same file per window, **with the gyro left out of the fusion** (a
//!   reference containing the gyro would hide part of its noise); the residual is then the
//!   window mean of the gyro less that rate, at `τ0 = window_s`, so the curve starts at one
//!   window and includes the reference's own noise.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;
use std::f64::consts::TAU;

use ratebench_core::samples::{Column, SampleColumns, SamplesReader, read_columns};
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::allan::{
    AllanResult, BIAS_INSTABILITY_FACTOR, channel_adev, channel_adev_columns,
};

/// Flags of `ratebench allan`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Samples CSV to read.
    #[arg(long)]
    pub input: PathBuf,
    /// Channel: gyro, tangential, centripetal, encoder.
    #[arg(long, default_value = "gyro")]
    pub channel: String,
    /// Bench configuration, for the channel's unit and scale (optional).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// PNG of the Allan deviation to draw.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Deviation of the gyro's residual against the table's rate (`omega_true` where the file
    /// has it, else the fused rate without the gyro); needs --config.
    #[arg(long)]
    pub residual: bool,
    /// Compute the deviation of a moving file anyway (it is that of the motion), with a warning.
    #[arg(long, conflicts_with = "residual")]
    pub allow_motion: bool,
}

/// The table moves when its 1 s block rates span more than this, rad/s peak to peak (20.6 °/h,
/// 0.0057 °/s). It is 50 times the encoder's block-rate noise on the example bench (1.5e-6 rad
/// per reading, so ~2e-6 rad/s over 1 s) and 17 times below a profile step of 0.1 °/s.
pub const MOTION_THRESHOLD_RAD_S: f64 = 1e-4;

/// What the motion check found.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    /// Where the table's rate came from: `omega_true` or `encoder`.
    pub source: &'static str,
    /// Block length, s.
    pub block_s: f64,
    /// Peak-to-peak of the block rates, rad/s.
    pub peak_to_peak: f64,
    /// Mean of the block rates, rad/s.
    pub mean: f64,
}

impl Motion {
    /// Whether the table moved (see [`MOTION_THRESHOLD_RAD_S`]).
    pub fn moving(&self) -> bool {
        self.peak_to_peak > MOTION_THRESHOLD_RAD_S
    }
}

/// [`detect_motion_columns`] on rows.
#[cfg(test)]
pub fn detect_motion(rows: &[SampleRow]) -> Option<Motion> {
    detect_motion_columns(&SampleColumns::from_rows(rows))
}

/// The table's block rates from `omega_true`, else from the unwrapped encoder angle; `None`
/// when the file has neither (or fewer than two blocks' worth). One pass over the column,
/// without a copy (a missing value is NaN).
pub fn detect_motion_columns(cols: &SampleColumns) -> Option<Motion> {
    let count = |c: Option<&[f64]>| c.map_or(0, |v| v.iter().filter(|x| !x.is_nan()).count());
    let truth = cols.column(Column::OmegaTrue);
    let enc = cols.channel(Channel::Encoder);
    let (source, values, len) = if count(truth) >= 4 {
        ("omega_true", truth?, count(truth))
    } else if count(enc) >= 4 {
        ("encoder", enc?, count(enc))
    } else {
        return None;
    };
    let t = &cols.t;
    let first = values.iter().position(|v| !v.is_nan())?;
    let last = values.iter().rposition(|v| !v.is_nan())?;
    let span = t[last] - t[first];
    if span.is_nan() || span <= 0.0 {
        return None;
    }
    let block_s = 1.0f64.min(span / 10.0);
    let mut rates = Vec::new();
    // The block's start: its row, time and (for the encoder, unwrapped) value.
    let (mut start_row, mut start_t) = (first, t[first]);
    let mut prev: Option<f64> = None;
    let mut start_u = 0.0;
    let mut k = 0usize; // index among the present values
    for (row, &v) in values.iter().enumerate() {
        if v.is_nan() {
            continue;
        }
        // The encoder's angle, unwrapped.
        let u = if source == "encoder" {
            let u = match prev {
                Some(p) => p + (v - p) - TAU * ((v - p) / TAU).round(),
                None => v,
            };
            prev = Some(u);
            u
        } else {
            v
        };
        if k == 0 {
            start_u = u;
        } else if t[row] - start_t >= block_s || k == len - 1 && rates.is_empty() {
            let r = if source == "encoder" {
                (u - start_u) / (t[row] - start_t)
            } else {
                let block = values[start_row..=row].iter().filter(|x| !x.is_nan());
                let n = block.clone().count();
                block.sum::<f64>() / n as f64
            };
            rates.push(r);
            (start_row, start_t, start_u) = (row, t[row], u);
        }
        k += 1;
    }
    let lo = rates.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = rates.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some(Motion {
        source,
        block_s,
        peak_to_peak: hi - lo,
        mean: rates.iter().sum::<f64>() / rates.len() as f64,
    })
}

/// The gyro's residual against the table's rate, as rows with `gyro` = the residual (channel
/// unit), and the name of the reference used (see the module docs).
pub fn gyro_residual(
    rows: &[SampleRow],
    config: &BenchConfig,
) -> anyhow::Result<(Vec<SampleRow>, String)> {
    let gyro = config.channels.gyro.as_ref().ok_or_else(|| {
        anyhow::anyhow!(
            "--residual: {} has no [channels.gyro], needed for the gyro's unit and scale",
            config.file
        )
    })?;
    // rad/s to channel unit, through the gyro's scale M_g.
    let k = gyro.scale / gyro.unit().to_rad_per_s();
    let row = |t: f64, v: f64| SampleRow {
        t,
        gyro: Some(v),
        accel_tangential: None,
        accel_centripetal: None,
        encoder: None,
        omega_true: None,
        encoder_time_u: None,
    };
    if rows.iter().any(|r| r.omega_true.is_some()) {
        let out: Vec<SampleRow> = rows
            .iter()
            .filter_map(|r| match (r.gyro, r.omega_true) {
                (Some(g), Some(w)) => Some(row(r.t, g - k * w)),
                _ => None,
            })
            .collect();
        return Ok((out, "omega_true (simulated file)".into()));
    }
    let mut without = config.clone();
    without.channels.gyro = None;
    let method = ratebench_estimator::EstimatorSettings::from_config(&without)?.method;
    let mut est = ratebench_estimator::build(method, &without).with_context(|| {
        format!(
            "--residual: the fused reference without the gyro ({})",
            config.file
        )
    })?;
    let mut out = Vec::new();
    for w in ratebench_estimator::windows(rows, config.window_s) {
        let part = &rows[w.rows];
        let e = est.estimate(w.t_start, w.t_end, part);
        let g: Vec<f64> = part.iter().filter_map(|r| r.gyro).collect();
        if let (Some(f), false) = (e.fused, g.is_empty()) {
            let mean = g.iter().sum::<f64>() / g.len() as f64;
            out.push(row(w.t_end, mean - k * f.omega));
        }
    }
    Ok((
        out,
        format!(
            "the fused rate without the gyro ({method}, windows of {} s)",
            config.window_s
        ),
    ))
}

/// The unit of the channel's deviation, for labels.
fn unit_label(channel: Channel, config: Option<&BenchConfig>) -> &'static str {
    match channel {
        Channel::Gyro => match config
            .and_then(|c| c.channels.gyro.as_ref())
            .map(|g| g.unit())
        {
            Some(ratebench_core::config::RateUnit::DegPerHour) => "deg/h",
            Some(ratebench_core::config::RateUnit::DegPerSecond) => "deg/s",
            Some(ratebench_core::config::RateUnit::RadPerSecond) => "rad/s",
            None => "unit of the gyro column (unknown: give --config)",
        },
        Channel::Tangential | Channel::Centripetal => "g",
        Channel::Encoder => "rad/s",
    }
}

/// Reads from `input` only the columns needed: t, `channel`, and what tells the motion (and,
/// for the residual against the fused rate, every channel the estimator uses). The encoder
/// tells the motion only where `omega_true` cannot (see [`detect_motion_columns`]): it is read
/// when the file has no `omega_true`, or again when that column has fewer than 4 values.
fn read_needed_columns(
    input: &Path,
    channel: Channel,
    residual: bool,
) -> anyhow::Result<SampleColumns> {
    let header = SamplesReader::open(input)?.columns().to_vec();
    let mut wanted = vec![Column::Channel(channel), Column::OmegaTrue];
    if residual {
        wanted.extend(Channel::ALL.map(Column::Channel));
    } else if !header.contains(&Column::OmegaTrue) {
        wanted.push(Column::Channel(Channel::Encoder));
    }
    let mut cols = read_columns(input, &wanted)?;
    let truth_values = cols
        .column(Column::OmegaTrue)
        .map_or(0, |v| v.iter().filter(|x| !x.is_nan()).count());
    if truth_values < 4
        && header.contains(&Column::Channel(Channel::Encoder))
        && cols.channel(Channel::Encoder).is_none()
    {
        wanted.push(Column::Channel(Channel::Encoder));
        cols = read_columns(input, &wanted)?;
    }
    Ok(cols)
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let channel: Channel = args.channel.parse()?;
    let config = args.config.as_deref().map(BenchConfig::load).transpose()?;
    let mut cols = read_needed_columns(&args.input, channel, args.residual)?;
    let motion = detect_motion_columns(&cols);
    let mut what = String::new();
    let res = if args.residual {
        anyhow::ensure!(
            channel == Channel::Gyro,
            "--residual is for the gyro channel, not {channel}"
        );
        let config = config.as_ref().ok_or_else(|| {
            anyhow::anyhow!("--residual needs --config (the gyro's unit and scale)")
        })?;
        let (res_rows, reference) = gyro_residual(&cols.to_rows(), config)?;
        what = format!(", residual against {reference}");
        channel_adev(&res_rows, channel, Some(config))
    } else {
        match &motion {
            Some(m) if m.moving() => {
                let msg = format!(
                    "{}: the table moves ({} block rates over {} s span {:.3e} rad/s = {:.3e} \
                     deg/h peak to peak, more than {MOTION_THRESHOLD_RAD_S:e} rad/s): the Allan \
                     deviation of {channel} would be that of the motion, not of the sensor; use \
                     --residual (the gyro against the table's rate), or --allow-motion",
                    args.input.display(),
                    m.source,
                    m.block_s,
                    m.peak_to_peak,
                    m.peak_to_peak.to_degrees() * 3600.0
                );
                anyhow::ensure!(args.allow_motion, "{msg}");
                tracing::warn!("{msg}; computed anyway (--allow-motion)");
                what = ", of a MOVING table: the motion's deviation".into();
            }
            Some(_) => {}
            None => tracing::warn!(
                "{}: no omega_true or encoder column: whether the table moved cannot be checked",
                args.input.display()
            ),
        }
        // The motion is known: free the columns the deviation does not use.
        for c in [Column::OmegaTrue, Column::Channel(Channel::Encoder)] {
            if c != Column::Channel(channel) {
                drop(cols.take(c));
            }
        }
        // A file without the channel's column has no sample of it.
        match cols.channel(channel) {
            Some(values) => channel_adev_columns(&cols.t, values, channel, config.as_ref()),
            None => channel_adev_columns(&[], &[], channel, config.as_ref()),
        }
    }
    .with_context(|| format!("{}", args.input.display()))?;
    let unit = unit_label(channel, config.as_ref());
    crate::out::report(|w| {
        writeln!(
            w,
            "overlapping Allan deviation of {channel}{what} ({}), tau0 = {} s",
            args.input.display(),
            res.tau0
        )?;
        writeln!(
            w,
            "{:>8} {:>14} {:>16} {:>10}",
            "m",
            "tau s",
            format!("adev {unit}"),
            "terms"
        )?;
        for p in &res.points {
            writeln!(
                w,
                "{:>8} {:>14.6} {:>16.6e} {:>10}",
                p.m, p.tau, p.adev, p.terms
            )?;
        }
        let arw_extra = if unit == "deg/h" {
            format!(" = {:.6e} deg/sqrt(h)", res.angle_random_walk / 60.0)
        } else {
            String::new()
        };
        writeln!(
            w,
            "angle random walk (the -1/2 line at tau = 1 s): {:.6e} {unit}*sqrt(s){arw_extra}",
            res.angle_random_walk
        )?;
        writeln!(
            w,
            "bias instability (min adev / {BIAS_INSTABILITY_FACTOR}): {:.6e} {unit} at tau = {} s",
            res.bias_instability, res.tau_at_min
        )?;
        Ok(())
    })?;
    if let Some(path) = &args.plot {
        draw(path, &res, &format!("{channel}{what}"), unit)
            .with_context(|| format!("drawing {}", path.display()))?;
        crate::out::report(|w| Ok(writeln!(w, "plot written to {}", path.display())?))?;
    }
    Ok(())
}

fn draw(path: &Path, res: &AllanResult, channel: &str, unit: &str) -> anyhow::Result<()> {
    let pts: Vec<(f64, f64)> = res
        .points
        .iter()
        .filter(|p| p.adev > 0.0)
        .map(|p| (p.tau, p.adev))
        .collect();
    anyhow::ensure!(!pts.is_empty(), "no positive deviation to plot");
    let (t0, t1) = (pts[0].0, pts[pts.len() - 1].0);
    let lo = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = pts.iter().map(|p| p.1).fold(0.0, f64::max);
    let root = BitMapBackend::new(path, (900, 650)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("Overlapping Allan deviation: {channel}"),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(
            ((t0 / 1.5)..(t1 * 1.5)).log_scale(),
            ((lo / 2.0)..(hi * 2.0)).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc("tau, s")
        .y_desc(format!("adev, {unit}"))
        .x_label_formatter(&|v| format!("{v:.0e}"))
        .y_label_formatter(&|v| format!("{v:.1e}"))
        .draw()?;
    chart
        .draw_series(LineSeries::new(pts.iter().copied(), BLUE.stroke_width(2)))?
        .label("adev")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, BLUE.filled())))?;
    let n = res.angle_random_walk;
    chart
        .draw_series(LineSeries::new(
            // Clip to the plotted range by hand: plotters clamps an out-of-range end point,
            // which would bend the line.
            [t0 / 1.5, (t1 * 1.5).min((n / (lo / 2.0)).powi(2))].map(|t| (t, n / t.sqrt())),
            RED.stroke_width(1),
        ))?
        .label(format!("ARW: {n:.3e} {unit}*sqrt(s)"))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    let floor = res.bias_instability * BIAS_INSTABILITY_FACTOR;
    chart
        .draw_series(LineSeries::new(
            [(t0 / 1.5, floor), (t1 * 1.5, floor)],
            GREEN.stroke_width(1),
        ))?
        .label(format!(
            "min adev; bias instability = min/{BIAS_INSTABILITY_FACTOR} = {:.3e} {unit}",
            res.bias_instability
        ))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prints_and_draws_the_curve() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("samples.csv");
        let mut s: u64 = 7;
        let mut text = String::from("t,gyro\n");
        for i in 0..20_000 {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            text += &format!("{},{}\n", i as f64 * 0.01, 10.0 + u);
        }
        std::fs::write(&input, text).unwrap();
        let plot = dir.path().join("adev.png");
        run(Args {
            input,
            channel: "gyro".into(),
            config: None,
            plot: Some(plot.clone()),
            residual: false,
            allow_motion: false,
        })
        .unwrap();
        let png = std::fs::read(&plot).unwrap();
        assert!(png.len() > 5_000, "{} bytes", png.len());
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn motion_is_detected_from_omega_true_or_the_encoder() {
        let row = |t: f64, enc: Option<f64>, w: Option<f64>| SampleRow {
            t,
            gyro: Some(0.0),
            accel_tangential: None,
            accel_centripetal: None,
            encoder: enc,
            omega_true: w,
            encoder_time_u: None,
        };
        // 10 s at 100 Hz. A rate of 2e-4 rad/s from t = 5 s is motion (2 × the threshold); a
        // constant 1 rad/s with wrapping angles is not; 1e-5 rad/s of steps is not.
        let rate = |t: f64, step: f64| if t < 5.0 { 0.0 } else { step };
        let ts: Vec<f64> = (0..1000).map(|i| i as f64 * 0.01).collect();
        let truth: Vec<SampleRow> = ts
            .iter()
            .map(|&t| row(t, None, Some(rate(t, 2e-4))))
            .collect();
        let m = detect_motion(&truth).unwrap();
        assert_eq!(m.source, "omega_true");
        assert!(m.moving() && (m.peak_to_peak - 2e-4).abs() < 1e-12, "{m:?}");
        let small: Vec<SampleRow> = ts
            .iter()
            .map(|&t| row(t, None, Some(rate(t, 1e-5))))
            .collect();
        assert!(!detect_motion(&small).unwrap().moving());
        let turning: Vec<SampleRow> = ts
            .iter()
            .map(|&t| row(t, Some(t.rem_euclid(std::f64::consts::TAU)), None))
            .collect();
        let m = detect_motion(&turning).unwrap();
        assert_eq!(m.source, "encoder");
        assert!(!m.moving() && (m.mean - 1.0).abs() < 1e-9, "{m:?}");
        let accelerating: Vec<SampleRow> = ts
            .iter()
            .map(|&t| {
                row(
                    t,
                    Some((0.5 * 1e-3 * t * t).rem_euclid(std::f64::consts::TAU)),
                    None,
                )
            })
            .collect();
        assert!(detect_motion(&accelerating).unwrap().moving());
        let none: Vec<SampleRow> = ts.iter().map(|&t| row(t, None, None)).collect();
        assert_eq!(detect_motion(&none), None);
    }

    /// The encoder is read for the motion only where `omega_true` cannot tell it: a file
    /// whose `omega_true` column is empty is checked on its (accelerating) encoder and refused; the
    /// same file with a still `omega_true` is not.
    #[test]
    fn the_encoder_tells_the_motion_where_omega_true_is_empty() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, truth: &str| {
            let path = dir.path().join(name);
            let mut text = String::from("t,gyro,encoder,omega_true\n");
            for i in 0..2000 {
                let t = i as f64 * 0.01;
                let g = if i % 2 == 0 { 10.0 } else { 10.5 };
                text += &format!("{t},{g},{},{truth}\n", (5e-5 * t * t).rem_euclid(6.0));
            }
            std::fs::write(&path, text).unwrap();
            path
        };
        let args = |input: PathBuf| Args {
            input,
            channel: "gyro".into(),
            config: None,
            plot: None,
            residual: false,
            allow_motion: false,
        };
        let e = run(args(write("empty.csv", ""))).unwrap_err().to_string();
        assert!(e.contains("the table moves (encoder"), "{e}");
        run(args(write("still.csv", "0.0"))).unwrap();
    }

    #[test]
    fn an_unknown_channel_is_an_error() {
        let e = run(Args {
            input: "missing.csv".into(),
            channel: "magnetometer".into(),
            config: None,
            plot: None,
            residual: false,
            allow_motion: false,
        })
        .unwrap_err();
        assert!(e.to_string().contains("magnetometer"), "{e}");
    }
}
