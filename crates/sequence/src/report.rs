//! The output directory: `results.json`, `report.md` and three PNG plots
//! (`output_vs_rate.png`, `residuals_ppm.png`, `dut_allan.png`).

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::analysis::Results;

/// An output that could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReportError {
    /// A file could not be written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// A plot could not be drawn.
    #[error("{path}: plot: {message}")]
    Plot {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
}

/// Writes `results.json`, `report.md` and the plots into `dir` (created if missing); returns the
/// files written.
pub fn write_outputs(results: &Results, dir: &Path) -> Result<Vec<PathBuf>, ReportError> {
    let io = |path: &Path, e: &dyn std::fmt::Display| ReportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    std::fs::create_dir_all(dir).map_err(|e| io(dir, &e))?;
    let json = dir.join("results.json");
    let text = serde_json::to_string_pretty(results).map_err(|e| io(&json, &e))?;
    std::fs::write(&json, text + "\n").map_err(|e| io(&json, &e))?;
    let md = dir.join("report.md");
    std::fs::write(&md, report_markdown(results)).map_err(|e| io(&md, &e))?;
    let p1 = dir.join("output_vs_rate.png");
    plot_output(results, &p1)?;
    let p2 = dir.join("residuals_ppm.png");
    plot_residuals(results, &p2)?;
    let p3 = dir.join("dut_allan.png");
    plot_allan(results, &p3)?;
    Ok(vec![json, md, p1, p2, p3])
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("n/a".to_string(), |v| format!("{v:.digits$}"))
}

/// The report as Markdown.
pub fn report_markdown(r: &Results) -> String {
    let mut s = String::new();
    let (iu, ou) = (&r.input_unit, &r.output_unit);
    s += &format!("# Scale-factor test of {}\n\n", r.dut);
    s += "Procedure of IEEE Std 952 / 1431: output averaged over each dwell, York errors-in-variables \
          fit `output = SF·rate + bias` with the table's rate uncertainty (see docs/sequence.md).\n\n";
    s += "| quantity | value | u (k=1) |\n|---|---|---|\n";
    s += &format!(
        "| scale factor ({ou} per {iu}) | {:.9} | {:.3e} |\n",
        r.scale_factor, r.scale_factor_u
    );
    s += &format!(
        "| scale factor error vs nominal {} | {:.2} ppm | {:.2} ppm |\n",
        r.nominal_scale_factor,
        r.scale_factor_error_ppm,
        r.scale_factor_u / r.nominal_scale_factor.abs() * 1e6
    );
    s += &format!("| bias ({ou}) | {:.6e} | {:.3e} |\n", r.bias, r.bias_u);
    s += &format!(
        "| nonlinearity (ppm of full-scale output, step {}) | {:.2} | {:.2} |\n",
        r.nonlinearity_step, r.nonlinearity_ppm, r.nonlinearity_u_ppm
    );
    s += &format!(
        "| asymmetry (ppm) | {} | {} |\n",
        opt(r.asymmetry_ppm, 2),
        opt(r.asymmetry_u_ppm, 2)
    );
    s += &format!(
        "| repeatability over {} runs (ppm) | {} | |\n\n",
        r.run_scale_factors.len().max(1),
        opt(r.repeatability_ppm, 2)
    );
    let without = r.scale_factor_u_without_table;
    let table_part = (r.scale_factor_u.powi(2) - without.powi(2)).max(0.0).sqrt();
    s += &format!(
        "The table's rate uncertainty: the SF's u is {:.3e} with it and {:.3e} with the table taken \
         as exact; the table contributes {:.3e} in quadrature ({:.1} % of the variance).\n\n",
        r.scale_factor_u,
        without,
        table_part,
        100.0 * table_part.powi(2) / r.scale_factor_u.powi(2).max(f64::MIN_POSITIVE)
    );
    s += &format!(
        "Fit: χ² = {:.2} for {} degrees of freedom.\n\n",
        r.chi2, r.dof
    );
    s += &format!(
        "The nonlinearity is the largest |residual|, so noise biases it up: a perfectly linear DUT \
         with these u would show {:.2} ppm of full-scale output on average. A figure well above \
         that is the DUT's.\n\n",
        r.nonlinearity_noise_ppm
    );
    s += &format!(
        "| run | step | nominal ({iu}) | input ({iu}) | u | DUT mean ({ou}) | u | residual (ppm FS) | u |\n\
         |---|---|---|---|---|---|---|---|---|\n"
    );
    for st in &r.steps {
        s += &format!(
            "| {} | {} | {} | {:.9} | {:.2e} | {:.9} | {:.2e} | {:.2} | {:.2} |\n",
            st.run,
            st.step,
            st.nominal_rate,
            st.input_rate,
            st.input_rate_u,
            st.dut_mean,
            st.dut_mean_u,
            st.residual_ppm,
            st.residual_u_ppm
        );
    }
    s += "\nPlots: `output_vs_rate.png`, `residuals_ppm.png`, `dut_allan.png`.\n";
    s
}

fn plot_err(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Plot {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08)
        .max(hi.abs().max(lo.abs()) * 1e-9)
        .max(1e-300);
    (lo - pad, hi + pad)
}

fn plot_output(r: &Results, path: &Path) -> Result<(), ReportError> {
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let (x0, x1) = range(r.steps.iter().map(|s| s.input_rate));
    let (y0, y1) = range(r.steps.iter().map(|s| s.dut_mean));
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{}: output against input rate", r.dut),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(90)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc(format!("input rate, {}", r.input_unit))
        .y_desc(format!("DUT output, {}", r.output_unit))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    chart
        .draw_series(LineSeries::new(
            [x0, x1].map(|x| (x, r.scale_factor * x + r.bias)),
            &BLUE,
        ))
        .map_err(|e| plot_err(path, e))?
        .label(format!(
            "fit: SF = {:.9}, bias = {:.3e}",
            r.scale_factor, r.bias
        ))
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
    chart
        .draw_series(
            r.steps
                .iter()
                .map(|s| Circle::new((s.input_rate, s.dut_mean), 4, RED.filled())),
        )
        .map_err(|e| plot_err(path, e))?
        .label("step means")
        .legend(|(x, y)| Circle::new((x + 10, y), 4, RED.filled()));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))
}

fn plot_residuals(r: &Results, path: &Path) -> Result<(), ReportError> {
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let (x0, x1) = range(r.steps.iter().map(|s| s.input_rate));
    let (y0, y1) = range(
        r.steps
            .iter()
            .flat_map(|s| {
                [
                    s.residual_ppm - 2.0 * s.residual_u_ppm,
                    s.residual_ppm + 2.0 * s.residual_u_ppm,
                ]
            })
            .chain([0.0]),
    );
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "residuals, ppm of full-scale output (nonlinearity {:.1} ppm)",
                r.nonlinearity_ppm
            ),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc(format!("input rate, {}", r.input_unit))
        .y_desc("residual, ppm FS (bars: ±2u)")
        .draw()
        .map_err(|e| plot_err(path, e))?;
    chart
        .draw_series(LineSeries::new([(x0, 0.0), (x1, 0.0)], &BLACK))
        .map_err(|e| plot_err(path, e))?;
    chart
        .draw_series(r.steps.iter().map(|s| {
            PathElement::new(
                [
                    (s.input_rate, s.residual_ppm - 2.0 * s.residual_u_ppm),
                    (s.input_rate, s.residual_ppm + 2.0 * s.residual_u_ppm),
                ],
                RED.stroke_width(2),
            )
        }))
        .map_err(|e| plot_err(path, e))?;
    chart
        .draw_series(
            r.steps
                .iter()
                .map(|s| Circle::new((s.input_rate, s.residual_ppm), 4, RED.filled())),
        )
        .map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))
}

fn plot_allan(r: &Results, path: &Path) -> Result<(), ReportError> {
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let pts = || {
        r.steps
            .iter()
            .flat_map(|s| s.allan.iter().copied())
            .filter(|p| p.0 > 0.0 && p.1 > 0.0)
    };
    let (t0, t1) = pts().fold((f64::INFINITY, 0.0f64), |(l, h), p| {
        (l.min(p.0), h.max(p.0))
    });
    let (a0, a1) = pts().fold((f64::INFINITY, 0.0f64), |(l, h), p| {
        (l.min(p.1), h.max(p.1))
    });
    let (t0, t1, a0, a1) = if t0.is_finite() && a0.is_finite() {
        (t0 / 1.5, t1 * 1.5, a0 / 1.5, a1 * 1.5)
    } else {
        (1e-3, 1.0, 1e-6, 1.0)
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{}: Allan deviation over each dwell", r.dut),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(90)
        .build_cartesian_2d((t0..t1).log_scale(), (a0..a1).log_scale())
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("τ, s")
        .y_desc(format!("overlapping Allan deviation, {}", r.output_unit))
        .x_label_formatter(&|v| format!("{v:.3}"))
        .y_label_formatter(&|v| format!("{v:.1e}"))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    let n = r.steps.len().max(1);
    for (i, s) in r.steps.iter().enumerate() {
        let color = HSLColor(i as f64 / n as f64 * 0.8, 0.8, 0.45);
        chart
            .draw_series(LineSeries::new(
                s.allan.iter().copied().filter(|p| p.0 > 0.0 && p.1 > 0.0),
                color,
            ))
            .map_err(|e| plot_err(path, e))?
            .label(format!(
                "run {} step {} ({} {})",
                s.run, s.step, s.nominal_rate, r.input_unit
            ))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], color));
    }
    if n <= 24 {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(|e| plot_err(path, e))?;
    }
    root.present().map_err(|e| plot_err(path, e))
}
