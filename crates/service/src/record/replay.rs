//! `ratebench replay`: the recording's inputs decoded again, the recorded windows
//! re-estimated, and the result compared with the recorded estimates (see the module docs of
//! [`super`] for the cut of a recording that was not finished).

use std::io::{BufRead, Read, Write};
use std::path::Path;

use embedded_can::Frame as _;
use ratebench_candump::{Direction, Record};
use ratebench_core::Channel;
use ratebench_estimator::{EstimatesWriter, RateEstimator};
use socketcan::CanFrame;

use super::tail::{open_complete, torn_note};
use super::{ESTIMATES_CSV, META_TOML, can_file, rec_err, serial_file};
use crate::config::{EncoderTimeU, Settings};
use crate::error::ServiceError;
use crate::links::{CanDispatch, CanMessage, KvhSamples, stamp_samples};
use crate::samples::{CanStamp, Sample, SampleStore, Stamp, SyncClock, cut_before};

/// Where a recording that was not finished is cut.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cut {
    /// The earliest end of an input file, µs since the run's epoch: every input stamped
    /// before it is in the recording.
    pub t_us: u64,
    /// The input file that ends there (its name in the recording).
    pub file: String,
}

/// What a replay found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayReport {
    /// Windows re-estimated and compared (for a cut recording: those wholly before the cut).
    pub windows: usize,
    /// Windows whose CSV line differs from the recorded one (0: bit for bit).
    pub differing: usize,
    /// The first differing window: recorded line, replayed line.
    pub first_difference: Option<(String, String)>,
    /// Entries the recorder had dropped (a recording with drops cannot replay exactly);
    /// `None` when `meta.toml` does not say (a recording that was not finished).
    pub dropped: Option<u64>,
    /// `meta.toml` says `finished = true`: the run closed the recording. When false (a run
    /// killed or crashed, or no `meta.toml`), the recording is replayed up to its [`Cut`].
    pub finished: bool,
    /// The cut of a recording that was not finished (`None` when finished).
    pub cut: Option<Cut>,
    /// Recorded windows that end after the cut: not replayed.
    pub skipped_after_cut: usize,
    /// What was dropped on the way (torn last lines), each naming the file and the line.
    pub notes: Vec<String>,
}

/// What `meta.toml` says.
struct Meta {
    finished: bool,
    dropped: Option<u64>,
    epoch_unix_us: u64,
    /// How the CAN samples were stamped (`can_stamps`; absent: on receipt, as before SYNC
    /// stamps).
    can_stamps: CanStamp,
    /// How long before they were cut the windows ended (`window_lag_us`; absent: 0, as
    /// before the window lag).
    window_lag_us: u64,
    /// The margin over the least round trip beyond which a TPDO was rejected
    /// (`round_trip_margin_us`; absent: none was, as before the check).
    round_trip_margin_us: Option<u64>,
    /// Where the encoder's samples' time uncertainty came from (`encoder_time_u`, `"round_trip"`
    /// or `"learned"`; absent: `"off"`, as before it).
    encoder_time_u: EncoderTimeU,
}

fn read_meta(dir: &Path, notes: &mut Vec<String>) -> Result<Meta, ServiceError> {
    let path = dir.join(META_TOML);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            notes.push(format!(
                "{META_TOML} is missing: the recording is taken as not finished, its CAN log \
                 as stamped from the run's epoch"
            ));
            return Ok(Meta {
                finished: false,
                dropped: None,
                epoch_unix_us: 0,
                can_stamps: CanStamp::Receipt,
                window_lag_us: 0,
                round_trip_margin_us: None,
                encoder_time_u: EncoderTimeU::Off,
            });
        }
        Err(e) => return Err(rec_err(&path, e)),
    };
    let t: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| rec_err(&path, e))?;
    let uint = |key: &str| -> Result<Option<u64>, ServiceError> {
        match t.get(key) {
            None => Ok(None),
            Some(v) => v
                .as_integer()
                .and_then(|i| u64::try_from(i).ok())
                .map(Some)
                .ok_or_else(|| rec_err(&path, format!("`{key}` = {v}: expected an integer >= 0"))),
        }
    };
    Ok(Meta {
        finished: t
            .get("finished")
            .and_then(toml::Value::as_bool)
            .unwrap_or(false),
        dropped: uint("dropped")?,
        // Recordings from before the CAN log carried Unix time have none: their stamps are
        // the service's times.
        epoch_unix_us: uint("epoch_unix_us")?.unwrap_or(0),
        window_lag_us: uint("window_lag_us")?.unwrap_or(0),
        round_trip_margin_us: uint("round_trip_margin_us")?,
        encoder_time_u: match t.get("encoder_time_u") {
            None => EncoderTimeU::Off,
            Some(v) => match v.as_str() {
                Some("round_trip") => EncoderTimeU::RoundTrip,
                Some("learned") => EncoderTimeU::Learned,
                Some("off") => EncoderTimeU::Off,
                _ => {
                    return Err(rec_err(
                        &path,
                        format!(
                            "`encoder_time_u` = {v}: expected \"round_trip\", \"learned\" or \"off\""
                        ),
                    ));
                }
            },
        },
        can_stamps: match t.get("can_stamps") {
            None => CanStamp::Receipt,
            Some(v) => match v.as_str() {
                Some("sync") => CanStamp::Sync,
                Some("receipt") => CanStamp::Receipt,
                _ => {
                    return Err(rec_err(
                        &path,
                        format!("`can_stamps` = {v}: expected \"sync\" or \"receipt\""),
                    ));
                }
            },
        },
    })
}

fn parse_hex(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok())
        .collect()
}

fn to_us(s: &str) -> Option<u64> {
    let v: f64 = s.parse().ok()?;
    (v.is_finite() && v >= 0.0).then(|| (v * 1e6).round() as u64)
}

/// How a recording's CAN samples were stamped, and the round-trip margin they were judged by
/// (µs; `None`, none).
type Stamping = (CanStamp, Option<u64>, EncoderTimeU);

/// The recorded window ends in the order they were cut, and the lag they were cut with, µs:
/// what [`cut_before`] needs.
type Cuts<'a> = (&'a [u64], u64);

/// One input file read: where it ends (its last input's time, 0 when it has none).
struct InputEnd {
    file: String,
    t_us: u64,
}

/// Decodes a serial capture into `samples`, stamped as the live reader did (format B: device
/// time mapped to host time, a sample before the window cut before its read dropped, the
/// cut found from the recorded window ends and the lag they were cut with, `cuts`:
/// [`crate::clock::SerialStamper`]).
fn read_serial(
    dir: &Path,
    settings: &Settings,
    link: &crate::config::SerialConfig,
    (samples, cuts): (&mut Vec<Sample>, Cuts<'_>),
    notes: &mut Vec<String>,
) -> Result<InputEnd, ServiceError> {
    let name = serial_file(&link.name);
    let path = dir.join(&name);
    let complete = open_complete(&path)?;
    let mut kvh = KvhSamples::new(link, settings.gyro_unit());
    let mut stamper = crate::clock::SerialStamper::new((link.latency_s * 1e6).round() as u64);
    let mut last = 0;
    let mut n = 0u64;
    for (i, line) in complete.reader.lines().enumerate() {
        let line = line.map_err(|e| rec_err(&path, e))?;
        n = i as u64 + 1;
        let bad = || {
            rec_err(
                &path,
                format!("line {n}: expected `<t_us> <hex>` or `<t_us> reopen`"),
            )
        };
        let (t, rest) = line.split_once(' ').ok_or_else(bad)?;
        let t: u64 = t.parse().map_err(|_| bad())?;
        if rest == "reopen" {
            kvh.reopened();
        } else {
            let from = samples.len();
            kvh.feed(&parse_hex(rest).ok_or_else(bad)?, t, samples);
            let cut = cut_before(cuts.0, cuts.1, t);
            stamper.stamp(samples, from, cut);
        }
        last = t;
    }
    if complete.torn_bytes > 0 {
        notes.push(torn_note(&path, n + 1, complete.torn_bytes));
    }
    Ok(InputEnd {
        file: name,
        t_us: last,
    })
}

/// Decodes the received frames of a CAN log into `samples`, stamped by the SYNCs sent before
/// them in the log and the windows cut before them, found from the recorded window ends
/// and lag `cuts` (as live: see [`crate::samples::SyncClock`]); the samples of a TPDO
/// rejected for its slow round trip go to `rejected` instead (their channel and their SYNC's
/// time, as live stores them: [`SampleStore::reject`]). Its end is its last received frame's
/// (frames sent are not inputs, and come from other tasks).
fn read_can(
    dir: &Path,
    settings: &Settings,
    (link, epoch_unix_us, (mode, margin, time_u), cuts): (&str, u64, Stamping, Cuts<'_>),
    (samples, rejected): (&mut Vec<Sample>, &mut Vec<(Channel, u64)>),
    notes: &mut Vec<String>,
) -> Result<InputEnd, ServiceError> {
    let name = can_file(link);
    let path = dir.join(&name);
    let complete = open_complete(&path)?;
    let mut dispatch = CanDispatch::from_settings(settings)?
        .with_mode(mode)
        .with_round_trip_margin(margin)
        .with_time_u(time_u, settings);
    let mut clock = SyncClock::new(dispatch.stamping.clone());
    let mut reader = ratebench_candump::Reader::<_, CanFrame>::new(complete.reader);
    let mut last = 0;
    loop {
        match reader.next_ref() {
            Ok(None) => break,
            Ok(Some(e)) => {
                if e.direction == Some(Direction::Tx) {
                    // The SYNCs, recorded by the writer as they went out, in stamping order.
                    if let Record::Frame(f) = e.record
                        && ratebench_canopen::standard_data_id(&f)
                            == Some(ratebench_canopen::sync::SYNC_COB_ID)
                    {
                        let t = e.timestamp_us.saturating_sub(epoch_unix_us);
                        clock.replayed(t, f.data().first().copied());
                    }
                    continue;
                }
                let Some(t) = e.timestamp_us.checked_sub(epoch_unix_us) else {
                    let ts = e.timestamp_us;
                    return Err(rec_err(
                        &path,
                        format!(
                            "line {}: time stamp {}.{:06} is before the run's epoch \
                             ({META_TOML}: epoch_unix_us = {epoch_unix_us})",
                            reader.line_no(),
                            ts / 1_000_000,
                            ts % 1_000_000
                        ),
                    ));
                };
                if let Record::Frame(f) = e.record
                    && !f.is_remote_frame()
                {
                    let mut msg = dispatch.dispatch(&f, t);
                    let channels: Vec<Channel> = match &msg {
                        CanMessage::Samples(s) => s.iter().map(|s| s.channel).collect(),
                        _ => Vec::new(),
                    };
                    let cut = cut_before(cuts.0, cuts.1, t);
                    let stamp = stamp_samples(&mut clock, &f, (t, cut), &mut msg);
                    if let CanMessage::Samples(s) = msg {
                        samples.extend(s);
                    }
                    if let Some(Stamp::SlowRoundTrip { sync_us, .. }) = stamp {
                        rejected.extend(channels.into_iter().map(|c| (c, sync_us)));
                    }
                }
                last = t;
            }
            Err(e) => return Err(rec_err(&path, e)),
        }
    }
    if complete.torn_bytes > 0 {
        notes.push(torn_note(&path, reader.line_no() + 1, complete.torn_bytes));
    }
    Ok(InputEnd {
        file: name,
        t_us: last,
    })
}

/// Every input file decoded into a store of samples, and where each file ends.
fn read_inputs(
    dir: &Path,
    settings: &Settings,
    (epoch_unix_us, can_stamps, cuts): (u64, Stamping, Cuts<'_>),
    notes: &mut Vec<String>,
) -> Result<(SampleStore, Vec<InputEnd>), ServiceError> {
    let mut store = SampleStore::new(settings.timeouts_us(), u64::MAX);
    let mut samples: Vec<Sample> = Vec::new();
    let mut rejected: Vec<(Channel, u64)> = Vec::new();
    let mut ends: Vec<InputEnd> = Vec::new();
    for s in &settings.service.serial {
        ends.push(read_serial(dir, settings, s, (&mut samples, cuts), notes)?);
    }
    if let Some(can) = &settings.service.can {
        ends.push(read_can(
            dir,
            settings,
            (&can.name, epoch_unix_us, can_stamps, cuts),
            (&mut samples, &mut rejected),
            notes,
        )?);
    }
    for (c, t) in rejected {
        store.reject(c, t);
    }
    // The live store took samples in receipt order; per channel that is time order.
    samples.sort_by_key(|s| s.t_us);
    for s in samples {
        store.push(s);
    }
    Ok((store, ends))
}

/// Re-runs `estimator` over the recording in `dir` made with `settings`, writes the estimates
/// CSV to `out`, and compares it with the recorded one line by line.
///
/// A recording that was not finished is replayed up to its cut (see the module docs): the
/// windows that end after it are counted in [`ReplayReport::skipped_after_cut`], not compared.
/// A torn last line of any file is dropped with a note; a bad line elsewhere is an error
/// naming the file and the line.
pub fn replay(
    dir: &Path,
    settings: &Settings,
    mut estimator: Box<dyn RateEstimator>,
    out: impl Write,
) -> Result<ReplayReport, ServiceError> {
    let mut notes = Vec::new();
    let meta = read_meta(dir, &mut notes)?;
    let est_path = dir.join(ESTIMATES_CSV);
    let mut complete = open_complete(&est_path)?;
    let mut text = String::new();
    complete
        .reader
        .read_to_string(&mut text)
        .map_err(|e| rec_err(&est_path, e))?;
    // The windows' ends, in the order they were cut: the serial and CAN stamps depend on them.
    let window_ends: Vec<u64> = text
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(1).and_then(to_us))
        .collect();
    let (mut store, ends) = read_inputs(
        dir,
        settings,
        (
            meta.epoch_unix_us,
            (
                meta.can_stamps,
                meta.round_trip_margin_us,
                meta.encoder_time_u,
            ),
            (&window_ends, meta.window_lag_us),
        ),
        &mut notes,
    )?;
    let cut = if meta.finished {
        None
    } else {
        ends.into_iter().min_by_key(|e| e.t_us).map(|e| Cut {
            t_us: e.t_us,
            file: e.file,
        })
    };

    let mut lines = text.lines();
    let header = lines.next();
    if complete.torn_bytes > 0 {
        let n = text.lines().count() as u64 + 1;
        notes.push(torn_note(&est_path, n, complete.torn_bytes));
    }
    if header.is_none() {
        notes.push(format!(
            "{ESTIMATES_CSV} has no header line: no window to replay"
        ));
    }
    let channels: Vec<Channel> = Channel::ALL
        .into_iter()
        .filter(|c| settings.bench.channels.has(*c))
        .collect();
    let mut replayed: Vec<u8> = Vec::new();
    let mut w =
        EstimatesWriter::with_rejections(&mut replayed, &channels).map_err(|e| rec_err(dir, e))?;
    let mut report = ReplayReport {
        windows: 0,
        differing: 0,
        first_difference: None,
        dropped: meta.dropped,
        finished: meta.finished,
        cut,
        skipped_after_cut: 0,
        notes: Vec::new(),
    };
    let mut recorded_lines = Vec::new();
    for (i, line) in lines.enumerate() {
        let mut f = line.split(',');
        let (Some(a), Some(b)) = (f.next().and_then(to_us), f.next().and_then(to_us)) else {
            return Err(rec_err(
                &est_path,
                format!("line {}: expected t_start,t_end in s", i + 2),
            ));
        };
        // Once a window is past the cut, so is every later one (the estimator's state runs
        // through the windows in order).
        if report.skipped_after_cut > 0 || report.cut.as_ref().is_some_and(|c| b > c.t_us) {
            report.skipped_after_cut += 1;
            continue;
        }
        let (rows, _) = store.window(a, b);
        let slow_round_trip = Channel::ALL.map(|c| store.rejected_in(c, a, b));
        let before = estimator.rejections();
        let est = estimator.estimate(
            crate::samples::seconds(a),
            crate::samples::seconds(b),
            &rows,
        );
        let refused = estimator.rejections().since(&before);
        let rejected = super::window_rejections(&refused, &slow_round_trip);
        w.write_totals(&est, &rejected)
            .map_err(|e| rec_err(dir, e))?;
        recorded_lines.push(line);
        report.windows += 1;
    }
    w.finish().map_err(|e| rec_err(dir, e))?;
    compare(header, &replayed, &recorded_lines, &mut report);
    let mut out = out;
    out.write_all(&replayed).map_err(|e| rec_err(dir, e))?;
    out.flush().map_err(|e| rec_err(dir, e))?;
    report.notes = notes;
    Ok(report)
}

/// The columns a recording's estimates CSV may lack: those added to the layout after
/// recordings were made with it (the `rejected_<ch>` counts, the uncertainties' split
/// `ur_*,us_*`).
fn added_later(column: &str) -> bool {
    ["rejected_", "ur_", "us_"]
        .iter()
        .any(|p| column.starts_with(p))
}

/// Where the columns of a recorded header `recorded` are in the replayed header `replayed`,
/// when it is an older layout of it: its columns are the replayed ones, in the same order,
/// less some that were added later ([`added_later`]). `None` when it is the same header, or
/// not such a layout.
fn older_layout(recorded: &str, replayed: &str) -> Option<Vec<usize>> {
    if recorded == replayed {
        return None;
    }
    let names: Vec<&str> = replayed.split(',').collect();
    let mut at = Vec::new();
    let mut next = 0;
    for c in recorded.split(',') {
        let i = next + names.get(next..)?.iter().position(|n| *n == c)?;
        if names[next..i].iter().any(|n| !added_later(n)) {
            return None;
        }
        at.push(i);
        next = i + 1;
    }
    names[next..].iter().all(|n| added_later(n)).then_some(at)
}

/// Compares the replayed estimates CSV `replayed` with the recorded `header` and lines,
/// counting the differing ones in `report`. A recording of an older layout (made before
/// columns were added: the `rejected_<ch>` counts, the uncertainties' split) is compared on
/// its own columns: each replayed line is cut to the recorded header's columns, picked by
/// name ([`older_layout`]).
fn compare(
    header: Option<&str>,
    replayed: &[u8],
    recorded_lines: &[&str],
    report: &mut ReplayReport,
) {
    let replayed_text = String::from_utf8_lossy(replayed);
    let mut rl = replayed_text.lines();
    let replayed_header = rl.next();
    let older = header
        .zip(replayed_header)
        .and_then(|(h, r)| older_layout(h, r));
    let cut_to = |line: &'_ str| -> String {
        match &older {
            Some(at) => {
                let f: Vec<&str> = line.split(',').collect();
                at.iter()
                    .map(|&i| f.get(i).copied().unwrap_or(""))
                    .collect::<Vec<_>>()
                    .join(",")
            }
            None => line.to_string(),
        }
    };
    if let Some(h) = header
        && replayed_header.map(cut_to).as_deref() != Some(h)
    {
        report.differing += 1;
        report.first_difference = Some((h.to_string(), replayed_header.unwrap_or("").into()));
    }
    for (rec, rep) in recorded_lines.iter().zip(rl) {
        let rep = cut_to(rep);
        if *rec != rep {
            report.differing += 1;
            if report.first_difference.is_none() {
                report.first_difference = Some((rec.to_string(), rep));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::older_layout;

    const NOW: &str = "t_start,t_end,omega,u_omega,omega_gyro,u_gyro,weight_gyro,rejected_gyro,\
                       ur_omega,us_omega,ur_gyro,us_gyro";

    /// The layouts recordings were made in are picked by name from today's; the same header
    /// is not an older one, nor one that lacks, renames or reorders a column that was always
    /// there, nor one with a column of its own.
    #[test]
    fn an_older_layout_lacks_only_columns_added_later() {
        let pick = |h: &str| older_layout(h, NOW);
        assert_eq!(pick(NOW), None);
        // Before the counts: the split moves back by one column.
        let before_counts = NOW.replace(",rejected_gyro", "");
        assert_eq!(
            pick(&before_counts),
            Some((0..7).chain(8..12).collect::<Vec<_>>())
        );
        // Before the split as well: the first seven.
        let first = "t_start,t_end,omega,u_omega,omega_gyro,u_gyro,weight_gyro";
        assert_eq!(pick(first), Some((0..7).collect::<Vec<_>>()));
        for bad in [
            "t_start,t_end,omega,u_omega,omega_gyro,u_gyro",
            "t_start,t_end,omega,u_omega,omega_gyro,weight_gyro,u_gyro",
            "t_start,t_end,omega,u_omega,omega_gyro,u_gyro,weight_gyro,refused_gyro",
            "t_start,t_end,omega,u_omega,omega_gyro,u_gyro,weight_gyro,ur_gyro,ur_omega",
        ] {
            assert_eq!(pick(bad), None, "{bad}");
        }
    }
}
