//! `ratebench estimate`: runs one estimation method over the windows of a samples CSV and writes
//! the estimates CSV.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use anyhow::Context;
use ratebench_core::samples::{Column, SampleColumns, read_columns, read_samples};
use ratebench_core::{BenchConfig, Channel, SampleRow};
use ratebench_estimator::{
    ChannelStatus, EstimatesWriter, EstimatorSettings, Method, Rejections, WindowEstimate, build,
};

/// Flags of `ratebench estimate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Bench configuration (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Samples CSV to read.
    #[arg(long)]
    pub input: PathBuf,
    /// Estimates CSV to write.
    #[arg(long)]
    pub output: PathBuf,
    /// Estimation method: ml, ml-paper, mean, switching, ivw, kalman (default: the config's
    /// `estimator.method`, else ml).
    #[arg(long)]
    pub method: Option<String>,
}

/// How many more windows than sample rows a recording may span: every window, an empty one too,
/// gets an estimate in memory, so a time stamp far off (`t` jumping to 1e9 s in a three-row
/// file) would otherwise ask for billions of windows and abort the process out of memory. A
/// million empty windows is 28 h of gaps at 0.1 s windows (about 300 MB of estimates).
pub(crate) const MAX_EMPTY_WINDOWS: u64 = 1_000_000;

/// Loads the config (with its calibration files applied) and the samples, warning about sample
/// columns of channels the config does not use (they are ignored, so they are named); refuses a
/// recording that spans more than [`MAX_EMPTY_WINDOWS`] windows beyond its number of rows.
pub(crate) fn load(config: &Path, input: &Path) -> anyhow::Result<(BenchConfig, Vec<SampleRow>)> {
    let config = ratebench_estimator::load_config(config)?;
    let rows = read_samples(input)?;
    if let (Some(first), Some(last)) = (rows.first(), rows.last()) {
        check_span(input, &config, first.t, last.t, rows.len())?;
    }
    for c in Channel::ALL {
        if !config.channels.has(c) && rows.iter().any(|r| r.get(c).is_some()) {
            warn_unused(input, &config, c);
        }
    }
    Ok((config, rows))
}

/// [`load`] as columns: `t`, the configured channels' columns and, with an encoder,
/// `encoder_time_u` only (every field still checked), for `estimate`, which cuts its windows'
/// rows from them.
fn load_columns(config: &Path, input: &Path) -> anyhow::Result<(BenchConfig, SampleColumns)> {
    let config = ratebench_estimator::load_config(config)?;
    let mut wanted: Vec<Column> = channels_in_use(&config)
        .into_iter()
        .map(Column::Channel)
        .collect();
    // The encoder samples' own time uncertainty, where the file has it.
    if config.channels.has(Channel::Encoder) {
        wanted.push(Column::EncoderTimeU);
    }
    let cols = read_columns(input, &wanted)?;
    if let (Some(first), Some(last)) = (cols.t.first(), cols.t.last()) {
        check_span(input, &config, *first, *last, cols.len())?;
    }
    for c in Channel::ALL {
        if !config.channels.has(c) && cols.has_values(Column::Channel(c)) {
            warn_unused(input, &config, c);
        }
    }
    Ok((config, cols))
}

/// Refuses a recording from `first` to `last` s in `rows` rows that spans more than
/// [`MAX_EMPTY_WINDOWS`] windows beyond its number of rows.
fn check_span(
    input: &Path,
    config: &BenchConfig,
    first: f64,
    last: f64,
    rows: usize,
) -> anyhow::Result<()> {
    // The reader guarantees finite, increasing times; the config a window > 0.
    let spanned = ((last - first) / config.window_s).floor() + 1.0;
    let allowed = rows as u64 + MAX_EMPTY_WINDOWS;
    anyhow::ensure!(
        spanned <= allowed as f64,
        "{}: t runs from {} s to {} s: {spanned:e} windows of {} s for {} rows; at most \
         {MAX_EMPTY_WINDOWS} more windows than rows are allowed (a time stamp far off, or \
         a recording to split at its gaps)",
        input.display(),
        first,
        last,
        config.window_s,
        rows
    );
    Ok(())
}

fn warn_unused(input: &Path, config: &BenchConfig, c: Channel) {
    tracing::warn!(
        "{}: column `{}` has samples but channel `{c}` is not configured in {}: ignored",
        input.display(),
        c.sample_column(),
        config.file
    );
}

/// The channels the config uses, in the fixed order.
pub(crate) fn channels_in_use(config: &BenchConfig) -> Vec<Channel> {
    Channel::ALL
        .into_iter()
        .filter(|c| config.channels.has(*c))
        .collect()
}

/// Runs the command.
pub fn run(args: Args) -> anyhow::Result<()> {
    let (config, cols) = load_columns(&args.config, &args.input)?;
    let method = match &args.method {
        Some(m) => m.parse::<Method>().context("--method")?,
        None => EstimatorSettings::from_config(&config)?.method,
    };
    let mut est = build(method, &config)?;
    let mut out = Vec::new();
    let mut refused = Vec::new();
    // One window's rows at a time, from the columns.
    let mut rows: Vec<SampleRow> = Vec::new();
    for w in ratebench_estimator::window::windows_by(&cols.t, |&t| t, config.window_s) {
        rows.clear();
        rows.extend(w.rows.map(|i| cols.row(i)));
        let before = est.rejections();
        out.push(est.estimate(w.t_start, w.t_end, &rows));
        refused.push(est.rejections().since(&before));
    }
    let channels = channels_in_use(&config);
    write_counted(&args.output, &channels, &out, &refused)?;
    let with = out.iter().filter(|w| w.fused.is_some()).count();
    let rejected = out
        .iter()
        .flat_map(|w| w.channels.iter().flatten())
        .filter(|c| matches!(c.status, ChannelStatus::Rejected(_)))
        .count();
    crate::out::note!(
        "{method}: {} windows of {} s, {with} with an estimate, {} without; {rejected} channel-windows rejected; wrote {}",
        out.len(),
        config.window_s,
        out.len() - with,
        args.output.display()
    );
    let total = est.rejections();
    for c in channels {
        let i = c.index();
        if total.total(c) > 0 {
            crate::out::note!(
                "{c}: refused {} samples out of range, {} stuck, {} spikes; left out {} windows for a suspect edge sample, {} as inconsistent",
                total.out_of_range[i],
                total.stuck[i],
                total.spikes[i],
                total.edge_suspect[i],
                total.inconsistent[i]
            );
        }
    }
    Ok(())
}

/// Writes the estimates CSV to `path` with the `rejected_<ch>` columns, `refused[k]` what was
/// refused in window `k`.
fn write_counted(
    path: &Path,
    channels: &[Channel],
    out: &[WindowEstimate],
    refused: &[Rejections],
) -> anyhow::Result<()> {
    let ctx = || format!("{}: cannot write the estimates", path.display());
    let file = File::create(path).with_context(ctx)?;
    let mut w =
        EstimatesWriter::with_rejections(BufWriter::new(file), channels).with_context(ctx)?;
    for (e, r) in out.iter().zip(refused) {
        w.write_counted(e, r).with_context(ctx)?;
    }
    w.finish().with_context(ctx)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const CONFIG: &str = r#"
[bench]
radius_m = 0.2
sample_rate_hz = 100
window_s = 0.1
[channels.gyro]
sigma = 0.01
[channels.encoder]
sigma = 1e-4
"#;

    fn setup(samples: &str) -> (tempfile::TempDir, Args) {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("bench.toml"), CONFIG).unwrap();
        std::fs::write(dir.path().join("samples.csv"), samples).unwrap();
        let args = Args {
            config: dir.path().join("bench.toml"),
            input: dir.path().join("samples.csv"),
            output: dir.path().join("est.csv"),
            method: None,
        };
        (dir, args)
    }

    fn samples(n: usize) -> String {
        let mut s = String::from("t,gyro,encoder,omega_true\n");
        for k in 0..n {
            let t = k as f64 * 0.01;
            let noise = if k % 2 == 0 { 0.004 } else { -0.004 };
            s.push_str(&format!(
                "{t},{},{},0.5\n",
                0.5 + noise,
                (0.5 * t) % std::f64::consts::TAU
            ));
        }
        s
    }

    /// `run`, which cuts each window's rows from the columns, writes the file the rows read
    /// whole would give, byte for byte (with a channel the config does not use in the file).
    #[test]
    fn the_columns_give_the_estimates_of_the_rows() {
        let mut text = String::from("t,gyro,accel_tangential,encoder,omega_true\n");
        for k in 0..3000usize {
            let t = k as f64 * 0.01;
            let noise = [0.004, -0.003, 0.001, -0.002][k % 4];
            let gyro = if k % 17 == 3 {
                String::new()
            } else {
                format!("{}", 0.5 + noise)
            };
            text.push_str(&format!(
                "{t},{gyro},{},{},0.5\n",
                1e-4 * noise,
                (0.5 * t + 1e-4 * noise) % std::f64::consts::TAU
            ));
        }
        let (dir, args) = setup(&text);
        let (config, rows) = load(&args.config, &args.input).unwrap();
        let mut est = build(
            EstimatorSettings::from_config(&config).unwrap().method,
            &config,
        )
        .unwrap();
        let (mut out, mut refused) = (Vec::new(), Vec::new());
        for w in ratebench_estimator::windows(&rows, config.window_s) {
            let before = est.rejections();
            out.push(est.estimate(w.t_start, w.t_end, &rows[w.rows]));
            refused.push(est.rejections().since(&before));
        }
        let expected = dir.path().join("expected.csv");
        write_counted(&expected, &channels_in_use(&config), &out, &refused).unwrap();
        let output = args.output.clone();
        run(args).unwrap();
        let (a, b) = (
            std::fs::read(&output).unwrap(),
            std::fs::read(&expected).unwrap(),
        );
        assert!(a.len() > 10_000 && out.iter().filter(|w| w.fused.is_some()).count() > 250);
        assert!(a == b, "the estimates differ");
    }

    #[test]
    fn a_time_stamp_far_off_is_refused_before_the_windows_are_made() {
        // Three rows spanning 1e10 windows: this aborted the process out of memory.
        let (dir, args) =
            setup("t,gyro,encoder,omega_true\n0,0.5,0,0.5\n0.01,0.5,0.005,0.5\n1e9,0.5,0.01,0.5\n");
        let e = run(args).unwrap_err().to_string();
        for want in [
            "samples.csv",
            "1000000000 s",
            "1e10 windows",
            "3 rows",
            "1000000 more",
        ] {
            assert!(e.contains(want), "`{want}` missing from {e}");
        }
        assert!(!dir.path().join("est.csv").exists());
        // A million empty windows beyond the rows is still fine.
        let (_dir, args) = setup(&format!(
            "t,gyro,encoder,omega_true\n0,0.5,0,0.5\n{},0.5,0.01,0.5\n",
            0.1 * (MAX_EMPTY_WINDOWS as f64)
        ));
        run(args).unwrap();
    }

    #[test]
    fn writes_estimates_for_every_window() {
        let (_dir, args) = setup(&samples(40));
        let out = args.output.clone();
        run(args).unwrap();
        let text = std::fs::read_to_string(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "t_start,t_end,omega,u_omega,omega_gyro,u_gyro,weight_gyro,omega_encoder,u_encoder,weight_encoder,rejected_gyro,rejected_encoder,ur_omega,us_omega,ur_gyro,us_gyro,ur_encoder,us_encoder"
        );
        assert_eq!(lines.len(), 5);
        for l in &lines[1..] {
            let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            assert!((f[2] - 0.5).abs() < 4.0 * f[3], "{l}");
            assert!((f[6] + f[9] - 1.0).abs() < 1e-12);
            // u² = ur² + us², for the fused rate, the gyro and the encoder; the encoder has
            // no per-run bias.
            for (u, ur, us) in [(3, 12, 13), (5, 14, 15), (8, 16, 17)] {
                let rel = (f[ur].hypot(f[us]) - f[u]).abs() / f[u];
                assert!(rel < 1e-12, "{l}: column {u}");
            }
            assert_eq!(f[17], 0.0, "{l}");
        }
    }

    #[test]
    fn bad_input_names_file_line_and_column() {
        let mut text = samples(10);
        text = text.replacen("0.504", "NaN", 1);
        let (_dir, args) = setup(&text);
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(
            e.contains("samples.csv:2, column 2 (`gyro`)") && e.contains("not finite"),
            "{e}"
        );

        let (_dir, args) = setup("t,gyro\n0.02,1\n0.01,1\n");
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(
            e.contains("samples.csv:3") && e.contains("does not increase"),
            "{e}"
        );

        let (_dir, args) = setup("t,gyro,magnetometer\n");
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(e.contains("unknown column `magnetometer`"), "{e}");

        let (_dir, mut args) = setup(&samples(10));
        args.method = Some("median".into());
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(
            e.contains("--method") && e.contains("unknown method `median`"),
            "{e}"
        );

        let (dir, args) = setup(&samples(10));
        std::fs::write(
            dir.path().join("bench.toml"),
            CONFIG.replace("radius_m = 0.2\n", ""),
        )
        .unwrap();
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(e.contains("bench.radius_m") && e.contains("missing"), "{e}");

        let (dir, args) = setup(&samples(10));
        std::fs::write(
            dir.path().join("bench.toml"),
            CONFIG.replace("sigma = 0.01", "sigma = -0.01"),
        )
        .unwrap();
        let e = format!("{:#}", run(args).unwrap_err());
        assert!(
            e.contains("channels.gyro.sigma") && e.contains("-0.01"),
            "{e}"
        );
    }

    #[test]
    fn all_missing_windows_are_written_empty() {
        let mut s = String::from("t,gyro,encoder\n");
        for k in 0..20 {
            let t = k as f64 * 0.01;
            if k < 10 {
                s.push_str(&format!("{t},0.5,{}\n", 0.5 * t));
            } else {
                s.push_str(&format!("{t},,\n"));
            }
        }
        let (_dir, args) = setup(&s);
        let out = args.output.clone();
        run(args).unwrap();
        let text = std::fs::read_to_string(out).unwrap();
        let last = text.lines().nth(2).unwrap();
        // The rates and uncertainties are empty, the rejection counts (the next two) 0, and
        // the uncertainties' split (the last six) empty.
        let f: Vec<&str> = last.split(',').collect();
        assert_eq!(f.len(), 18, "{last}");
        assert_eq!(
            f[2..10].iter().filter(|f| !f.is_empty()).count(),
            0,
            "{last}"
        );
        assert_eq!(&f[10..12], ["0", "0"], "{last}");
        assert!(f[12..].iter().all(|f| f.is_empty()), "{last}");
    }
}
