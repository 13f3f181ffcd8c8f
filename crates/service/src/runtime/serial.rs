//! The reader of one serial link: KVH frames into samples.
//!
//! Time stamps: a read is stamped when it returns (under the sample store's lock, strictly
//! after the end of the latest window cut). A format B frame's samples then take the frame's
//! device time mapped to host time by the link's offset-and-drift estimator (the lower
//! envelope of receipt minus device time, [`crate::clock::SerialStamper`]): the instant the IMU
//! sampled, not the instant its bytes were read. Format A frames have no device time and keep
//! the read's time. The recording stores each read's bytes and receipt time, from which replay
//! recomputes the same mapping. Restarts of the device clock's estimate (a device reset, a
//! reopened link) are counted and logged, as are the samples dropped because their device
//! time fell in a window already cut, and the frames whose device time the clock rejected.

use std::sync::Arc;
use std::time::Duration;

use ratebench_kvh::command::{BitMessage, Command, Reply};
use ratebench_kvh::{Decoder, DecoderStats, Formats, StreamDecoder};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use super::reconnect::{Session, reconnecting};
use super::shared::{Shared, lock};
use crate::clock::SerialStamper;
use crate::config::{KvhFormat, SerialConfig, Settings};
use crate::links::{KvhSamples, SerialLink, SerialStream};
use crate::samples::Sample;

/// Reads serial link `index` into the sample store (and the recording) until `cancel`,
/// reopening it when it fails or ends. A read is stamped when it returns.
pub(super) async fn serial_task(
    shared: Arc<Shared>,
    settings: Arc<Settings>,
    index: usize,
    link: SerialLink,
    cancel: CancellationToken,
) {
    let name = link.config.name.clone();
    let gyro_unit = settings.gyro_unit();
    let mut reader = Reader {
        shared: &shared,
        name: &name,
        index,
        kvh: KvhSamples::new(&link.config, gyro_unit),
        config: &link.config,
        buf: vec![0u8; 4096],
        samples: Vec::with_capacity(64),
        last: Default::default(),
        stamper: SerialStamper::new((link.config.latency_s * 1e6).round() as u64),
        logged: StampCounts::default(),
    };
    reader.last = *reader.kvh.stats();
    let opener = &link.opener;
    reconnecting(
        &name,
        &opener.describe(),
        &shared.metrics,
        &cancel,
        || opener.open(),
        &mut reader,
    )
    .await;
}

impl Session for Reader<'_> {
    type Conn = SerialStream;

    async fn run(&mut self, mut stream: SerialStream, reopened: bool, cancel: &CancellationToken) {
        let mut rest = Vec::new();
        if self.config.verify {
            let checked = tokio::select! {
                r = verify(&mut stream, self.config) => r,
                () = cancel.cancelled() => return,
            };
            let errors = |e: Option<&String>| {
                let mut live = lock(&self.shared.live);
                let m = &mut live.status.link_errors;
                match e {
                    Some(e) => m.insert(self.name.to_string(), e.clone()),
                    None => m.remove(self.name),
                };
            };
            match checked {
                Ok(r) => {
                    tracing::info!(link = %self.name, "IMU check passed: BIT, data rate, format");
                    errors(None);
                    rest = r;
                }
                Err(e) => {
                    tracing::error!(link = %self.name, "IMU check failed, link kept out: {e}");
                    errors(Some(&e));
                    // The open succeeded, so the back-off was reset: wait here, not to
                    // hammer the IMU (and the log) with checks.
                    tokio::select! {
                        () = tokio::time::sleep(RECHECK_AFTER) => {}
                        () = cancel.cancelled() => {}
                    }
                    return;
                }
            }
        }
        if reopened {
            self.kvh.reopened();
            if let Some(r) = &self.shared.recorder {
                r.reopen(self.index, self.shared.now_us());
            }
        }
        for chunk in rest.chunks(self.buf.len()) {
            self.buf[..chunk.len()].copy_from_slice(chunk);
            self.take(chunk.len());
        }
        self.read_until_closed(stream, cancel).await;
    }
}

/// The decoding state of one serial link, kept across reopenings.
struct Reader<'a> {
    shared: &'a Shared,
    name: &'a str,
    index: usize,
    kvh: KvhSamples,
    config: &'a SerialConfig,
    buf: Vec<u8>,
    samples: Vec<Sample>,
    /// The decoder's counters when last counted into the metrics.
    last: DecoderStats,
    /// The format B stamps (kept across reopenings: a reopened link whose device clock jumped
    /// restarts the estimate itself).
    stamper: SerialStamper,
    /// The stamper's counters when last logged and counted.
    logged: StampCounts,
}

/// A [`SerialStamper`]'s counters, as last logged and counted into the metrics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct StampCounts {
    /// Times the device clock's estimate started again.
    restarts: u64,
    /// Samples dropped as late.
    late: u64,
    /// Frames dropped as late.
    late_frames: u64,
    /// Frames rejected for their device time.
    rejected: u64,
}

impl Reader<'_> {
    /// Reads `stream` until it ends or fails, or `cancel`.
    async fn read_until_closed(&mut self, mut stream: SerialStream, cancel: &CancellationToken) {
        let name = self.name;
        loop {
            let read = tokio::select! {
                r = stream.read(&mut self.buf) => r,
                () = cancel.cancelled() => return,
            };
            let n = match read {
                Ok(0) => {
                    tracing::warn!(link = %name, "link closed");
                    return;
                }
                Ok(n) => n,
                Err(e) => {
                    tracing::warn!(link = %name, "read failed: {e}");
                    return;
                }
            };
            self.take(n);
        }
    }

    /// Decodes the `n` bytes just read into the store, records them and counts them.
    fn take(&mut self, n: usize) {
        let shared = self.shared;
        let last = self.last;
        let t_us = {
            let mut store = lock(&shared.store);
            // The end of the latest window cut (a sample is never stamped before it).
            let cut = store.cut_end();
            // Strictly after that cut was made, so that replay tells the windows cut before
            // this read by their ends alone (see `SerialStamper`).
            let t_us = store.receipt(shared.now_us());
            self.samples.clear();
            self.kvh.feed(&self.buf[..n], t_us, &mut self.samples);
            self.stamper.stamp(&mut self.samples, 0, cut);
            for s in &self.samples {
                store.push(*s);
            }
            t_us
        };
        let delay = self
            .shared
            .metrics
            .link_stamp_delay
            .with_label_values(&[self.name]);
        for d in self.stamper.delays() {
            delay.observe(*d as f64 * 1e-6);
        }
        self.log_stamps();
        if let Some(r) = &shared.recorder {
            r.serial(self.index, t_us, &self.buf[..n]);
        }
        let s = self.kvh.stats();
        let l = &[self.name];
        let m = &shared.metrics;
        m.link_frames
            .with_label_values(l)
            .inc_by(s.frames - last.frames);
        m.link_crc_errors
            .with_label_values(l)
            .inc_by(s.crc_errors - last.crc_errors);
        m.link_bytes_skipped
            .with_label_values(l)
            .inc_by(s.bytes_skipped - last.bytes_skipped);
        m.link_sequence_gaps
            .with_label_values(l)
            .inc_by(s.sequence_gaps - last.sequence_gaps);
        if s.crc_errors > last.crc_errors {
            tracing::debug!(link = %self.name, total = s.crc_errors, "KVH CRC errors");
        }
        self.last = *s;
    }
}

impl Reader<'_> {
    /// Counts the late frames, the clock's restarts and the frames it rejected in the metrics;
    /// logs a restart, the late samples every [`LATE_LOG_EVERY`] and the rejected frames
    /// every [`REJECTED_LOG_EVERY`] (and the first).
    fn log_stamps(&mut self) {
        let (restarts, late) = (self.stamper.restarts(), self.stamper.late());
        let late_frames = self.stamper.late_frames();
        self.shared
            .metrics
            .link_late_frames
            .with_label_values(&[self.name])
            .inc_by(late_frames - self.logged.late_frames);
        let (rejected, rejected_samples) = self.stamper.rejected();
        let m = &self.shared.metrics;
        m.link_clock_rejected_frames
            .with_label_values(&[self.name])
            .inc_by(rejected - self.logged.rejected);
        m.link_clock_restarts
            .with_label_values(&[self.name])
            .inc_by(restarts - self.logged.restarts);
        if restarts > self.logged.restarts {
            tracing::warn!(
                link = %self.name,
                restarts,
                "the IMU's device clock jumped (a reset or a reopened link): its mapping to \
                 host time starts again; stamps from the least delay seen until it is fitted"
            );
        }
        if late / LATE_LOG_EVERY > self.logged.late / LATE_LOG_EVERY {
            tracing::info!(
                link = %self.name,
                late,
                drift = self.stamper.drift().unwrap_or(0.0),
                "samples dropped: their stamp fell in a window already cut (see \
                 service.estimator.window_lag_s)"
            );
        }
        if rejected > self.logged.rejected
            && (self.logged.rejected == 0
                || rejected / REJECTED_LOG_EVERY > self.logged.rejected / REJECTED_LOG_EVERY)
        {
            tracing::warn!(
                link = %self.name,
                frames = rejected,
                samples = rejected_samples,
                "frames dropped: their device time disagreed with the IMU's clock (before the \
                 last frame's, or ahead of their receipt)"
            );
        }
        self.logged = StampCounts {
            restarts,
            late,
            late_frames,
            rejected,
        };
    }
}

/// The late samples between two log lines.
const LATE_LOG_EVERY: u64 = 1000;
/// The frames rejected for their device time between two log lines (after the first).
const REJECTED_LOG_EVERY: u64 = 100;

/// How long a link whose check failed waits before it is reopened and checked again.
const RECHECK_AFTER: Duration = Duration::from_secs(2);
/// How long the IMU has to answer each command of the start check.
const REPLY_TIMEOUT: Duration = Duration::from_secs(1);
/// How long the line must stay quiet after `CONFIG,1` for the binary output to count as stopped.
const QUIET: Duration = Duration::from_millis(50);

/// The start check of a KVH link (`verify = true`): enters configuration mode (the binary
/// output stops; the frames seen until then give the format), checks `?BIT` (every test
/// passed), `?DR` (equal to `sample_rate_hz`) and the format (equal to `format`, unless
/// `any`), and leaves configuration mode. `Ok` holds the bytes read after the `CONFIG,0`
/// reply (the first binary frames); `Err` says what failed, naming the setting.
pub(crate) async fn verify(
    stream: &mut SerialStream,
    config: &SerialConfig,
) -> Result<Vec<u8>, String> {
    let name = &config.name;
    let no_answer = |what: &str| no_answer(config, what);
    let mut frames = StreamDecoder::new(Decoder::with_formats(Formats::Both));
    let mut acc = Vec::new();
    send(stream, &Command::Config(true), name).await?;
    // Until the CONFIG,1 reply, then until the line is quiet: the binary output stopped.
    let deadline = Instant::now() + REPLY_TIMEOUT;
    let mut confirmed = false;
    loop {
        let wait = if confirmed {
            QUIET
        } else {
            deadline.saturating_duration_since(Instant::now())
        };
        match read_some(stream, &mut acc, wait, name).await? {
            Some(chunk) => {
                frames.feed(&chunk, |_| ());
                if !confirmed && find_reply(&acc, |r| r == &Reply::Config(true)).is_some() {
                    confirmed = true;
                }
                if Instant::now() > deadline + REPLY_TIMEOUT {
                    return Err(format!(
                        "link {name:?}: the binary output did not stop after =CONFIG,1 \
                         (set verify = false in this [[service.serial]] to skip the check)"
                    ));
                }
            }
            None if confirmed => break,
            None => return Err(no_answer("=CONFIG,1")),
        }
    }
    let checked = check_in_config_mode(stream, config, &frames, &mut acc).await;
    if let Err(e) = checked {
        // Leave the IMU as found (sending), whatever the check found.
        let _ = send(stream, &Command::Config(false), name).await;
        return Err(e);
    }
    // Back to normal mode.
    acc.clear();
    send(stream, &Command::Config(false), name).await?;
    let end = read_until(stream, &mut acc, name, |a| {
        reply_end(a, |r| r == &Reply::Config(false))
    })
    .await?
    .ok_or_else(|| no_answer("=CONFIG,0"))?;
    Ok(acc.split_off(end))
}

/// The error of an IMU that does not answer `what`.
fn no_answer(config: &SerialConfig, what: &str) -> String {
    format!(
        "link {:?}: the IMU gave no answer to {what} within {REPLY_TIMEOUT:?}; is it a KVH \
         1775 at {} baud? (set verify = false in this [[service.serial]] to skip the check)",
        config.name, config.baud
    )
}

/// The checks made in configuration mode: BIT, data rate, and the format of the frames seen
/// before the output stopped.
async fn check_in_config_mode(
    stream: &mut SerialStream,
    config: &SerialConfig,
    frames: &StreamDecoder,
    acc: &mut Vec<u8>,
) -> Result<(), String> {
    let name = &config.name;
    let no_answer = |what: &str| no_answer(config, what);
    // The BIT.
    acc.clear();
    send(stream, &Command::Bit, name).await?;
    let bit = read_until(stream, acc, name, |a| BitMessage::find(a).ok())
        .await?
        .ok_or_else(|| no_answer("?BIT"))?;
    if !bit.passed() {
        return Err(format!(
            "link {name:?}: the IMU's BIT failed: {} (results {:02X?})",
            failed_bits(&bit),
            bit.results
        ));
    }
    // The data rate.
    acc.clear();
    send(stream, &Command::QueryDataRate, name).await?;
    let dr = read_until(stream, acc, name, |a| {
        find_reply(a, |r| matches!(r, Reply::DataRate(_) | Reply::Invalid(_)))
    })
    .await?
    .ok_or_else(|| no_answer("?DR"))?;
    match dr {
        Reply::DataRate(r) if (f64::from(r) - config.sample_rate_hz).abs() < 1e-9 => {}
        Reply::DataRate(r) => {
            return Err(format!(
                "link {name:?}: the IMU's data rate is {r} Hz (?DR), but \
                 service.serial.sample_rate_hz = {} Hz",
                config.sample_rate_hz
            ));
        }
        other => return Err(format!("link {name:?}: ?DR answered {other:?}")),
    }
    // The format of the frames seen before the output stopped.
    let s = frames.stats();
    let seen = match (s.frames_a, s.frames_b) {
        (0, 0) => None,
        (_, 0) => Some(KvhFormat::A),
        (0, _) => Some(KvhFormat::B),
        _ => Some(KvhFormat::Any),
    };
    match (config.format, seen) {
        (KvhFormat::Any, _) => {}
        (_, None) => tracing::warn!(
            link = %name,
            "no frame seen before configuration mode: format {:?} not checked",
            config.format
        ),
        (want, Some(got)) if want == got => {}
        (want, Some(got)) => {
            return Err(format!(
                "link {name:?}: the IMU sends format {} frames ({} A, {} B seen), but \
                 service.serial.format = {:?}",
                format_name(got),
                s.frames_a,
                s.frames_b,
                format_name(want)
            ));
        }
    }
    Ok(())
}

fn format_name(f: KvhFormat) -> &'static str {
    match f {
        KvhFormat::A => "a",
        KvhFormat::B => "b",
        KvhFormat::Any => "a and b",
    }
}

/// The failed tests of a BIT message, as "byte i bit j" (bit = 0: failed; bit 7 reserved).
fn failed_bits(bit: &BitMessage) -> String {
    let mut out = Vec::new();
    for (i, b) in bit.results.iter().enumerate() {
        for j in 0..7 {
            if b & (1 << j) == 0 {
                out.push(format!("byte {i} bit {j}"));
            }
        }
    }
    out.join(", ")
}

/// Writes `cmd` to the link.
async fn send(stream: &mut SerialStream, cmd: &Command, name: &str) -> Result<(), String> {
    let line = cmd.line();
    let w = async {
        stream.write_all(line.as_bytes()).await?;
        stream.flush().await
    };
    match tokio::time::timeout(REPLY_TIMEOUT, w).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(format!("link {name:?}: writing {:?}: {e}", line.trim())),
        Err(_) => Err(format!(
            "link {name:?}: writing {:?} timed out",
            line.trim()
        )),
    }
}

/// Reads once into `acc`, waiting at most `wait`: the bytes read, or `None` at the timeout.
async fn read_some(
    stream: &mut SerialStream,
    acc: &mut Vec<u8>,
    wait: Duration,
    name: &str,
) -> Result<Option<Vec<u8>>, String> {
    let mut buf = [0u8; 1024];
    match tokio::time::timeout(wait, stream.read(&mut buf)).await {
        Err(_) => Ok(None),
        Ok(Ok(0)) => Err(format!("link {name:?}: closed during the IMU check")),
        Ok(Ok(n)) => {
            acc.extend_from_slice(&buf[..n]);
            Ok(Some(buf[..n].to_vec()))
        }
        Ok(Err(e)) => Err(format!(
            "link {name:?}: read failed during the IMU check: {e}"
        )),
    }
}

/// Reads into `acc` until `found` finds something in it, for at most [`REPLY_TIMEOUT`].
async fn read_until<T>(
    stream: &mut SerialStream,
    acc: &mut Vec<u8>,
    name: &str,
    found: impl Fn(&[u8]) -> Option<T>,
) -> Result<Option<T>, String> {
    let deadline = Instant::now() + REPLY_TIMEOUT;
    loop {
        if let Some(t) = found(acc) {
            return Ok(Some(t));
        }
        let wait = deadline.saturating_duration_since(Instant::now());
        if read_some(stream, acc, wait, name).await?.is_none() {
            return Ok(None);
        }
    }
}

/// The first complete reply line in `bytes` that `want` accepts.
fn find_reply(bytes: &[u8], want: impl Fn(&Reply) -> bool) -> Option<Reply> {
    replies(bytes).find(|(r, _)| want(r)).map(|(r, _)| r)
}

/// Where the first complete reply line in `bytes` that `want` accepts ends.
fn reply_end(bytes: &[u8], want: impl Fn(&Reply) -> bool) -> Option<usize> {
    replies(bytes).find(|(r, _)| want(r)).map(|(_, end)| end)
}

/// The replies in `bytes`, each with where its line ends (after its LF). A reply may follow
/// binary bytes on its line (the last frames before the output stopped, or after it
/// resumed): the longest tail of the line that parses is the reply.
fn replies(bytes: &[u8]) -> impl Iterator<Item = (Reply, usize)> {
    let mut start = 0;
    bytes.iter().enumerate().filter_map(move |(i, b)| {
        if *b != b'\n' {
            return None;
        }
        let l = &bytes[start..i];
        start = i + 1;
        (0..l.len()).find_map(|from| {
            let tail = std::str::from_utf8(&l[from..]).ok()?;
            Reply::parse(tail).ok().map(|r| (r, i + 1))
        })
    })
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use ratebench_devices::{CanBusChoice, VirtualBench, VirtualBenchConfig};

    use super::*;

    /// A virtual bench whose IMU sends format `format` at `rate_hz`, on a pty.
    async fn bench(format: &str, rate_hz: f64) -> VirtualBench {
        let bench = concat!(env!("CARGO_MANIFEST_DIR"), "/../../devices/bench.toml");
        let text = format!(
            "bench = \"{bench}\"\nseed = 3\n[imu]\nformat = \"{format}\"\nrate_hz = {rate_hz:?}\n"
        );
        let config = VirtualBenchConfig::from_toml(&text, "test.toml", Path::new(".")).unwrap();
        VirtualBench::start(config, CanBusChoice::FromConfig)
            .await
            .unwrap()
    }

    fn serial(path: &Path, extra: &str) -> SerialConfig {
        toml::from_str(&format!("path = {:?}\n{extra}", path.to_string_lossy())).unwrap()
    }

    async fn open(path: &Path) -> SerialStream {
        Box::new(ratebench_link::open_serial(&path.to_string_lossy(), 921_600).unwrap())
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_check_passes_on_a_matching_virtual_imu_and_names_each_mismatch() {
        let b = bench("b", 500.0).await;
        let path = b.imu_path().unwrap().to_path_buf();
        let mut stream = open(&path).await;
        // Let frames arrive, so that the format is seen before configuration mode.
        tokio::time::sleep(Duration::from_millis(100)).await;

        let ok = serial(&path, "format = \"b\"\nsample_rate_hz = 500.0");
        let rest = verify(&mut stream, &ok).await.unwrap();
        // Normal mode again: the binary output resumes, format B frames at 500 Hz.
        let mut dec = StreamDecoder::new(Decoder::with_formats(Formats::OnlyB));
        dec.feed(&rest, |_| ());
        let mut buf = [0u8; 4096];
        let t0 = Instant::now();
        while dec.stats().frames < 50 {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "output did not resume"
            );
            let n = stream.read(&mut buf).await.unwrap();
            dec.feed(&buf[..n], |_| ());
        }
        assert_eq!(dec.stats().crc_errors, 0);

        let rate = serial(&path, "format = \"b\"\nsample_rate_hz = 1000.0");
        let e = verify(&mut stream, &rate).await.unwrap_err();
        assert!(e.contains("sample_rate_hz = 1000 Hz"), "{e}");
        assert!(e.contains("500 Hz (?DR)"), "{e}");

        tokio::time::sleep(Duration::from_millis(100)).await;
        let fmt = serial(&path, "format = \"a\"\nsample_rate_hz = 500.0");
        let e = verify(&mut stream, &fmt).await.unwrap_err();
        assert!(e.contains("service.serial.format = \"a\""), "{e}");
        assert!(e.contains("format b frames"), "{e}");

        // After each failed check the IMU was put back in normal mode: the check passes again.
        tokio::time::sleep(Duration::from_millis(100)).await;
        verify(&mut stream, &ok).await.unwrap();
        drop(stream);
        b.shutdown().await;
    }

    #[tokio::test]
    async fn an_imu_that_does_not_answer_is_named_with_the_way_out() {
        // A line that sends nothing and accepts everything.
        let (a, _peer) = tokio::io::duplex(1024);
        let mut stream: SerialStream = Box::new(a);
        let cfg: SerialConfig = toml::from_str("name = \"kvh2\"\npath = \"/dev/x\"").unwrap();
        let e = verify(&mut stream, &cfg).await.unwrap_err();
        assert!(e.contains("link \"kvh2\""), "{e}");
        assert!(e.contains("=CONFIG,1"), "{e}");
        assert!(e.contains("verify = false"), "{e}");
    }

    #[tokio::test]
    async fn a_failed_bit_is_an_error_naming_the_bits_and_the_imu_is_put_back() {
        // A scripted IMU: answers every command, its BIT has gyro byte 2 bit 3 failed.
        let (a, mut peer) = tokio::io::duplex(1024);
        let imu = tokio::spawn(async move {
            let mut got = String::new();
            let mut buf = [0u8; 256];
            while let Ok(n) = peer.read(&mut buf).await {
                if n == 0 {
                    break;
                }
                let text = String::from_utf8_lossy(&buf[..n]).to_string();
                got.push_str(&text);
                for l in text.lines() {
                    let out = match Command::parse(l) {
                        Ok(Command::Config(on)) => Reply::Config(on).line().into_bytes(),
                        Ok(Command::Bit) => BitMessage {
                            results: [0x7F, 0x7F, 0x77, 0x7F, 0x7F, 0x7F],
                        }
                        .encode()
                        .to_vec(),
                        _ => Vec::new(),
                    };
                    if peer.write_all(&out).await.is_err() {
                        return got;
                    }
                }
            }
            got
        });
        let mut stream: SerialStream = Box::new(a);
        let cfg: SerialConfig = toml::from_str("path = \"/dev/x\"").unwrap();
        let e = verify(&mut stream, &cfg).await.unwrap_err();
        assert!(e.contains("BIT failed: byte 2 bit 3"), "{e}");
        drop(stream);
        let sent = imu.await.unwrap();
        assert_eq!(sent, "=CONFIG,1\r\n?BIT\r\n=CONFIG,0\r\n");
    }

    #[test]
    fn failed_bits_are_named() {
        let b = BitMessage {
            results: [0x7F, 0x7E, 0x7F, 0x7F, 0x3F, 0x7F],
        };
        assert_eq!(failed_bits(&b), "byte 1 bit 0, byte 4 bit 6");
        assert_eq!(failed_bits(&BitMessage::ALL_PASSED), "");
    }
}
