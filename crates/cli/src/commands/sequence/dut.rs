//! The DUT's link in a sequence run: which links `sequence run` and `SEQuence:RUN` open
//! ([`DutPort`], from the sequence's `dut.link`), the decoders of their bytes (ASCII lines
//! `t,rate` or `rate`; KVH 1750/1775 frames, formats A and B), the opening of the serial port,
//! and the reader that places each sample on the run's time base ([`DutLog`]).
//!
//! A sample with its own time stamp is placed through it, mapped to host time by the
//! offset-and-drift estimator of the service ([`ratebench_service::clock::DeviceClock`]); one
//! without, by its receipt.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use ratebench_devices::DutConfig;
use ratebench_sequence::config::{AsciiColumns, KvhGyroOutput};
use ratebench_sequence::{AsciiDecoder, DutLink};
use ratebench_service::clock::DeviceClock;
use ratebench_service::{JobError, JobErrorKind};
use tokio::io::AsyncReadExt;

use super::run::Clock;

/// What the DUT reader collects.
#[derive(Debug, Default)]
pub(super) struct DutLog {
    /// (time on the run's time base, s; the DUT's output), in the order read.
    pub(super) samples: Vec<(f64, f64)>,
    /// Lines or frames accepted.
    pub(super) accepted: u64,
    /// Lines or frames rejected.
    pub(super) rejected: u64,
    /// The first rejections, each naming what was wrong.
    pub(super) rejections: Vec<String>,
    /// The first 32 errors of the link.
    pub(super) errors: Vec<String>,
}

/// A DUT link this runner opens: a serial port and how its bytes decode.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum DutPort {
    /// ASCII lines, `t,rate` or `rate`.
    Ascii {
        /// Serial device path.
        path: String,
        /// Baud rate.
        baud: u32,
        /// The columns of a line.
        columns: AsciiColumns,
    },
    /// A KVH 1750/1775 (formats A and B): one gyro field is the DUT's output.
    Kvh {
        /// Serial device path.
        path: String,
        /// Baud rate.
        baud: u32,
        /// The gyro field.
        field: ratebench_kvh::Field,
        /// Rate, or delta angle per sample (then divided by the sample period).
        output: KvhGyroOutput,
        /// The IMU's data rate, Hz.
        sample_rate_hz: f64,
    },
}

impl DutPort {
    /// The port of the sequence file `file`'s `dut.link`: a link this runner does not open is
    /// [`JobErrorKind::BadSequence`], naming the key.
    pub fn from_link(link: &DutLink, file: &str) -> Result<Self, JobError> {
        Ok(match link {
            DutLink::Ascii {
                path,
                baud,
                columns,
            } => DutPort::Ascii {
                path: path.clone(),
                baud: *baud,
                columns: *columns,
            },
            DutLink::Kvh {
                path,
                baud,
                field,
                gyro_output,
                sample_rate_hz,
                ..
            } => DutPort::Kvh {
                path: path.clone(),
                baud: *baud,
                field: *field,
                output: *gyro_output,
                sample_rate_hz: *sample_rate_hz,
            },
            DutLink::CanopenTpdo { .. } => {
                return Err(JobError::new(
                    JobErrorKind::BadSequence,
                    format!(
                        "{file}: dut.link.kind: `sequence run` reads kind = \"ascii\" and \"kvh\" \
                         so far (canopen-tpdo is accepted by `sequence analyse` records, not \
                         opened here)"
                    ),
                ));
            }
        })
    }

    /// The serial device path.
    pub fn path(&self) -> &str {
        match self {
            DutPort::Ascii { path, .. } | DutPort::Kvh { path, .. } => path,
        }
    }

    /// The baud rate.
    pub fn baud(&self) -> u32 {
        match self {
            DutPort::Ascii { baud, .. } | DutPort::Kvh { baud, .. } => *baud,
        }
    }

    /// The format a virtual DUT must write for this link to read it.
    pub fn virtual_format(&self) -> ratebench_devices::DutFormat {
        match self {
            DutPort::Ascii { .. } => ratebench_devices::DutFormat::Ascii,
            DutPort::Kvh { .. } => ratebench_devices::DutFormat::Kvh,
        }
    }

    /// Refuses a virtual DUT that writes what this link does not read (ASCII lines, or KVH
    /// frames, with their columns), naming both.
    pub fn check_virtual(&self, file: &str, dut: &DutConfig) -> Result<(), JobError> {
        use ratebench_devices::DutColumns;
        let ok = match (self, dut.format) {
            (DutPort::Ascii { columns, .. }, ratebench_devices::DutFormat::Ascii) => matches!(
                (columns, dut.columns),
                (AsciiColumns::TimeRate, DutColumns::TimeRate)
                    | (AsciiColumns::Rate, DutColumns::Rate)
            ),
            (DutPort::Kvh { field, output, .. }, ratebench_devices::DutFormat::Kvh) => {
                *field == ratebench_kvh::Field::GyroZ && *output == KvhGyroOutput::Rate
            }
            _ => false,
        };
        if ok {
            return Ok(());
        }
        Err(JobError::new(
            JobErrorKind::BadSequence,
            format!(
                "{file}: dut.link = {self:?} does not read what the virtual DUT writes (format \
                 {:?}, columns {:?}; a KVH virtual DUT writes gyro_z as a rate): set the \
                 virtual DUT's `format`/`columns` to match",
                dut.format, dut.columns
            ),
        ))
    }
}

/// The decoder of a [`DutPort`]'s bytes.
enum DutDecoder {
    Ascii(AsciiDecoder),
    Kvh {
        stream: Box<ratebench_kvh::StreamDecoder>,
        field: ratebench_kvh::Field,
        per_value: f64,
        /// Frames whose field was invalid (status) or not finite.
        invalid: u64,
        rejections: Vec<String>,
    },
}

/// One DUT sample: its own time stamp (µs, wrapping at 32 bits) if it has one, its output.
type DutSample = (Option<u32>, f64);

impl DutDecoder {
    fn new(port: &DutPort) -> Self {
        match port {
            DutPort::Ascii { columns, .. } => DutDecoder::Ascii(AsciiDecoder::new(*columns)),
            DutPort::Kvh {
                field,
                output,
                sample_rate_hz,
                ..
            } => DutDecoder::Kvh {
                stream: Box::new(ratebench_kvh::StreamDecoder::new(
                    ratebench_kvh::Decoder::with_formats(ratebench_kvh::Formats::Both),
                )),
                field: *field,
                per_value: match output {
                    KvhGyroOutput::Rate => 1.0,
                    KvhGyroOutput::DeltaAngle => *sample_rate_hz,
                },
                invalid: 0,
                rejections: Vec::new(),
            },
        }
    }

    /// The samples in `bytes` (the next bytes read).
    fn push(&mut self, bytes: &[u8]) -> Vec<DutSample> {
        match self {
            DutDecoder::Ascii(d) => d
                .push(bytes)
                .into_iter()
                // The DUT's stamp, s, as µs wrapping at 32 bits as the clock estimator expects.
                .map(|r| {
                    (
                        r.t.map(|t| (t * 1e6).round().max(0.0) as u64 as u32),
                        r.rate,
                    )
                })
                .collect(),
            DutDecoder::Kvh {
                stream,
                field,
                per_value,
                invalid,
                rejections,
            } => {
                let mut out = Vec::new();
                stream.feed(bytes, |f| match f.field(*field) {
                    Some(v) => out.push((f.timestamp_us, f64::from(v) * *per_value)),
                    None => {
                        *invalid += 1;
                        if rejections.len() < 32 {
                            rejections.push(format!(
                                "frame {}: {field:?} marked invalid or not finite",
                                f.sequence.get()
                            ));
                        }
                    }
                });
                out
            }
        }
    }

    fn accepted(&self) -> u64 {
        match self {
            DutDecoder::Ascii(d) => d.accepted(),
            DutDecoder::Kvh {
                stream, invalid, ..
            } => stream.stats().frames.saturating_sub(*invalid),
        }
    }

    fn rejected(&self) -> u64 {
        match self {
            DutDecoder::Ascii(d) => d.rejected(),
            DutDecoder::Kvh {
                stream, invalid, ..
            } => {
                // Frames with an invalid or non-finite value were passed on, and counted in
                // `invalid` when it is this field's.
                let s = stream.stats();
                invalid + s.crc_errors + s.malformed
            }
        }
    }

    fn rejections(&self) -> Vec<String> {
        match self {
            DutDecoder::Ascii(d) => d.rejections().iter().map(|e| e.to_string()).collect(),
            DutDecoder::Kvh { rejections, .. } => rejections.clone(),
        }
    }
}

/// Opens the DUT's serial port and drops what it had buffered: lines or frames written
/// before this run, which would reach the reader in one burst, all late, and throw the DUT
/// clock's estimate of its offset off for its first blocks (measured: a 0.1 s lag of the DUT
/// samples behind the table during the first step, with a virtual DUT that had been writing
/// into its pty for minutes).
pub(super) fn open_dut_port(
    path: &str,
    baud: u32,
) -> Result<tokio_serial::SerialStream, ratebench_link::LinkError> {
    let port = ratebench_link::open_serial(path, baud)?;
    discard_buffered(&port, path);
    Ok(port)
}

/// Starts reading the DUT's samples from `port`, decoded as `link` says, into `log`, each
/// placed on `clock`'s time base; what the DUT wrote since the port was opened (while the
/// service started) is dropped too: the reader starts now. It reads until aborted.
pub(super) fn start_reader(
    port: tokio_serial::SerialStream,
    link: &DutPort,
    clock: Clock,
    log: Arc<Mutex<DutLog>>,
) -> tokio::task::JoinHandle<()> {
    discard_buffered(&port, link.path());
    tokio::spawn(read_dut(port, DutDecoder::new(link), clock, log))
}

/// Drops the bytes `port` holds unread (logged when the port refuses).
fn discard_buffered(port: &tokio_serial::SerialStream, path: &str) {
    use tokio_serial::SerialPort as _;
    if let Err(e) = port.clear(tokio_serial::ClearBuffer::Input) {
        tracing::warn!("the DUT's port {path}: its input buffer was not cleared: {e}");
    }
}

/// Reads the DUT's lines into `log`, each placed on the run's time base.
async fn read_dut(
    mut port: tokio_serial::SerialStream,
    mut dec: DutDecoder,
    clock: Clock,
    log: Arc<Mutex<DutLog>>,
) {
    let mut dc = DeviceClock::new();
    let mut buf = [0u8; 4096];
    loop {
        let n = match port.read(&mut buf).await {
            Ok(0) => {
                tokio::time::sleep(Duration::from_millis(10)).await;
                continue;
            }
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
            Err(e) => {
                note_error(&log, format!("reading the DUT: {e}"));
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let host_us = clock.us();
        let recs = dec.push(&buf[..n]);
        let mut l = log.lock().unwrap_or_else(|e| e.into_inner());
        for (t, y) in recs {
            let t_us = match t {
                Some(t) => dc.observe(t, host_us),
                None => host_us,
            };
            l.samples.push((t_us as f64 * 1e-6, y));
        }
        l.accepted = dec.accepted();
        l.rejected = dec.rejected();
        let rejections = dec.rejections();
        if l.rejections.len() < rejections.len() {
            l.rejections = rejections;
        }
        drop(l);
    }
}

/// Keeps the first 32 errors of the DUT's link.
fn note_error(log: &Mutex<DutLog>, e: String) {
    let mut l = log.lock().unwrap_or_else(|e| e.into_inner());
    if l.errors.len() < 32 {
        l.errors.push(e);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kvh(gyro_z: f32, seq: u64, ts: Option<u32>, valid: bool) -> Vec<u8> {
        let mut status = ratebench_kvh::Status::NORMAL;
        if !valid {
            status = ratebench_kvh::Status::from_bits(status.bits() & !0b100).unwrap();
        }
        let f = ratebench_kvh::Frame {
            gyro: [0.5, -0.5, gyro_z],
            accel: [0.0; 3],
            status,
            sequence: ratebench_kvh::Sequence::wrapping(seq),
            temperature: 20,
            timestamp_us: ts,
        };
        let mut out = Vec::new();
        f.encode(&mut out);
        out
    }

    /// KVH frames, split anywhere between reads: the configured field, a delta angle turned
    /// into a rate by the data rate, format B's time stamp kept (format A's absent), a frame
    /// with the field marked invalid and a corrupted one counted as rejected, not samples.
    #[test]
    fn kvh_frames_become_dut_samples() {
        let port = DutPort::Kvh {
            path: "/dev/null".into(),
            baud: 921_600,
            field: ratebench_kvh::Field::GyroZ,
            output: KvhGyroOutput::DeltaAngle,
            sample_rate_hz: 200.0,
        };
        let mut dec = DutDecoder::new(&port);
        let mut bytes = Vec::new();
        bytes.extend(kvh(0.001, 0, Some(1_000), true));
        bytes.extend(kvh(0.002, 1, Some(6_000), true));
        bytes.extend(kvh(0.003, 2, Some(11_000), false));
        let mut bad = kvh(0.004, 3, Some(16_000), true);
        bad[6] ^= 0x40;
        bytes.extend(bad);
        bytes.extend(kvh(0.005, 4, None, true));
        let mut got = Vec::new();
        for chunk in bytes.chunks(7) {
            got.extend(dec.push(chunk));
        }
        let want = [
            (Some(1_000), f64::from(0.001f32) * 200.0),
            (Some(6_000), f64::from(0.002f32) * 200.0),
            (None, f64::from(0.005f32) * 200.0),
        ];
        assert_eq!(got, want);
        assert_eq!(dec.accepted(), 3);
        assert_eq!(dec.rejected(), 2, "the invalid field and the bad CRC");
        let r = dec.rejections();
        assert_eq!(r.len(), 1);
        assert!(r[0].contains("frame 2") && r[0].contains("GyroZ"), "{r:?}");
    }

    #[test]
    fn a_virtual_dut_must_write_what_the_link_reads() {
        let ascii = DutPort::Ascii {
            path: "x".into(),
            baud: 115_200,
            columns: AsciiColumns::TimeRate,
        };
        let kvh = DutPort::Kvh {
            path: "x".into(),
            baud: 921_600,
            field: ratebench_kvh::Field::GyroZ,
            output: KvhGyroOutput::Rate,
            sample_rate_hz: 1000.0,
        };
        let lines = DutConfig::default();
        let frames = DutConfig {
            format: ratebench_devices::DutFormat::Kvh,
            ..DutConfig::default()
        };
        assert!(ascii.check_virtual("s.toml", &lines).is_ok());
        assert!(kvh.check_virtual("s.toml", &frames).is_ok());
        for (port, dut) in [(&ascii, &frames), (&kvh, &lines)] {
            let e = port.check_virtual("s.toml", dut).unwrap_err();
            assert_eq!(e.kind, JobErrorKind::BadSequence);
            assert!(e.message.contains("s.toml: dut.link"), "{e}");
        }
        let rate_only = DutPort::Ascii {
            path: "x".into(),
            baud: 115_200,
            columns: AsciiColumns::Rate,
        };
        assert!(rate_only.check_virtual("s.toml", &lines).is_err());
        let y = DutPort::Kvh {
            path: "x".into(),
            baud: 921_600,
            field: ratebench_kvh::Field::GyroY,
            output: KvhGyroOutput::Rate,
            sample_rate_hz: 1000.0,
        };
        assert!(y.check_virtual("s.toml", &frames).is_err());
    }
}
