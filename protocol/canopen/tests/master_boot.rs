//! The master side: the SDO client against this crate's object-dictionary server, frame by
//! frame; the boot-up of nodes on an in-memory bus (configuration, read-back, lost frames,
//! aborts mid-configuration, identity mismatch, verify only); the master's heartbeat.

use embedded_can::Frame;
use ratebench_canopen::NodeId;
use ratebench_canopen::boot::{BootError, BootOptions, BootSet, BootUp, NodeSetup, NodeState};
use ratebench_canopen::client::{SdoClient, SdoErrorKind, Step, Transferred};
use ratebench_canopen::master::{MasterHeartbeat, MasterHeartbeatSetup};
use ratebench_canopen::nmt::{NmtCommand, NmtMessage, NmtState, NmtTarget};
use ratebench_canopen::sdo::{
    AbortCode, Access, ObjectDictionary, SdoRequest, SdoResponse, SegmentData, Value,
};
use socketcan::CanFrame;
use std::time::Duration;

mod common;
use common::{frame, node};

fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

// ---------------------------------------------------------------- SDO client

fn string_od() -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    od.insert(
        0x1008,
        0,
        Value::VisibleString("ratebench test drive, 29 chrs".into()),
        Access::Const,
    )
    .insert(0x2000, 0, Value::Domain(vec![]), Access::ReadWrite)
    .insert(0x6060, 0, Value::I8(0), Access::ReadWrite)
    .insert(0x1600, 1, Value::U32(0), Access::ReadOnly);
    od
}

/// Runs a transfer between a client and a server to the end; the outcome and the number of
/// frames the client sent.
fn run(
    client: &mut SdoClient,
    od: &mut ObjectDictionary,
    first: CanFrame,
) -> (
    Result<Transferred, ratebench_canopen::client::SdoError>,
    usize,
) {
    let mut to_server = Some(first);
    for sent in 1..10_000 {
        let req = to_server.take().expect("the client has something to send");
        let reply = od.serve(client.node(), &req).unwrap().unwrap().reply;
        let Step { send, done } = client.on_frame(&reply, ms(0)).expect("reply for us");
        if let Some(d) = done {
            assert!(!client.is_busy());
            return (d, sent);
        }
        to_server = send;
    }
    panic!("transfer did not end");
}

#[test]
fn client_expedited_and_segmented_transfers() {
    let mut od = string_od();
    let mut c = SdoClient::new(node(5), ms(100));
    // segmented upload of 29 characters: initiate + 5 segments
    let f = c.start_upload(0x1008, 0, ms(0)).unwrap();
    let (r, sent) = run(&mut c, &mut od, f);
    assert_eq!(
        r.unwrap(),
        Transferred::Uploaded(b"ratebench test drive, 29 chrs".to_vec())
    );
    assert_eq!(sent, 1 + 5);
    // segmented download of 20 bytes: initiate + 3 segments, then read back
    let data: Vec<u8> = (0..20).collect();
    let f = c.start_download(0x2000, 0, &data, ms(0)).unwrap();
    let (r, sent) = run(&mut c, &mut od, f);
    assert_eq!(r.unwrap(), Transferred::Downloaded);
    assert_eq!(sent, 1 + 3);
    assert_eq!(od.get(0x2000, 0), Some(Value::Domain(data.clone())));
    let f = c.start_upload(0x2000, 0, ms(0)).unwrap();
    assert_eq!(
        run(&mut c, &mut od, f).0.unwrap(),
        Transferred::Uploaded(data)
    );
    // expedited, both ways
    let f = c.start_download(0x6060, 0, &[10], ms(0)).unwrap();
    assert_eq!(run(&mut c, &mut od, f), (Ok(Transferred::Downloaded), 1));
    let f = c.start_upload(0x6060, 0, ms(0)).unwrap();
    assert_eq!(
        run(&mut c, &mut od, f),
        (Ok(Transferred::Uploaded(vec![10])), 1)
    );
    assert_eq!(c.requests_sent(), 6 + 4 + 4 + 1 + 1);
}

#[test]
fn client_errors_name_node_object_and_abort() {
    let mut od = string_od();
    let mut c = SdoClient::new(node(1), ms(100));
    let f: CanFrame = c
        .start_download(0x1600, 1, &[0x10, 0, 0x40, 0x60], ms(0))
        .unwrap();
    // the server says read-only; a drive says "cannot be mapped": fake that reply
    let _ = od.serve(node(1), &f);
    let reply: CanFrame = SdoResponse::Abort {
        index: 0x1600,
        subindex: 1,
        code: AbortCode::CannotMap,
    }
    .encode(node(1))
    .unwrap();
    let step = c.on_frame(&reply, ms(3)).unwrap();
    assert_eq!(step.send, None, "no abort is sent back for an abort");
    let err = step.done.unwrap().unwrap_err();
    assert_eq!(err.abort_code(), Some(AbortCode::CannotMap));
    assert_eq!(
        err.to_string(),
        "node 1: 0x1600 sub 1: SDO abort 0x06040041 (object cannot be mapped to the PDO)"
    );
    // the real server's abort is named the same way
    let f = c
        .start_download(0x1600, 1, &[0x10, 0, 0x40, 0x60], ms(0))
        .unwrap();
    let (r, _) = run(&mut c, &mut od, f);
    assert_eq!(
        r.unwrap_err().to_string(),
        "node 1: 0x1600 sub 1: SDO abort 0x06010002 (attempt to write a read only object)"
    );
    // busy
    let _ = c.start_upload::<CanFrame>(0x1008, 0, ms(0)).unwrap();
    let e = c.start_upload::<CanFrame>(0x6060, 0, ms(0)).unwrap_err();
    assert_eq!(
        e.kind,
        SdoErrorKind::Busy {
            busy_index: 0x1008,
            busy_subindex: 0
        }
    );
    // timeout: nothing before the time, then the error and an abort 0x05040000
    assert!(c.poll::<CanFrame>(ms(100)).is_none());
    let step = c.poll::<CanFrame>(ms(101)).unwrap();
    let (n, abort) = SdoRequest::decode(&step.send.unwrap()).unwrap();
    assert_eq!(
        (n, abort),
        (
            node(1),
            SdoRequest::Abort {
                index: 0x1008,
                subindex: 0,
                code: AbortCode::Timeout
            }
        )
    );
    assert_eq!(
        step.done.unwrap().unwrap_err().to_string(),
        "node 1: 0x1008 sub 0: SDO timeout: no reply within 100 ms"
    );
    assert!(!c.is_busy());
    // replies when idle, and from other nodes, are ignored
    assert!(c.on_frame(&reply, ms(0)).is_none());
    let _ = c.start_upload::<CanFrame>(0x6060, 0, ms(0)).unwrap();
    assert!(
        c.on_frame(&frame(0x582, &[0x4F, 0x60, 0x60, 0, 1, 0, 0, 0]), ms(0))
            .is_none()
    );
}

#[test]
fn client_aborts_a_server_that_breaks_the_protocol() {
    let mut c = SdoClient::new(node(5), ms(100));
    let reply = |r: SdoResponse| -> CanFrame { r.encode(node(5)).unwrap() };
    // The server's answer `r` at 2 ms: the client's step.
    let answer = |c: &mut SdoClient, r: SdoResponse| c.on_frame(&reply(r), ms(2)).unwrap();
    // An upload of 0x1008 started, the server initiating it with `size`: the client's step.
    let initiated = |c: &mut SdoClient, size: u32| {
        let _ = c.start_upload::<CanFrame>(0x1008, 0, ms(0)).unwrap();
        c.on_frame(
            &reply(SdoResponse::InitiateUpload {
                index: 0x1008,
                subindex: 0,
                size: Some(size),
            }),
            ms(1),
        )
    };
    // An upload segment of seven bytes 1, with these toggle and last bits.
    let seven_ones = |toggle, last| SdoResponse::UploadSegment {
        toggle,
        last,
        data: SegmentData::new(&[1; 7]).unwrap(),
    };
    let abort_sent = |s: &Step<CanFrame>| match SdoRequest::decode(s.send.as_ref().unwrap()) {
        Ok((_, SdoRequest::Abort { code, .. })) => code,
        other => panic!("{other:?}"),
    };
    // toggle bit not alternated in an upload
    let s = initiated(&mut c, 10).unwrap();
    assert_eq!(
        SdoRequest::decode(s.send.as_ref().unwrap()).unwrap().1,
        SdoRequest::UploadSegment { toggle: false }
    );
    let s = answer(&mut c, seven_ones(true, false));
    assert_eq!(abort_sent(&s), AbortCode::ToggleBit);
    assert!(matches!(
        s.done.unwrap().unwrap_err().kind,
        SdoErrorKind::Protocol {
            code: AbortCode::ToggleBit,
            ..
        }
    ));
    // more bytes than the size the server indicated
    initiated(&mut c, 5);
    let s = answer(&mut c, seven_ones(false, true));
    assert_eq!(abort_sent(&s), AbortCode::LengthTooHigh);
    // a reply of the wrong kind in the middle of a segmented upload
    initiated(&mut c, 10);
    let s = answer(
        &mut c,
        SdoResponse::Download {
            index: 0x1008,
            subindex: 0,
        },
    );
    assert_eq!(abort_sent(&s), AbortCode::InvalidCommand);
    // a stale reply is ignored, the transfer goes on: one for another object, and, for the
    // same object, a download confirmation while an upload is initiated (the late reply to a
    // write that timed out and was sent again, arriving during its read back; seen in the
    // vcan VM)
    let _ = c.start_upload::<CanFrame>(0x1008, 0, ms(0)).unwrap();
    for stale in [
        SdoResponse::Download {
            index: 0x1017,
            subindex: 0,
        },
        SdoResponse::Download {
            index: 0x1008,
            subindex: 0,
        },
        SdoResponse::Abort {
            index: 0x1017,
            subindex: 0,
            code: AbortCode::GeneralError,
        },
    ] {
        assert!(c.on_frame(&reply(stale), ms(1)).is_none());
    }
    assert!(c.is_busy());
    let s = answer(
        &mut c,
        SdoResponse::Upload {
            index: 0x1008,
            subindex: 0,
            data: ratebench_canopen::sdo::ExpeditedData::new(b"ok").unwrap(),
        },
    );
    assert_eq!(s.done, Some(Ok(Transferred::Uploaded(b"ok".to_vec()))));
    // a malformed reply
    let _ = c.start_upload::<CanFrame>(0x1008, 0, ms(0)).unwrap();
    let s = c.on_frame(&frame(0x585, &[0x43, 0x08]), ms(1)).unwrap();
    assert_eq!(abort_sent(&s), AbortCode::InvalidCommand);
    assert!(s.done.unwrap().is_err());
    // the timer restarts with each request: a slow but steady segmented upload is fine
    let mut od = string_od();
    let mut now = ms(0);
    let mut f: CanFrame = c.start_upload(0x1008, 0, now).unwrap();
    loop {
        now += ms(90);
        assert!(c.poll::<CanFrame>(now).is_none());
        let r = od.serve(node(5), &f).unwrap().unwrap().reply;
        let s = c.on_frame(&r, now).unwrap();
        if let Some(d) = s.done {
            assert!(d.is_ok());
            break;
        }
        f = s.send.unwrap();
    }
    assert!(now >= ms(500), "several timeouts' worth in total");
}

// ---------------------------------------------------------------- boot-up on an in-memory bus

const MASTER: u8 = 0x7F;

fn master() -> MasterHeartbeatSetup {
    MasterHeartbeatSetup {
        node_id: node(MASTER),
        period_ms: 100,
    }
}

/// A drive-like node: an object dictionary with the objects a boot-up writes, and NMT.
struct TestNode {
    id: NodeId,
    od: ObjectDictionary,
    nmt: NmtState,
    /// Objects whose download the node refuses with this code.
    refuse: Vec<((u16, u8), AbortCode)>,
    /// Objects whose download the node confirms but ignores.
    ignore: Vec<(u16, u8)>,
    /// Requests (counted from 0) whose reply is lost.
    lose: Vec<usize>,
    requests: usize,
    nmt_seen: Vec<NmtCommand>,
    /// How long the node takes to reach operational after NMT start, ms (its heartbeat says
    /// pre-operational until then).
    start_delay_ms: u64,
    /// Ms left before a delayed start takes effect.
    starting: Option<u64>,
    /// Ms since its last heartbeat.
    since_beat: u64,
    /// NMT start commands lost before they reach the node.
    lose_starts: u32,
}

fn drive_od(product: u32) -> ObjectDictionary {
    let mut od = ObjectDictionary::new();
    od.insert(0x1000, 0, Value::U32(0x0002_0192), Access::Const)
        .insert(0x1005, 0, Value::U32(0x80), Access::ReadWrite)
        .insert(0x1016, 0, Value::U8(1), Access::Const)
        .insert(0x1016, 1, Value::U32(0), Access::ReadWrite)
        .insert(0x1017, 0, Value::U16(0), Access::ReadWrite)
        .insert(0x1018, 0, Value::U8(4), Access::Const)
        .insert(0x1018, 1, Value::U32(0x0000_0A1B), Access::Const)
        .insert(0x1018, 2, Value::U32(product), Access::Const)
        .insert(0x1018, 3, Value::U32(0x0001_0000), Access::Const)
        .insert(0x1018, 4, Value::U32(42), Access::Const)
        .insert(0x6007, 0, Value::I16(0), Access::ReadWrite)
        .insert(0x6060, 0, Value::I8(0), Access::ReadWrite);
    for (comm, map) in [(0x1400, 0x1600), (0x1800, 0x1A00)] {
        od.insert(comm, 1, Value::U32(0x8000_0000), Access::ReadWrite)
            .insert(comm, 2, Value::U8(0xFF), Access::ReadWrite)
            .insert(comm, 3, Value::U16(0), Access::ReadWrite)
            .insert(comm, 5, Value::U16(0), Access::ReadWrite)
            .insert(map, 0, Value::U8(0), Access::ReadWrite);
        for s in 1..=8 {
            od.insert(map, s, Value::U32(0), Access::ReadWrite);
        }
    }
    od
}

impl TestNode {
    fn new(n: u8, product: u32) -> Self {
        Self {
            id: node(n),
            od: drive_od(product),
            nmt: NmtState::PreOperational,
            refuse: Vec::new(),
            ignore: Vec::new(),
            lose: Vec::new(),
            requests: 0,
            nmt_seen: Vec::new(),
            start_delay_ms: 0,
            starting: None,
            since_beat: 0,
            lose_starts: 0,
        }
    }

    /// One ms passes: a delayed start may take effect, and the producer heartbeat (0x1017,
    /// 0 = none) is due every period.
    fn tick(&mut self) -> Option<CanFrame> {
        if let Some(left) = self.starting {
            if left <= 1 {
                self.nmt = NmtState::Operational;
                self.starting = None;
            } else {
                self.starting = Some(left - 1);
            }
        }
        let period = match self.od.get(0x1017, 0) {
            Some(Value::U16(p)) if p > 0 => u64::from(p),
            _ => return None,
        };
        self.since_beat += 1;
        (self.since_beat >= period).then(|| {
            self.since_beat = 0;
            self.heartbeat()
        })
    }

    fn boot_up(&self) -> CanFrame {
        frame(0x700 + u16::from(self.id.get()), &[0])
    }

    fn heartbeat(&self) -> CanFrame {
        frame(0x700 + u16::from(self.id.get()), &[self.nmt.code()])
    }

    /// The node's answer to a frame on the bus.
    fn handle(&mut self, f: &CanFrame) -> Option<CanFrame> {
        if let Ok(m) = NmtMessage::decode(f) {
            if m.command == NmtCommand::Start && self.lose_starts > 0 {
                self.lose_starts -= 1;
                return None;
            }
            if m.target.addresses(self.id) {
                self.nmt_seen.push(m.command);
                self.starting = None;
                self.nmt = match m.command {
                    NmtCommand::Start if self.start_delay_ms > 0 => {
                        self.starting = Some(self.start_delay_ms);
                        self.nmt
                    }
                    NmtCommand::Start => NmtState::Operational,
                    NmtCommand::Stop => NmtState::Stopped,
                    _ => NmtState::PreOperational,
                };
            }
            return None;
        }
        let Ok((n, req)) = SdoRequest::decode(f) else {
            return None;
        };
        if n != self.id {
            return None;
        }
        let k = self.requests;
        self.requests += 1;
        let obj = match req {
            SdoRequest::Download {
                index, subindex, ..
            } => Some((index, subindex)),
            _ => None,
        };
        // CiA 301: a PDO's COB-ID may not change while the PDO exists (bit 31 clear)
        let cob_change_while_valid = match (req, obj) {
            (SdoRequest::Download { data, .. }, Some((i, 1)))
                if (0x1400..=0x15FF).contains(&i) || (0x1800..=0x19FF).contains(&i) =>
            {
                matches!(self.od.get(i, 1), Some(Value::U32(cur))
                    if cur & 0x8000_0000 == 0 && (data.to_u32() ^ cur) & 0x3FFF_FFFF != 0)
            }
            _ => false,
        };
        let refused = obj
            .and_then(|o| self.refuse.iter().find(|(r, _)| *r == o))
            .map(|r| r.1)
            .or(cob_change_while_valid.then_some(AbortCode::ValueRangeExceeded));
        let reply = if let Some(code) = refused {
            let (index, subindex) = obj.unwrap();
            Some(
                SdoResponse::Abort {
                    index,
                    subindex,
                    code,
                }
                .encode(self.id)
                .unwrap(),
            )
        } else if let Some(o) = obj.filter(|o| self.ignore.contains(o)) {
            Some(
                SdoResponse::Download {
                    index: o.0,
                    subindex: o.1,
                }
                .encode(self.id)
                .unwrap(),
            )
        } else {
            self.od.serve(self.id, f).map(|a| a.unwrap().reply)
        };
        if self.lose.contains(&k) { None } else { reply }
    }
}

/// Runs a boot-up set against nodes on a lossless in-memory bus, 1 ms per tick (each node's
/// heartbeat at the period written to its 0x1017), until every boot-up has ended; returns the
/// time it took and every frame the master sent.
fn run_boot(
    set: &mut BootSet,
    nodes: &mut [TestNode],
    start: &[CanFrame],
) -> (Duration, Vec<CanFrame>) {
    let mut sent = Vec::new();
    let mut now = ms(0);
    let mut to_master: Vec<CanFrame> = start.to_vec();
    for _ in 0..60_000 {
        let mut out = Vec::new();
        for f in to_master.drain(..) {
            out.extend(set.on_frame(&f, now));
        }
        out.extend(set.poll::<CanFrame>(now));
        for f in out {
            for n in nodes.iter_mut() {
                to_master.extend(n.handle(&f));
            }
            sent.push(f);
        }
        if set.finished() && to_master.is_empty() {
            return (now, sent);
        }
        now += ms(1);
        for n in nodes.iter_mut() {
            to_master.extend(n.tick());
        }
    }
    panic!("boot-up did not end");
}

fn drive_setup() -> NodeSetup {
    toml::from_str(
        r#"
        node_id = 5
        configure = true
        heartbeat_producer_ms = 50
        heartbeat_consumer_ms = 250
        abort_connection = "quick_stop"
        sync_cob_id = 0x80
        sync_period_us = 10000
        mode = 10

        [identity]
        device_type = 0x00020192
        vendor_id = 0x0A1B
        product_code = 0x1234
        revision = 0x00010000

        [[rpdo]]
        number = 1
        transmission_type = 1
        event_timer_ms = 300
        mapping = [0x60400010, 0x60710010]

        [[tpdo]]
        number = 1
        transmission_type = 1
        inhibit_time_100us = 5
        mapping = [0x60410010, 0x606C0020, 0x60770010]

        [[tpdo]]
        number = 2
        cob_id = 0x3A5
        enabled = false
        transmission_type = 255
        event_timer_ms = 100
        "#,
    )
    .unwrap()
}

fn opts() -> BootOptions {
    BootOptions {
        boot_timeout: ms(1000),
        sdo_timeout: ms(50),
        sdo_retries: 0,
    }
}

fn downloads(sent: &[CanFrame]) -> usize {
    sent.iter()
        .filter(|f| {
            matches!(
                SdoRequest::decode(*f),
                Ok((
                    _,
                    SdoRequest::Download { .. } | SdoRequest::InitiateDownload { .. }
                ))
            )
        })
        .count()
}

fn nmt_commands(sent: &[CanFrame]) -> Vec<NmtCommand> {
    sent.iter()
        .filter_map(|f| NmtMessage::decode(f).ok())
        .map(|m| {
            assert_eq!(m.target, NmtTarget::Node(node(5)));
            m.command
        })
        .collect()
}

/// The drive [`drive_setup`] configures: node 5, product 0x1234, with the TPDO2 communication
/// objects (0x1801 sub 1, 2, 5) its setup writes.
fn drive_node() -> TestNode {
    let mut n = TestNode::new(5, 0x1234);
    for (sub, v) in [
        (1, Value::U32(0x8000_0000)),
        (2, Value::U8(0)),
        (5, Value::U16(0)),
    ] {
        n.od.insert(0x1801, sub, v, Access::ReadWrite);
    }
    n
}

#[test]
fn boot_up_configures_reads_back_and_starts() {
    let mut set = BootSet::new(&[drive_setup()], &master(), opts(), ms(0)).unwrap();
    assert!(!set.all_ready(), "not ready before the node is seen");
    let mut nodes = [drive_node()];
    let boot = nodes[0].boot_up();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    let b = set.node(node(5)).unwrap();
    assert_eq!(*b.state(), NodeState::Configured, "{:?}", b.state());
    assert!(set.all_ready());
    let od = &nodes[0].od;
    assert_eq!(od.get(0x1017, 0), Some(Value::U16(50)));
    assert_eq!(od.get(0x1016, 1), Some(Value::U32(0x007F_00FA)));
    assert_eq!(od.get(0x6007, 0), Some(Value::I16(3)));
    assert_eq!(od.get(0x6060, 0), Some(Value::I8(10)));
    assert_eq!(od.get(0x1005, 0), Some(Value::U32(0x80)));
    // RPDO1: predefined COB-ID 0x205, valid; sync; deadline 300 ms; 2 entries
    assert_eq!(od.get(0x1400, 1), Some(Value::U32(0x205)));
    assert_eq!(od.get(0x1400, 2), Some(Value::U8(1)));
    assert_eq!(od.get(0x1400, 5), Some(Value::U16(300)));
    assert_eq!(od.get(0x1600, 0), Some(Value::U8(2)));
    assert_eq!(od.get(0x1600, 1), Some(Value::U32(0x6040_0010)));
    assert_eq!(od.get(0x1600, 2), Some(Value::U32(0x6071_0010)));
    assert_eq!(od.get(0x1A00, 0), Some(Value::U8(3)));
    assert_eq!(od.get(0x1A00, 2), Some(Value::U32(0x606C_0020)));
    assert_eq!(od.get(0x1800, 1), Some(Value::U32(0x185)));
    assert_eq!(od.get(0x1800, 3), Some(Value::U16(5)));
    // TPDO2 configured but left disabled (bit 31 set), mapping untouched
    assert_eq!(od.get(0x1801, 1), Some(Value::U32(0x8000_03A5)));
    assert_eq!(od.get(0x1801, 2), Some(Value::U8(255)));
    assert_eq!(od.get(0x1801, 5), Some(Value::U16(100)));
    // 0x1006 is absent on this node: skipped, not an error
    assert_eq!(b.skipped(), &[(0x1006, 0)]);
    // NMT start, last; the node is operational
    assert_eq!(nmt_commands(&sent), vec![NmtCommand::Start]);
    assert!(
        matches!(NmtMessage::decode(sent.last().unwrap()), Ok(m) if m.command == NmtCommand::Start)
    );
    assert_eq!(nodes[0].nmt, NmtState::Operational);
    // every write precedes every read-back; the mapping follows CiA 301's procedure
    let objs: Vec<(bool, u16, u8, Vec<u8>)> = sent
        .iter()
        .filter_map(|f| match SdoRequest::decode(f).ok()?.1 {
            SdoRequest::Download {
                index,
                subindex,
                data,
            } => Some((true, index, subindex, data.as_bytes().to_vec())),
            SdoRequest::Upload { index, subindex } => Some((false, index, subindex, vec![])),
            _ => None,
        })
        .collect();
    let pos = |w: bool, i: u16, s: u8, d: &[u8]| {
        objs.iter()
            .position(|o| *o == (w, i, s, d.to_vec()))
            .unwrap_or_else(|| panic!("{i:#06x} sub {s} {d:?} not sent"))
    };
    let disable = pos(true, 0x1400, 1, &0x8000_0205u32.to_le_bytes());
    let count0 = pos(true, 0x1600, 0, &[0]);
    let entry1 = pos(true, 0x1600, 1, &0x6040_0010u32.to_le_bytes());
    let entry2 = pos(true, 0x1600, 2, &0x6071_0010u32.to_le_bytes());
    let count = pos(true, 0x1600, 0, &[2]);
    let enable = pos(true, 0x1400, 1, &0x205u32.to_le_bytes());
    assert!(
        disable < count0 && count0 < entry1 && entry1 < entry2 && entry2 < count && count < enable
    );
    let last_write = objs.iter().rposition(|o| o.0).unwrap();
    // the read-back starts with 0x1017, the first object written
    let first_read_back = objs
        .iter()
        .position(|o| !o.0 && (o.1, o.2) == (0x1017, 0))
        .unwrap();
    // before a PDO's COB-ID is written, it is read (to disable a valid PDO first)
    assert!(pos(false, 0x1400, 1, &[]) < disable);
    assert!(last_write < first_read_back);
    // identity: 0x1000 and the 3 expected 0x1018 values were read before any write
    let first_write = objs.iter().position(|o| o.0).unwrap();
    assert_eq!(
        objs[..first_write]
            .iter()
            .map(|o| (o.1, o.2))
            .collect::<Vec<_>>(),
        vec![(0x1000, 0), (0x1018, 1), (0x1018, 2), (0x1018, 3)]
    );
    // one SDO round trip per request; no retries
    let stats = b.stats();
    assert_eq!(stats.sdo_requests as usize, objs.len());
    assert_eq!(stats.retries, 0);
    assert!(stats.elapsed.is_some());
}

#[test]
fn boot_up_of_a_node_that_lacks_a_pdo_fails_with_the_abort_named() {
    // the drive setup names TPDO2, which this node does not have: 0x06020000 on 0x1801
    let mut set = BootSet::new(&[drive_setup()], &master(), opts(), ms(0)).unwrap();
    let mut nodes = [TestNode::new(5, 0x1234)];
    nodes[0]
        .od
        .insert(0x1801, 1, Value::U32(0), Access::ReadWrite);
    // with 0x1801 sub 1 present but sub 2 and 5 missing: the abort names sub 2
    let boot = nodes[0].boot_up();
    run_boot(&mut set, &mut nodes, &[boot]);
    let NodeState::Failed(e) = set.node(node(5)).unwrap().state() else {
        panic!("not failed")
    };
    assert_eq!(
        e.to_string(),
        "node 5: 0x1801 sub 2: SDO abort 0x06090011 (sub-index does not exist) [TPDO2 transmission type]"
    );
    assert!(!set.all_ready());
}

/// A boot set of [`setup_without_tpdo2`] alone, with the test master and options.
fn set_without_tpdo2() -> BootSet {
    BootSet::new(&[setup_without_tpdo2()], &master(), opts(), ms(0)).unwrap()
}

fn setup_without_tpdo2() -> NodeSetup {
    let mut s = drive_setup();
    s.tpdo.truncate(1);
    s
}

#[test]
fn abort_mid_configuration_keeps_the_node_out() {
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x1234)];
    nodes[0].refuse.push(((0x1600, 2), AbortCode::CannotMap));
    let boot = nodes[0].boot_up();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    let b = set.node(node(5)).unwrap();
    let NodeState::Failed(e) = b.state() else {
        panic!("{:?}", b.state())
    };
    assert_eq!(
        e.to_string(),
        "node 5: 0x1600 sub 2: SDO abort 0x06040041 (object cannot be mapped to the PDO) [RPDO1 mapping entry 2]"
    );
    assert!(
        matches!(e, BootError::Sdo { error, .. } if error.abort_code() == Some(AbortCode::CannotMap))
    );
    // the drive is never started and the caller is told not to enable it
    assert!(nmt_commands(&sent).is_empty());
    assert!(!set.all_ready());
    assert!(set.finished());
    assert_eq!(set.errors().len(), 1);
    // nothing was sent after the abort
    assert!(matches!(
        SdoRequest::decode(sent.last().unwrap()),
        Ok((
            _,
            SdoRequest::Download {
                index: 0x1600,
                subindex: 2,
                ..
            }
        ))
    ));
}

#[test]
fn identity_mismatch_keeps_the_node_out_before_any_write() {
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x9999)];
    let boot = nodes[0].boot_up();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    let NodeState::Failed(e) = set.node(node(5)).unwrap().state() else {
        panic!("not failed")
    };
    assert_eq!(
        *e,
        BootError::Identity {
            node: node(5),
            index: 0x1018,
            subindex: 2,
            what: "product code",
            expected: 0x1234,
            actual: 0x9999
        }
    );
    assert_eq!(
        e.to_string(),
        "node 5: identity mismatch: 0x1018 sub 2 (product code) is 0x00009999, expected 0x00001234"
    );
    assert_eq!(downloads(&sent), 0);
    assert!(nmt_commands(&sent).is_empty());
    assert!(!set.all_ready());
    // the node's configuration is untouched
    assert_eq!(nodes[0].od.get(0x1017, 0), Some(Value::U16(0)));
}

#[test]
fn lost_reply_times_out_or_is_retried() {
    // request 4 (0x1000, 0x1018 x3, then the first write: 0x1017) loses its reply
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x1234)];
    nodes[0].lose.push(4);
    let boot = nodes[0].boot_up();
    let (t, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    let NodeState::Failed(e) = set.node(node(5)).unwrap().state() else {
        panic!("not failed")
    };
    assert_eq!(
        e.to_string(),
        "node 5: 0x1017 sub 0: SDO timeout: no reply within 50 ms [producer heartbeat time]"
    );
    assert!(
        t >= ms(50) && t <= ms(60),
        "failed after the timeout: {t:?}"
    );
    // the client told the server it gave up
    assert!(sent.iter().any(|f| matches!(
        SdoRequest::decode(f),
        Ok((
            _,
            SdoRequest::Abort {
                code: AbortCode::Timeout,
                index: 0x1017,
                ..
            }
        ))
    )));
    assert!(nmt_commands(&sent).is_empty());

    // with retries, the same loss costs one timeout and one more round trip
    let o = BootOptions {
        sdo_retries: 2,
        ..opts()
    };
    let mut clean = BootSet::new(&[setup_without_tpdo2()], &master(), o, ms(0)).unwrap();
    let mut n0 = [TestNode::new(5, 0x1234)];
    let boot = n0[0].boot_up();
    run_boot(&mut clean, &mut n0, &[boot]);
    let mut set = BootSet::new(&[setup_without_tpdo2()], &master(), o, ms(0)).unwrap();
    let mut nodes = [TestNode::new(5, 0x1234)];
    nodes[0].lose.push(4);
    nodes[0].lose.push(20);
    run_boot(&mut set, &mut nodes, &[boot]);
    let b = set.node(node(5)).unwrap();
    assert_eq!(*b.state(), NodeState::Configured);
    assert_eq!(b.stats().retries, 2);
    assert_eq!(
        b.stats().sdo_requests,
        clean.node(node(5)).unwrap().stats().sdo_requests + 2
    );
    assert_eq!(nodes[0].od, n0[0].od, "the same configuration in the end");
}

#[test]
fn read_back_reports_every_difference() {
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x1234)];
    nodes[0].ignore.push((0x1017, 0));
    nodes[0].ignore.push((0x6060, 0));
    let boot = nodes[0].boot_up();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    let NodeState::Failed(BootError::ReadBack {
        node: n,
        differences,
    }) = set.node(node(5)).unwrap().state()
    else {
        panic!("no read-back error")
    };
    assert_eq!(*n, node(5));
    let d: Vec<_> = differences.iter().map(|d| d.to_string()).collect();
    assert_eq!(
        d,
        vec![
            "0x1017 sub 0 (producer heartbeat time): expected 0x32, read 0x0",
            "0x6060 sub 0 (modes of operation): expected 0xa, read 0x0",
        ]
    );
    assert!(nmt_commands(&sent).is_empty());
    assert!(!set.all_ready());
}

#[test]
fn verify_only_reads_and_never_writes() {
    // a node configured by a first boot-up, then verified by a second one
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x1234)];
    let boot = nodes[0].boot_up();
    run_boot(&mut set, &mut nodes, &[boot]);
    assert!(set.all_ready());
    let mut verify = setup_without_tpdo2();
    verify.configure = false;
    let mut set = BootSet::new(&[verify.clone()], &master(), opts(), ms(0)).unwrap();
    nodes[0].nmt = NmtState::PreOperational;
    let (_, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    assert_eq!(*set.node(node(5)).unwrap().state(), NodeState::Verified);
    assert!(set.all_ready());
    assert_eq!(downloads(&sent), 0);
    assert_eq!(nmt_commands(&sent), vec![NmtCommand::Start]);
    // a node that differs is reported, not changed
    nodes[0].od.set(0x1600, 2, Value::U32(0x6072_0010)).unwrap();
    nodes[0].od.set(0x1016, 1, Value::U32(0)).unwrap();
    let mut set = BootSet::new(&[verify], &master(), opts(), ms(0)).unwrap();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    let NodeState::Failed(e) = set.node(node(5)).unwrap().state() else {
        panic!("not failed")
    };
    assert_eq!(
        e.to_string(),
        "node 5: does not match the configuration (verify only): \
         0x1016 sub 1 (consumer heartbeat of node 127): expected 0x7f00fa, read 0x0; \
         0x1600 sub 2 (RPDO1 mapping entry 2): expected 0x60710010, read 0x60720010"
    );
    assert_eq!(downloads(&sent), 0);
    assert!(nmt_commands(&sent).is_empty());
}

#[test]
fn waits_for_boot_up_or_heartbeat() {
    // nothing comes: the node stays out after the boot timeout
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x1234)];
    let (t, sent) = run_boot(&mut set, &mut nodes, &[]);
    assert!(sent.is_empty());
    assert_eq!(t, ms(1001));
    assert_eq!(
        set.errors()[0].to_string(),
        "node 5: no boot-up message or heartbeat within 1001 ms"
    );
    // a heartbeat of a node already operational: sent to pre-operational first
    let mut set = set_without_tpdo2();
    nodes[0].nmt = NmtState::Operational;
    let hb = nodes[0].heartbeat();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[hb]);
    assert!(set.all_ready());
    assert_eq!(
        nmt_commands(&sent),
        vec![NmtCommand::EnterPreOperational, NmtCommand::Start]
    );
    assert_eq!(
        nodes[0].nmt_seen,
        vec![NmtCommand::EnterPreOperational, NmtCommand::Start]
    );
    // a stopped node has no SDO: sent to pre-operational even to be verified only
    let mut verify = setup_without_tpdo2();
    verify.configure = false;
    let mut set = BootSet::new(&[verify.clone()], &master(), opts(), ms(0)).unwrap();
    nodes[0].nmt = NmtState::Stopped;
    let hb = nodes[0].heartbeat();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[hb]);
    assert!(set.all_ready());
    assert_eq!(
        nmt_commands(&sent),
        vec![NmtCommand::EnterPreOperational, NmtCommand::Start]
    );
    // an operational node is verified as it runs
    let mut set = BootSet::new(&[verify], &master(), opts(), ms(0)).unwrap();
    let hb = nodes[0].heartbeat();
    assert_eq!(nodes[0].nmt, NmtState::Operational);
    let (_, sent) = run_boot(&mut set, &mut nodes, &[hb]);
    assert!(set.all_ready());
    assert_eq!(nmt_commands(&sent), vec![NmtCommand::Start]);
    // other nodes' heartbeats do not count
    let mut b = BootUp::new(&setup_without_tpdo2(), &master(), opts(), ms(0)).unwrap();
    assert!(b.on_frame(&frame(0x706, &[0]), ms(1)).is_empty());
    assert_eq!(*b.state(), NodeState::Waiting);
    assert_eq!(b.on_frame(&frame(0x705, &[0]), ms(2)).len(), 1);
    assert_eq!(*b.state(), NodeState::Configuring);
}

#[test]
fn a_node_that_reboots_mid_configuration_is_configured_again() {
    let mut b = BootUp::new(&setup_without_tpdo2(), &master(), opts(), ms(0)).unwrap();
    let mut n = TestNode::new(5, 0x1234);
    let mut now = ms(0);
    let mut inbox = vec![n.boot_up()];
    let mut rebooted = false;
    for _ in 0..10_000 {
        let mut out = Vec::new();
        for f in inbox.drain(..) {
            out.extend(b.on_frame(&f, now));
        }
        out.extend(b.poll::<CanFrame>(now));
        for f in out {
            inbox.extend(n.handle(&f));
        }
        if !rebooted && n.od.get(0x1600, 0) == Some(Value::U8(0)) && n.requests > 10 {
            // the node resets: its objects return to their defaults, it says boot-up
            n.od = drive_od(0x1234);
            inbox.push(n.boot_up());
            rebooted = true;
        }
        if b.state().is_finished() && inbox.is_empty() {
            break;
        }
        now += ms(1);
        inbox.extend(n.tick());
    }
    assert!(rebooted);
    assert_eq!(*b.state(), NodeState::Configured, "{:?}", b.state());
    assert_eq!(n.od.get(0x1600, 0), Some(Value::U8(2)));
    assert_eq!(n.od.get(0x1017, 0), Some(Value::U16(50)));
}

#[test]
fn all_ready_needs_every_node() {
    let mut other = setup_without_tpdo2();
    other.node_id = node(6);
    other.identity.product_code = Some(0x6666);
    let mut set = BootSet::new(
        &[setup_without_tpdo2(), other.clone()],
        &master(),
        opts(),
        ms(0),
    )
    .unwrap();
    let mut nodes = [TestNode::new(5, 0x1234), TestNode::new(6, 0x1234)];
    let boots = [nodes[0].boot_up(), nodes[1].boot_up()];
    run_boot(&mut set, &mut nodes, &boots);
    assert!(set.node(node(5)).unwrap().state().is_ready());
    assert!(!set.node(node(6)).unwrap().state().is_ready());
    assert!(!set.all_ready(), "one failed node keeps the drive disabled");
    assert!(
        set.errors()[0]
            .to_string()
            .starts_with("node 6: identity mismatch")
    );
    // both good
    other.identity.product_code = Some(0x1234);
    let mut set = BootSet::new(&[setup_without_tpdo2(), other], &master(), opts(), ms(0)).unwrap();
    let mut nodes = [TestNode::new(5, 0x1234), TestNode::new(6, 0x1234)];
    run_boot(&mut set, &mut nodes, &boots);
    assert!(set.all_ready());
    assert_eq!(nodes[1].od.get(0x1400, 1), Some(Value::U32(0x206)));
    // nothing to boot: not ready
    let empty = BootSet::new(&[], &master(), opts(), ms(0)).unwrap();
    assert!(!empty.all_ready());
    // the same node twice is refused
    let e = BootSet::new(
        &[setup_without_tpdo2(), setup_without_tpdo2()],
        &master(),
        opts(),
        ms(0),
    )
    .unwrap_err();
    assert!(e.to_string().contains("node 5: node_id"), "{e}");
}

/// Runs one node's boot-up, 1 ms per tick, for `limit` ms or until it ends; returns, per ms,
/// whether the set was ready and whether the node was operational, and the ms NMT start went
/// out.
fn watch_start(set: &mut BootSet, n: &mut TestNode, limit: u64) -> (Vec<(bool, bool)>, u64) {
    let mut inbox = vec![n.boot_up()];
    let mut seen = Vec::new();
    let mut start_at = None;
    for t in 0..limit {
        let now = ms(t);
        let mut out = Vec::new();
        for f in inbox.drain(..) {
            out.extend(set.on_frame(&f, now));
        }
        out.extend(set.poll::<CanFrame>(now));
        for f in out {
            if NmtMessage::decode(&f).is_ok_and(|m| m.command == NmtCommand::Start) {
                start_at.get_or_insert(t);
            }
            inbox.extend(n.handle(&f));
        }
        seen.push((set.all_ready(), n.nmt == NmtState::Operational));
        if set.finished() {
            break;
        }
        inbox.extend(n.tick());
    }
    (seen, start_at.expect("NMT start sent"))
}

#[test]
fn not_ready_before_the_node_reports_operational() {
    // the node takes 400 ms after NMT start to reach operational; its heartbeat (50 ms, as
    // configured) says pre-operational until then
    let mut set = set_without_tpdo2();
    let mut n = TestNode::new(5, 0x1234);
    n.start_delay_ms = 400;
    let (seen, start_at) = watch_start(&mut set, &mut n, 5_000);
    let ready_at = seen.iter().position(|s| s.0).expect("ready at last") as u64;
    let operational_at = seen.iter().position(|s| s.1).expect("operational") as u64;
    assert!(
        seen.iter().all(|&(ready, op)| !ready || op),
        "ready while the node was not operational"
    );
    assert_eq!(operational_at, start_at + 400, "the node's own delay");
    // its next heartbeat (at most a period, 50 ms, later) says operational
    assert!(
        ready_at >= operational_at && ready_at <= operational_at + 51,
        "start {start_at} ms, operational {operational_at} ms, ready {ready_at} ms"
    );
    let b = set.node(node(5)).unwrap();
    assert_eq!(*b.state(), NodeState::Configured);
    assert_eq!(b.nmt_state(), Some(NmtState::Operational));
    assert_eq!(
        b.stats().elapsed,
        Some(ms(ready_at)),
        "the boot-up time includes the wait"
    );

    // a node that never gets there stays out, named, after the boot timeout (1 s)
    let mut set = set_without_tpdo2();
    let mut n = TestNode::new(5, 0x1234);
    n.start_delay_ms = 60_000;
    let (seen, start_at) = watch_start(&mut set, &mut n, 5_000);
    assert!(seen.iter().all(|s| !s.0), "never ready");
    assert_eq!(seen.len() as u64, start_at + 1002, "failed after 1 s");
    assert_eq!(
        set.errors()[0].to_string(),
        "node 5: NMT start sent 1001 ms ago, but its heartbeat still says pre-operational, not operational"
    );

    // a lost NMT start is sent again after 500 ms while the heartbeat says pre-operational
    let mut set = set_without_tpdo2();
    let mut n = TestNode::new(5, 0x1234);
    n.lose_starts = 1;
    let (seen, start_at) = watch_start(&mut set, &mut n, 5_000);
    let operational_at = seen.iter().position(|s| s.1).expect("operational") as u64;
    assert_eq!(operational_at, start_at + 500, "the second NMT start");
    assert!(set.all_ready());
    assert_eq!(
        n.nmt_seen
            .iter()
            .filter(|c| **c == NmtCommand::Start)
            .count(),
        1,
        "one start lost, one received"
    );

    // a node set up without a heartbeat, that never sent one, is taken at its word
    let mut quiet = setup_without_tpdo2();
    quiet.heartbeat_producer_ms = None;
    let mut set = BootSet::new(&[quiet], &master(), opts(), ms(0)).unwrap();
    let mut n = TestNode::new(5, 0x1234);
    n.start_delay_ms = 400;
    let (seen, start_at) = watch_start(&mut set, &mut n, 5_000);
    assert_eq!(seen.iter().position(|s| s.0), Some(start_at as usize));
}

// ---------------------------------------------------------------- setup validation

#[test]
fn consumer_heartbeat_must_watch_the_master_within_3_periods() {
    let mut s = setup_without_tpdo2();
    for (t, ok) in [(100u16, false), (101, true), (300, true), (301, false)] {
        s.heartbeat_consumer_ms = Some(t);
        let r = s.validate(&master());
        assert_eq!(r.is_ok(), ok, "{t} ms: {r:?}");
        if let Err(e) = r {
            assert_eq!(
                e.to_string(),
                format!(
                    "config `node 5: heartbeat_consumer_ms`: {t} is not allowed, more than one and at most 3 master heartbeat periods of 100 ms: 101..=300 ms"
                )
            );
        }
    }
    // BootUp::new validates too
    s.heartbeat_consumer_ms = Some(400);
    assert!(BootUp::new(&s, &master(), opts(), ms(0)).is_err());
    // a master that sends no heartbeat cannot be watched
    let silent = MasterHeartbeatSetup {
        node_id: node(MASTER),
        period_ms: 0,
    };
    s.heartbeat_consumer_ms = Some(100);
    assert!(s.validate(&silent).is_err());
    assert!(silent.validate().is_err());
    assert!(MasterHeartbeat::new(&silent).is_err());
}

#[test]
fn setup_errors_name_the_key() {
    let bad = |toml_text: &str| -> String {
        let s: NodeSetup = toml::from_str(toml_text).unwrap();
        s.validate(&master()).unwrap_err().to_string()
    };
    assert_eq!(
        bad("node_id = 127"),
        "config `node 127: node_id`: 127 is not allowed, any node-ID but the master's (127)"
    );
    assert_eq!(
        bad("node_id = 5\n[[rpdo]]\nnumber = 5\ntransmission_type = 1"),
        "config `node 5: rpdo 5: number`: 5 is not allowed, 1..=4"
    );
    assert_eq!(
        bad(
            "node_id = 5\n[[tpdo]]\nnumber = 1\ntransmission_type = 1\n[[tpdo]]\nnumber = 1\ntransmission_type = 1"
        ),
        "config `node 5: tpdo 1: number`: 1 is not allowed, each PDO number once"
    );
    assert_eq!(
        bad("node_id = 5\n[[tpdo]]\nnumber = 1\ncob_id = 0x800\ntransmission_type = 1"),
        "config `node 5: tpdo 1: cob_id`: 0x800 is not allowed, 0x001..=0x7ff"
    );
    assert!(
        bad("node_id = 5\n[[rpdo]]\nnumber = 1\ninhibit_time_100us = 3\ntransmission_type = 1")
            .contains("only on a TPDO")
    );
    // deserialisation errors: unknown keys, bad values
    for text in [
        "node_id = 0",
        "node_id = 5\nheartbeat_consumer = 3",
        "node_id = 5\nabort_connection = \"brake\"",
        "node_id = 5\n[[tpdo]]\nnumber = 1\ntransmission_type = 245",
        "node_id = 5\n[[tpdo]]\nnumber = 1\ntransmission_type = 1\nmapping = [0x60410010, 0x606C0040, 0x60770010]",
        "node_id = 5\n[identity]\nproduct = 3",
    ] {
        assert!(toml::from_str::<NodeSetup>(text).is_err(), "{text}");
    }
    // defaults: configure, PDO enabled
    let s: NodeSetup =
        toml::from_str("node_id = 9\n[[rpdo]]\nnumber = 2\ntransmission_type = 255").unwrap();
    assert!(s.configure && s.rpdo[0].enabled && s.rpdo[0].mapping.is_none());
}

// ---------------------------------------------------------------- the master's heartbeat

#[test]
fn master_heartbeat_producer() {
    let mut hb = MasterHeartbeat::new(&MasterHeartbeatSetup {
        node_id: node(0x7E),
        period_ms: 100,
    })
    .unwrap();
    assert_eq!(hb.node(), node(0x7E));
    let mut sent = Vec::new();
    for t in (0..=1000).step_by(10) {
        if let Some(f) = hb.poll::<CanFrame>(ms(t)) {
            let f = f.unwrap();
            assert_eq!(f.data(), &[0x05], "operational");
            assert_eq!(f.id(), embedded_can::StandardId::new(0x77E).unwrap().into());
            sent.push(t);
        }
    }
    assert_eq!(sent, (0..=1000).step_by(100).collect::<Vec<_>>());
    hb.set_state(NmtState::PreOperational);
    assert_eq!(
        hb.poll::<CanFrame>(ms(1100)).unwrap().unwrap().data(),
        &[0x7F]
    );
    let s: MasterHeartbeatSetup = toml::from_str("node_id = 126\nperiod_ms = 50").unwrap();
    assert_eq!(s.period(), ms(50));
}

#[test]
fn a_boot_up_message_after_the_end_boots_the_node_again() {
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x1234)];
    let boot = nodes[0].boot_up();
    run_boot(&mut set, &mut nodes, &[boot]);
    assert!(set.all_ready());
    // the node resets: defaults back, boot-up message
    nodes[0].od = drive_od(0x1234);
    nodes[0].nmt = NmtState::PreOperational;
    let out = set.on_frame(&boot, ms(5000));
    assert!(!set.all_ready(), "not ready while booted again");
    assert_eq!(*set.node(node(5)).unwrap().state(), NodeState::Configuring);
    assert_eq!(out.len(), 1, "the first read goes out at once");
    let replies: Vec<CanFrame> = out.iter().filter_map(|f| nodes[0].handle(f)).collect();
    run_boot(&mut set, &mut nodes, &replies);
    assert!(set.all_ready());
    assert_eq!(nodes[0].od.get(0x1600, 0), Some(Value::U8(2)));
    // a failed node gets another chance at its next boot-up message
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x9999)];
    run_boot(&mut set, &mut nodes, &[boot]);
    assert!(!set.all_ready());
    nodes[0].od = drive_od(0x1234); // the right drive was fitted
    run_boot(&mut set, &mut nodes, &[boot]);
    assert!(set.all_ready());
}

mod client_properties {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(common::proptest_config(0xC11E_0007))]

        /// Any bytes written through the client come back the same through it, and the
        /// number of requests is what CiA 301 says: 1 expedited, else 1 + ceil(n / 7).
        #[test]
        fn client_round_trip(data in proptest::collection::vec(any::<u8>(), 0..100)) {
            let mut od = ObjectDictionary::new();
            od.insert(0x2000, 0, Value::Domain(vec![9]), Access::ReadWrite);
            let mut c = SdoClient::new(node(5), ms(100));
            let f = c.start_download(0x2000, 0, &data, ms(0)).unwrap();
            let (r, sent) = run(&mut c, &mut od, f);
            prop_assert_eq!(r.unwrap(), Transferred::Downloaded);
            let expected = if (1..=4).contains(&data.len()) {
                1
            } else {
                1 + data.len().div_ceil(7).max(1)
            };
            prop_assert_eq!(sent, expected);
            let f = c.start_upload(0x2000, 0, ms(0)).unwrap();
            let (r, _) = run(&mut c, &mut od, f);
            prop_assert_eq!(r.unwrap(), Transferred::Uploaded(data));
        }

        /// Whatever the server sends, the client never panics, and every frame it sends is a
        /// valid SDO request; once it reports an outcome it is idle.
        #[test]
        fn client_survives_any_reply(
            replies in proptest::collection::vec(any::<[u8; 8]>(), 1..20),
            upload: bool,
            len in 0usize..20,
        ) {
            let mut c = SdoClient::new(node(5), ms(100));
            let first: CanFrame = if upload {
                c.start_upload(0x2000, 0, ms(0)).unwrap()
            } else {
                c.start_download(0x2000, 0, &vec![7; len], ms(0)).unwrap()
            };
            prop_assert!(SdoRequest::decode(&first).is_ok());
            for d in replies {
                if let Some(step) = c.on_frame(&frame(0x585, &d), ms(1)) {
                    if let Some(f) = &step.send {
                        prop_assert!(SdoRequest::decode(f).is_ok());
                    }
                    if step.done.is_some() {
                        prop_assert!(!c.is_busy());
                        break;
                    }
                }
            }
        }
    }
}

#[test]
fn a_valid_pdo_is_disabled_before_its_cob_id_changes() {
    // the node ships with RPDO1 valid on 0x305 and TPDO1 valid on its predefined 0x185
    let mut set = set_without_tpdo2();
    let mut nodes = [TestNode::new(5, 0x1234)];
    nodes[0].od.set(0x1400, 1, Value::U32(0x305)).unwrap();
    nodes[0].od.set(0x1800, 1, Value::U32(0x4000_0185)).unwrap();
    let boot = nodes[0].boot_up();
    let (_, sent) = run_boot(&mut set, &mut nodes, &[boot]);
    assert_eq!(*set.node(node(5)).unwrap().state(), NodeState::Configured);
    let cob_writes: Vec<(u16, u32)> = sent
        .iter()
        .filter_map(|f| match SdoRequest::decode(f).ok()?.1 {
            SdoRequest::Download {
                index,
                subindex: 1,
                data,
            } if index == 0x1400 || index == 0x1800 => Some((index, data.to_u32())),
            _ => None,
        })
        .collect();
    assert_eq!(
        cob_writes,
        vec![
            (0x1400, 0x8000_0305), // the current one disabled
            (0x1400, 0x8000_0205), // the new one, still disabled
            (0x1400, 0x0000_0205), // enabled after the mapping
            (0x1800, 0xC000_0185), // bit 30 as the node had it
            (0x1800, 0x8000_0185),
            (0x1800, 0x0000_0185),
        ]
    );
    assert_eq!(nodes[0].od.get(0x1400, 1), Some(Value::U32(0x205)));
    // without the disabling step this node refuses the change: the rule is enforced
    let mut n = TestNode::new(5, 0x1234);
    n.od.set(0x1400, 1, Value::U32(0x305)).unwrap();
    let f: CanFrame = SdoRequest::Download {
        index: 0x1400,
        subindex: 1,
        data: ratebench_canopen::sdo::ExpeditedData::new(&0x8000_0205u32.to_le_bytes()).unwrap(),
    }
    .encode(node(5))
    .unwrap();
    let r = SdoResponse::decode(&n.handle(&f).unwrap()).unwrap().1;
    assert!(matches!(
        r,
        SdoResponse::Abort {
            code: AbortCode::ValueRangeExceeded,
            ..
        }
    ));
}

#[test]
fn a_booted_node_is_ready_only_while_its_heartbeat_says_operational() {
    let mut set = BootSet::new(&[drive_setup()], &master(), opts(), ms(0)).unwrap();
    let mut nodes = [drive_node()];
    let boot = nodes[0].boot_up();
    let _ = run_boot(&mut set, &mut nodes, &[boot]);
    assert!(set.all_ready());
    let hb = |s: NmtState| frame(0x705, &[s.code()]);
    let t = ms(10_000);
    // The node drops back to pre-operational by itself (no boot-up message): it keeps its
    // configuration (no new boot-up, no frame sent), but it is not ready.
    assert!(set.on_frame(&hb(NmtState::PreOperational), t).is_empty());
    let b = set.node(node(5)).unwrap();
    assert_eq!(*b.state(), NodeState::Configured);
    assert_eq!(b.nmt_state(), Some(NmtState::PreOperational));
    assert!(!b.is_ready());
    assert!(!set.all_ready());
    assert!(set.poll::<CanFrame>(t + ms(600)).is_empty());
    // Stopped: not ready either; operational again: ready.
    set.on_frame(&hb(NmtState::Stopped), t + ms(700));
    assert!(!set.all_ready());
    set.on_frame(&hb(NmtState::Operational), t + ms(800));
    assert!(set.node(node(5)).unwrap().is_ready());
    assert!(set.all_ready());
}
