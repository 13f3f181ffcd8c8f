//! What the Monte Carlo tests share.

use ratebench_sequence::Results;
use ratebench_sequence::analysis::{FitPoint, FitSummary, fit_summary};

/// The estimand of a run: the same fits (`fit_summary`) on the noise-free step values
/// `exact` (`(x, y)` per step, in the results' order) with the run's own stated u.
pub fn estimand(results: &Results, exact: &[(f64, f64)], full_scale: f64) -> FitSummary {
    let points: Vec<FitPoint> = results
        .steps
        .iter()
        .zip(exact)
        .map(|(s, &(x, y))| FitPoint {
            x,
            ux: s.input_rate_u,
            y,
            uy: s.dut_mean_u,
        })
        .collect();
    fit_summary(&points, full_scale).expect("the noise-free fit")
}
