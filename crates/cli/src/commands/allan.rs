//! `ratebench allan`: overlapping Allan deviation of one channel, its angle random walk and bias
//! instability, as a table and optionally a log-log PNG.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;
use ratebench_core::samples::read_samples;
use ratebench_core::{BenchConfig, Channel};
use ratebench_estimator::allan::{AllanResult, BIAS_INSTABILITY_FACTOR, channel_adev};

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
            None => "gyro unit",
        },
        Channel::Tangential | Channel::Centripetal => "g",
        Channel::Encoder => "rad/s",
    }
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let channel: Channel = args.channel.parse()?;
    let config = args.config.as_deref().map(BenchConfig::load).transpose()?;
    let rows = read_samples(&args.input)?;
    let res = channel_adev(&rows, channel, config.as_ref())
        .with_context(|| format!("{}", args.input.display()))?;
    let unit = unit_label(channel, config.as_ref());
    crate::out::report(|w| {
        writeln!(
            w,
            "overlapping Allan deviation of {channel} ({}), tau0 = {} s",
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
        draw(path, &res, channel, unit).with_context(|| format!("drawing {}", path.display()))?;
        crate::out::report(|w| Ok(writeln!(w, "plot written to {}", path.display())?))?;
    }
    Ok(())
}

fn draw(path: &Path, res: &AllanResult, channel: Channel, unit: &str) -> anyhow::Result<()> {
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
        })
        .unwrap();
        let png = std::fs::read(&plot).unwrap();
        assert!(png.len() > 5_000, "{} bytes", png.len());
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn an_unknown_channel_is_an_error() {
        let e = run(Args {
            input: "missing.csv".into(),
            channel: "magnetometer".into(),
            config: None,
            plot: None,
        })
        .unwrap_err();
        assert!(e.to_string().contains("magnetometer"), "{e}");
    }
}
