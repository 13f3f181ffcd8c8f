//! The DUT's link in a sequence run: which links `sequence run` and `SEQuence:RUN` open
//! ([`DutPort`], from the sequence's `dut.link`), the decoders of their bytes (ASCII lines
//! `t,rate` or `rate`; KVH 1750/1775 frames, formats A and B), the opening of the serial port,
//! and the reader that places each sample on the run's time base ([`DutLog`]).
//!
//! A sample with its own time stamp is placed through it, mapped to host time by the
//! offset-and-drift estimator of the service ([`ratebench_service::clock::DeviceClock`]); one
//! without, by its receipt.
//!
//! A `canopen-tpdo` DUT is read from the service's own CAN link, in this process, through its
//! tap ([`ratebench_service::dut_tap`]): the frames of the DUT's TPDO COB-ID, each with the
//! stamp the service gives its own CAN samples (receipt, under the sample store's lock), moved
//! onto the run's time base by the host instant of that stamp. Before anything moves the
//! DUT's node-ID and COB-ID are checked against the bench's nodes ([`DutPort::check_bus`]).
//! What the master does with the DUT's node: nothing of its own. It does not boot it (no SDO:
//! the DUT's TPDO is set up by the lab), does not watch its heartbeat (the heartbeat consumer
//! and the bus's NMT state take the bench's nodes only), and its NMT "start all nodes"
//! broadcast starts the DUT too. An EMCY from the DUT is not a fault of the table: the tap
//! declares the DUT's node to the service for the run ([`CanTap::subscribe_node`]), which then
//! counts and logs the DUT's EMCYs and does not stop; the run records each with its time
//! ([`DutLog::emcy`], `run.json`'s `dut_emcy`, with the step it fell in).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use embedded_can::Frame as _;
use ratebench_canopen::accel::FieldLayout;
use ratebench_devices::dut::{CanDutLink, VirtualCanDut};
use ratebench_devices::{DutConfig, VirtualDut};
use ratebench_sequence::config::{AsciiColumns, KvhGyroOutput};
use ratebench_sequence::{AsciiDecoder, DutLink};
use ratebench_service::clock::DeviceClock;
use ratebench_service::config::Settings;
use ratebench_service::dut_tap::{CanTap, TapReceiver};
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
    /// The DUT's EMCYs (a CAN DUT), the first 1000, in the order read.
    pub(super) emcy: Vec<DutEmcy>,
}

/// One EMCY of a CAN DUT.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct DutEmcy {
    /// Its time on the run's time base, s.
    pub(super) t: f64,
    /// The error code.
    pub(super) code: u16,
    /// The error register (0x1001).
    pub(super) register: u8,
    /// The manufacturer-specific bytes.
    pub(super) vendor: [u8; 5],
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
    /// A CANopen node's TPDO on the service's CAN link.
    Can {
        /// Node-ID.
        node: u8,
        /// The TPDO's COB-ID.
        cob_id: u16,
        /// The data length required, if configured.
        length: Option<u8>,
        /// The output's field.
        layout: FieldLayout,
    },
}

/// Where the DUT reader reads from.
pub(super) enum DutInput {
    /// A serial port (ASCII lines or KVH frames).
    Serial(tokio_serial::SerialStream),
    /// The service's CAN tap, subscribed to the DUT's TPDO.
    Can(TapReceiver),
}

/// A virtual DUT started for the run.
pub(super) enum VirtualDevice {
    /// On a pty.
    Pty(VirtualDut),
    /// A node on the virtual bench's CAN bus.
    Can(VirtualCanDut),
}

impl VirtualDevice {
    /// Stops it.
    pub(super) fn shutdown(self) {
        match self {
            VirtualDevice::Pty(d) => d.shutdown(),
            VirtualDevice::Can(d) => d.shutdown(),
        }
    }
}

impl DutPort {
    /// The port of the sequence file `_file`'s `dut.link` (every kind is read by `sequence
    /// run` and `SEQuence:RUN`).
    pub fn from_link(link: &DutLink, _file: &str) -> Result<Self, JobError> {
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
            DutLink::CanopenTpdo {
                node, length, rate, ..
            } => DutPort::Can {
                node: *node,
                // A canopen-tpdo link always has one.
                cob_id: link.tpdo_cob_id().unwrap_or_default(),
                length: *length,
                layout: *rate,
            },
        })
    }

    /// The serial device path (a CAN DUT has none: "the CAN bus").
    pub fn path(&self) -> &str {
        match self {
            DutPort::Ascii { path, .. } | DutPort::Kvh { path, .. } => path,
            DutPort::Can { .. } => "the CAN bus",
        }
    }

    /// The baud rate (0 for a CAN DUT).
    pub fn baud(&self) -> u32 {
        match self {
            DutPort::Ascii { baud, .. } | DutPort::Kvh { baud, .. } => *baud,
            DutPort::Can { .. } => 0,
        }
    }

    /// Refuses a CAN DUT that the bench's bus cannot carry: no CAN bus in `settings`, or a
    /// node-ID or TPDO COB-ID of one of the bench's own nodes (the drive, the encoder, the
    /// accelerometer), naming the key and the node ([`JobErrorKind::BadSequence`]). Serial
    /// links pass.
    pub fn check_bus(&self, file: &str, settings: &Settings) -> Result<(), JobError> {
        let DutPort::Can { node, cob_id, .. } = self else {
            return Ok(());
        };
        let bad = |m: String| {
            Err(JobError::new(
                JobErrorKind::BadSequence,
                format!("{file}: {m}"),
            ))
        };
        let Some(can) = settings.service.can.as_ref() else {
            return bad(
                "dut.link.kind = \"canopen-tpdo\": the bench has no CAN bus ([service.can])".into(),
            );
        };
        let mut nodes = vec![("drive", settings.drive_node.get())];
        let mut ids: Vec<(&str, u16)> = Vec::new();
        if let Some(e) = &can.encoder {
            nodes.push(("encoder", e.node.get()));
            if let Ok(enc) = ratebench_canopen::cia406::Encoder::new(e.clone()) {
                ids.push(("encoder", enc.cob_id()));
            }
        }
        if let Some(a) = &can.accelerometer {
            nodes.push(("accelerometer", a.node().get()));
            ids.push(("accelerometer", a.cob_id()));
        }
        for (role, n) in &nodes {
            if n == node {
                return bad(format!(
                    "dut.link.node = {node} ({node:#04x}) is the bench's {role} node: the DUT \
                     needs a node-ID of its own (1..=127, none of {})",
                    nodes
                        .iter()
                        .map(|(r, n)| format!("{r} {n}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ));
            }
            // The predefined PDO COB-IDs of the bench's nodes (TPDO and RPDO 1..=4).
            for base in (0x180u16..=0x500).step_by(0x80) {
                ids.push((role, base + u16::from(*n)));
            }
        }
        if let Some((role, _)) = ids.iter().find(|(_, id)| id == cob_id) {
            return bad(format!(
                "dut.link.cob_id = {cob_id:#05x} is a PDO COB-ID of the bench's {role} node: \
                 give the DUT's TPDO a COB-ID of its own"
            ));
        }
        Ok(())
    }

    /// The format a virtual DUT must write for this link to read it.
    pub fn virtual_format(&self) -> ratebench_devices::DutFormat {
        match self {
            DutPort::Ascii { .. } => ratebench_devices::DutFormat::Ascii,
            DutPort::Kvh { .. } => ratebench_devices::DutFormat::Kvh,
            DutPort::Can { .. } => ratebench_devices::DutFormat::Canopen,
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
            (DutPort::Can { .. }, ratebench_devices::DutFormat::Canopen) => true,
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
            // Not read from a byte stream: its frames go to a `CanDecoder`.
            DutPort::Can { .. } => DutDecoder::Ascii(AsciiDecoder::new(AsciiColumns::Rate)),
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

/// Starts reading the DUT's samples from `input`, decoded as `link` says, into `log`, each
/// placed on `clock`'s time base; what the DUT wrote since the port was opened (while the
/// service started) is dropped too: the reader starts now. It reads until aborted.
pub(super) fn start_reader(
    input: DutInput,
    link: &DutPort,
    clock: Clock,
    log: Arc<Mutex<DutLog>>,
) -> tokio::task::JoinHandle<()> {
    match (input, CanDecoder::new(link)) {
        (DutInput::Can(rx), Some(dec)) => tokio::spawn(read_can(rx, dec, clock, log)),
        (DutInput::Can(_), None) => {
            note_error(&log, "a serial DUT link given a CAN input".into());
            tokio::spawn(async {})
        }
        (DutInput::Serial(port), _) => {
            discard_buffered(&port, link.path());
            tokio::spawn(read_dut(port, DutDecoder::new(link), clock, log))
        }
    }
}

/// The CAN DUT's input, and its virtual node with `--virtual` (`bench` and `dut_cfg`): the
/// service's tap put into `links` (before the service starts), subscribed to the DUT's TPDO;
/// the node on the virtual bench's bus, which must be in this process (memory, or behind the
/// slcan pty).
pub(super) fn prepare_can(
    link: &DutPort,
    file: &str,
    links: &mut ratebench_service::links::Links,
    bench: Option<&ratebench_devices::VirtualBench>,
    dut_cfg: Option<DutConfig>,
) -> anyhow::Result<(Option<VirtualDevice>, DutInput)> {
    use anyhow::Context as _;
    let tap = links.can_tap.get_or_insert_with(CanTap::new).clone();
    let bus = bench.and_then(bench_bus);
    let virtual_dut = match (dut_cfg, bench, &bus) {
        (Some(cfg), Some(v), Some(bus)) => Some((cfg, bus, v.truth())),
        (Some(_), Some(_), None) => anyhow::bail!(
            "{file}: dut.link.kind = \"canopen-tpdo\": the virtual DUT node needs the virtual \
             bench's CAN bus in this process (can.bus = \"memory\" or \"slcan-pty\")"
        ),
        _ => None,
    };
    let (dut, rx) = open_can_dut(link, &tap, virtual_dut)
        .context("starting the virtual CAN DUT")?
        .context("a CAN DUT link")?;
    Ok((dut.map(VirtualDevice::Can), DutInput::Can(rx)))
}

/// The virtual bench's CAN bus when it is in this process (memory, or behind the slcan pty):
/// where a virtual CAN DUT node can join it.
pub(super) fn bench_bus(
    bench: &ratebench_devices::VirtualBench,
) -> Option<ratebench_link::MemoryBus> {
    match bench.can() {
        Some(ratebench_devices::CanEndpoint::Memory(bus))
        | Some(ratebench_devices::CanEndpoint::Slcan { bus, .. }) => Some(bus.clone()),
        _ => None,
    }
}

/// Subscribes to the CAN DUT's TPDO on the service's tap (put into the service's links
/// before it starts), and, on the virtual bench's bus `bus` with `virtual_dut` given, starts
/// the virtual DUT node that sends it. `None` for a serial link.
pub(super) fn open_can_dut(
    link: &DutPort,
    tap: &CanTap,
    virtual_dut: Option<(
        DutConfig,
        &ratebench_link::MemoryBus,
        ratebench_devices::TruthHistory,
    )>,
) -> anyhow::Result<Option<(Option<VirtualCanDut>, TapReceiver)>> {
    let DutPort::Can {
        node,
        cob_id,
        length,
        layout,
    } = link
    else {
        return Ok(None);
    };
    let rx = tap.subscribe_node(*node, [*cob_id]);
    let dut = match virtual_dut {
        Some((cfg, bus, truth)) => Some(VirtualCanDut::start(
            cfg,
            CanDutLink {
                node: *node,
                cob_id: *cob_id,
                length: *length,
                layout: *layout,
            },
            bus,
            truth,
        )?),
        None => None,
    };
    Ok(Some((dut, rx)))
}

/// The decoder of a CAN DUT's TPDOs: the field of the configured layout, the length checked.
#[derive(Debug)]
struct CanDecoder {
    cob_id: u16,
    length: Option<u8>,
    layout: FieldLayout,
    accepted: u64,
    rejected: u64,
    rejections: Vec<String>,
}

impl CanDecoder {
    fn new(port: &DutPort) -> Option<Self> {
        match port {
            DutPort::Can {
                cob_id,
                length,
                layout,
                ..
            } => Some(CanDecoder {
                cob_id: *cob_id,
                length: *length,
                layout: *layout,
                accepted: 0,
                rejected: 0,
                rejections: Vec::new(),
            }),
            _ => None,
        }
    }

    /// The DUT's output in `data` (a TPDO's data bytes), or `None`, counted, logged (the
    /// first 32) and kept as a rejection naming what was wrong.
    fn push(&mut self, data: &[u8]) -> Option<f64> {
        let why = match self.length {
            Some(n) if data.len() != usize::from(n) => Some(format!(
                "TPDO {:#05x}: {} data bytes, dut.link.length = {n}",
                self.cob_id,
                data.len()
            )),
            _ => None,
        };
        let r = match why {
            Some(w) => Err(w),
            None => self
                .layout
                .decode_value(self.cob_id, data)
                .map_err(|e| format!("TPDO {:#05x}: {e}", self.cob_id)),
        };
        match r {
            Ok(y) => {
                self.accepted += 1;
                Some(y)
            }
            Err(why) => {
                self.rejected += 1;
                if self.rejections.len() < 32 {
                    tracing::warn!(
                        rejected = self.rejected,
                        "the DUT's CAN frame refused: {why}"
                    );
                    self.rejections.push(why);
                }
                None
            }
        }
    }
}

/// Reads the CAN DUT's TPDOs from the service's tap into `log`, each placed on the run's
/// time base by the service's own stamp.
async fn read_can(mut rx: TapReceiver, mut dec: CanDecoder, clock: Clock, log: Arc<Mutex<DutLog>>) {
    let mut dropped = 0;
    let mut last_us: Option<u64> = None;
    let mut bunched = 0u64;
    while let Some(f) = rx.recv().await {
        if ratebench_canopen::standard_data_id(&f.frame) != Some(dec.cob_id) {
            note_emcy(&log, &f.frame, clock.us_at(f.at));
            continue;
        }
        let y = dec.push(f.frame.data());
        let mut l = log.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(y) = y {
            // Frames read in one burst (an slcan read, a reader that stalled) share their
            // receipt µs: placed 1 µs apart in their order, so that times increase.
            let mut t_us = clock.us_at(f.at);
            if let Some(last) = last_us
                && t_us <= last
            {
                t_us = last + 1;
                bunched += 1;
                if bunched == 1 && l.errors.len() < 32 {
                    l.errors.push(
                        "DUT TPDOs received in one burst (the same µs) are placed 1 µs apart"
                            .into(),
                    );
                }
            }
            l.samples.push((t_us as f64 * 1e-6, y));
            last_us = Some(t_us);
        }
        l.accepted = dec.accepted;
        l.rejected = dec.rejected;
        if l.rejections.len() < dec.rejections.len() {
            l.rejections.clone_from(&dec.rejections);
        }
        let d = rx.dropped();
        if d > dropped {
            dropped = d;
            if l.errors.len() < 32 {
                l.errors.push(format!(
                    "{d} DUT frames dropped: the reader fell behind the service's CAN tap"
                ));
            }
        }
    }
    note_error(&log, "the service's CAN tap closed".into());
}

/// The DUT's EMCY `frame` (the tap passes the DUT's TPDO and its EMCY only), read at `t_us`
/// on the run's time base, into `log`; a frame that does not decode is a link error.
fn note_emcy(log: &Mutex<DutLog>, frame: &ratebench_link::CanFrame, t_us: u64) {
    match ratebench_canopen::emcy::Emcy::decode(frame) {
        Ok(e) => {
            let mut l = log.lock().unwrap_or_else(|e| e.into_inner());
            if l.emcy.len() < 1000 {
                l.emcy.push(DutEmcy {
                    t: t_us as f64 * 1e-6,
                    code: e.error_code,
                    register: e.error_register,
                    vendor: e.vendor,
                });
            }
        }
        Err(e) => note_error(log, format!("the DUT's EMCY did not decode: {e}")),
    }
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

    fn can_port(length: Option<u8>) -> DutPort {
        DutPort::Can {
            node: 0x30,
            cob_id: 0x1B0,
            length,
            layout: FieldLayout {
                byte_offset: 2,
                kind: ratebench_canopen::accel::FieldType::I16,
                byte_order: ratebench_canopen::accel::ByteOrder::Little,
                scale: 0.01,
                offset: 1.0,
            },
        }
    }

    fn frame(id: u16, data: &[u8]) -> ratebench_link::CanFrame {
        ratebench_canopen::build_frame(id, data).unwrap()
    }

    /// TPDOs through the service's tap: the field decoded (`raw · scale + offset`), each
    /// placed by its receipt instant on the run's clock; a frame of the wrong length (with
    /// `length` set) or too short for the field counted and kept as a rejection, not a
    /// sample; another COB-ID not seen at all.
    #[tokio::test]
    async fn can_tpdos_through_the_tap_become_dut_samples_and_bad_lengths_are_counted() {
        let clock = Clock::now();
        let tap = CanTap::new();
        let port = can_port(Some(4));
        let log = Arc::new(Mutex::new(DutLog::default()));
        let rx = tap.subscribe([0x1B0]);
        let reader = start_reader(DutInput::Can(rx), &port, clock, log.clone());
        let t0 = std::time::Instant::now();
        let ms = |n| t0 + Duration::from_millis(n);
        // 250 raw → 3.5; -100 raw → 0.0.
        tap.offer(&frame(0x1B0, &[9, 9, 250, 0]), 1, ms(10));
        tap.offer(&frame(0x1B0, &[9, 9, 0x9C, 0xFF, 0, 0]), 2, ms(14));
        tap.offer(&frame(0x1B0, &[9, 9, 0x9C]), 3, ms(18));
        tap.offer(&frame(0x1B1, &[9, 9, 250, 0]), 4, ms(20));
        tap.offer(&frame(0x1B0, &[9, 9, 250, 0]), 5, ms(22));
        tap.offer(&frame(0x1B0, &[9, 9, 0x9C, 0xFF]), 5, ms(22));
        tokio::time::sleep(Duration::from_millis(100)).await;
        reader.abort();
        let l = log.lock().unwrap();
        let ys: Vec<f64> = l.samples.iter().map(|s| s.1).collect();
        assert_eq!(ys, [3.5, 3.5, 0.0]);
        // Placed by receipt (12 ms apart); the two received in the same µs 1 µs apart.
        let t: Vec<f64> = l.samples.iter().map(|s| s.0).collect();
        assert!((t[1] - t[0] - 0.012).abs() < 1.5e-6, "{t:?}");
        assert!((t[2] - t[1] - 1e-6).abs() < 1e-9, "{t:?}");
        assert_eq!((l.accepted, l.rejected), (3, 2));
        assert_eq!(l.errors.len(), 1, "{:?}", l.errors);
        assert!(
            l.rejections[0].contains("6 data bytes, dut.link.length = 4"),
            "{:?}",
            l.rejections
        );
        assert!(
            l.rejections[1].contains("3 data bytes"),
            "{:?}",
            l.rejections
        );
        // Without `length`, a longer frame is taken, a shorter one refused.
        let mut dec = CanDecoder::new(&can_port(None)).unwrap();
        assert_eq!(dec.push(&[0, 0, 250, 0, 1, 2, 3, 4]), Some(3.5));
        assert_eq!(dec.push(&[0, 0, 250]), None);
        assert_eq!((dec.accepted, dec.rejected), (1, 1));
    }

    #[test]
    fn a_can_dut_needs_a_virtual_canopen_dut() {
        let port = can_port(None);
        let can = DutConfig {
            format: ratebench_devices::DutFormat::Canopen,
            ..DutConfig::default()
        };
        assert!(port.check_virtual("s.toml", &can).is_ok());
        assert!(port.check_virtual("s.toml", &DutConfig::default()).is_err());
        let ascii = DutPort::Ascii {
            path: "x".into(),
            baud: 115_200,
            columns: AsciiColumns::TimeRate,
        };
        assert!(ascii.check_virtual("s.toml", &can).is_err());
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
