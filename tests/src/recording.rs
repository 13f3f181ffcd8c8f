//! Reading a recording folder: the CAN log (candump format, Unix time), its epoch
//! (`meta.toml`) and the estimates CSV.

use std::path::Path;

use socketcan::CanFrame;

use crate::error::{HarnessError, io};

/// One line of a recording's `can-<link>.log`.
#[derive(Debug, Clone, Copy)]
pub struct LoggedFrame {
    /// µs since the run's epoch (the service's clock): the log's Unix time stamp less the
    /// run's epoch ([`recording_epoch_us`]).
    pub t_us: u64,
    /// The frame.
    pub frame: CanFrame,
    /// Sent by the service (`T`) rather than received (`R`).
    pub sent: bool,
}

/// The run's epoch in Unix time, µs (`epoch_unix_us` in the recording's `meta.toml`; 0 for
/// a recording from before the CAN log carried Unix time).
pub fn recording_epoch_us(dir: &Path) -> Result<u64, HarnessError> {
    let path = dir.join("meta.toml");
    let text = std::fs::read_to_string(&path).map_err(io(format!("reading {}", path.display())))?;
    for (i, line) in text.lines().enumerate() {
        if let Some(v) = line.strip_prefix("epoch_unix_us = ") {
            return v.trim().parse().map_err(|_| HarnessError::Recording {
                path: path.display().to_string(),
                line_no: i + 1,
                why: format!("epoch_unix_us = {v}: not an integer"),
            });
        }
    }
    Ok(0)
}

/// Reads a recording's CAN log, its times on the service's clock (the folder's `meta.toml`
/// gives the epoch).
pub fn read_can_log(path: &Path) -> Result<Vec<LoggedFrame>, HarnessError> {
    let epoch = recording_epoch_us(path.parent().unwrap_or(Path::new(".")))?;
    let text = std::fs::read_to_string(path).map_err(io(format!("reading {}", path.display())))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let e: ratebench_candump::Entry<CanFrame> =
            ratebench_candump::parse_line(line, i as u64 + 1).map_err(|e| {
                HarnessError::Recording {
                    path: path.display().to_string(),
                    line_no: i + 1,
                    why: e.to_string(),
                }
            })?;
        if let ratebench_candump::Record::Frame(frame) = e.record {
            let t_us =
                e.timestamp_us
                    .checked_sub(epoch)
                    .ok_or_else(|| HarnessError::Recording {
                        path: path.display().to_string(),
                        line_no: i + 1,
                        why: format!("time stamp before the run's epoch ({epoch} µs)"),
                    })?;
            out.push(LoggedFrame {
                t_us,
                frame,
                sent: e.direction == Some(ratebench_candump::Direction::Tx),
            });
        }
    }
    Ok(out)
}

/// One row of a recording's `estimates.csv`: the window and the fused rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateRow {
    /// Window start, s (the service's clock).
    pub t_start: f64,
    /// Window end, s.
    pub t_end: f64,
    /// Fused rate, rad/s (`None`: no estimate for this window).
    pub omega: Option<f64>,
}

/// Reads the time and fused columns of an estimates CSV.
pub fn read_estimates(path: &Path) -> Result<Vec<EstimateRow>, HarnessError> {
    let text = std::fs::read_to_string(path).map_err(io(format!("reading {}", path.display())))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let bad = |why: &str| HarnessError::Recording {
            path: path.display().to_string(),
            line_no: i + 1,
            why: why.to_string(),
        };
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 4 {
            return Err(bad("fewer than 4 fields"));
        }
        let num = |s: &str| s.parse::<f64>().map_err(|_| bad("a field is not a number"));
        out.push(EstimateRow {
            t_start: num(f[0])?,
            t_end: num(f[1])?,
            omega: if f[2].is_empty() {
                None
            } else {
                Some(num(f[2])?)
            },
        });
    }
    Ok(out)
}
