//! The plan of a boot-up: the identity reads, the writes a setup asks for and the read-back
//! checks of their final values.

use super::{Identity, NodeSetup, PdoSetup};
use crate::NodeId;
use crate::nmt::NmtCommand;

/// A value to compare: the number, its width in bytes, the bits that count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Expect {
    pub(super) value: u64,
    pub(super) width: usize,
    pub(super) mask: u64,
}

impl Expect {
    pub(super) fn of(value: u64, width: usize) -> Self {
        Self {
            value,
            width,
            mask: u64::MAX,
        }
    }

    pub(super) fn bytes(&self) -> Vec<u8> {
        self.value.to_le_bytes()[..self.width].to_vec()
    }

    /// The number in the first `width` bytes of `b`; `None` if `b` is shorter.
    pub(super) fn read(&self, b: &[u8]) -> Option<u64> {
        let b = b.get(..self.width)?;
        let mut x = [0; 8];
        x[..self.width].copy_from_slice(b);
        Some(u64::from_le_bytes(x))
    }

    pub(super) fn matches(&self, actual: u64) -> bool {
        actual & self.mask == self.value & self.mask
    }
}

/// One step of a boot-up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) enum Op {
    /// Read an identity value and compare it (device type is read even if not checked).
    Identity {
        index: u16,
        subindex: u8,
        what: &'static str,
        expected: Option<u32>,
    },
    /// Write a value; `optional`: skip if the node does not have the object.
    Write {
        index: u16,
        subindex: u8,
        what: String,
        value: Expect,
        optional: bool,
    },
    /// Read a value back (or verify it) and compare; `optional` as for `Write`.
    Check {
        index: u16,
        subindex: u8,
        what: String,
        value: Expect,
        optional: bool,
    },
    /// Read a PDO's COB-ID (sub 1) and, if the PDO is valid, write it back with bit 31 set.
    DisablePdo { index: u16, what: String },
    /// Send an NMT command to the node.
    Nmt(NmtCommand),
}

/// Appends a write step.
fn push_write(
    ops: &mut Vec<Op>,
    index: u16,
    subindex: u8,
    what: String,
    value: Expect,
    optional: bool,
) {
    ops.push(Op::Write {
        index,
        subindex,
        what,
        value,
        optional,
    })
}

/// The write steps a setup asks for, in order.
pub(super) fn writes(s: &NodeSetup, master: NodeId) -> Vec<Op> {
    let mut ops = Vec::new();
    if let Some(t) = s.heartbeat_producer_ms {
        push_write(
            &mut ops,
            0x1017,
            0,
            "producer heartbeat time".into(),
            Expect::of(t.into(), 2),
            false,
        );
    }
    if let Some(t) = s.heartbeat_consumer_ms {
        let v = u32::from(master.get()) << 16 | u32::from(t);
        push_write(
            &mut ops,
            0x1016,
            1,
            format!("consumer heartbeat of node {master}"),
            Expect::of(v.into(), 4),
            false,
        );
    }
    if let Some(c) = s.sync_cob_id {
        push_write(
            &mut ops,
            0x1005,
            0,
            "COB-ID SYNC".into(),
            Expect::of(c.into(), 4),
            true,
        );
    }
    if let Some(p) = s.sync_period_us {
        push_write(
            &mut ops,
            0x1006,
            0,
            "communication cycle period".into(),
            Expect::of(p.into(), 4),
            true,
        );
    }
    let node = u16::from(s.node_id.get());
    for (rx, list) in [(true, &s.rpdo), (false, &s.tpdo)] {
        for p in list {
            pdo_writes(&mut ops, p, rx, node);
        }
    }
    if let Some(a) = s.abort_connection {
        push_write(
            &mut ops,
            0x6007,
            0,
            "abort connection option code".into(),
            Expect::of(u64::from(a.code() as u16), 2),
            false,
        );
    }
    if let Some(m) = s.mode {
        push_write(
            &mut ops,
            0x6060,
            0,
            "modes of operation".into(),
            Expect::of(u64::from(m as u8), 1),
            false,
        );
    }
    ops
}

/// The write steps of one PDO (`rx`: an RPDO) of node `node`: disable it, set its
/// communication parameters and mapping by CiA 301's procedure, enable it if asked.
fn pdo_writes(ops: &mut Vec<Op>, p: &PdoSetup, rx: bool, node: u16) {
    let k = u16::from(p.number - 1);
    let (name, comm, map, base) = if rx {
        ("RPDO", 0x1400 + k, 0x1600 + k, 0x200)
    } else {
        ("TPDO", 0x1800 + k, 0x1A00 + k, 0x180)
    };
    let name = format!("{name}{}", p.number);
    let cob = u32::from(p.cob_id.unwrap_or(base + 0x100 * k + node));
    // bit 30 (RTR not allowed) is the node's to fix; it is not compared
    let cob_expect = |valid: bool| Expect {
        value: (cob | if valid { 0 } else { 0x8000_0000 }).into(),
        width: 4,
        mask: !0x4000_0000,
    };
    // CiA 301: the COB-ID may not change while the PDO exists; disable the current one
    ops.push(Op::DisablePdo {
        index: comm,
        what: format!("{name} COB-ID"),
    });
    push_write(
        ops,
        comm,
        1,
        format!("{name} COB-ID, disabled"),
        cob_expect(false),
        false,
    );
    push_write(
        ops,
        comm,
        2,
        format!("{name} transmission type"),
        Expect::of(p.transmission_type.code().into(), 1),
        false,
    );
    if let Some(t) = p.inhibit_time_100us {
        push_write(
            ops,
            comm,
            3,
            format!("{name} inhibit time"),
            Expect::of(t.into(), 2),
            false,
        );
    }
    if let Some(t) = p.event_timer_ms {
        push_write(
            ops,
            comm,
            5,
            format!("{name} event timer"),
            Expect::of(t.into(), 2),
            false,
        );
    }
    if let Some(m) = &p.mapping {
        push_write(
            ops,
            map,
            0,
            format!("{name} mapping count, 0"),
            Expect::of(0, 1),
            false,
        );
        for (j, e) in m.entries().iter().enumerate() {
            // at most 64 one-bit entries, so the subindex fits
            let sub = (j + 1) as u8;
            push_write(
                ops,
                map,
                sub,
                format!("{name} mapping entry {sub}"),
                Expect::of(e.to_raw().into(), 4),
                false,
            );
        }
        push_write(
            ops,
            map,
            0,
            format!("{name} mapping count"),
            Expect::of(m.entries().len() as u64, 1),
            false,
        );
    }
    if p.enabled {
        push_write(
            ops,
            comm,
            1,
            format!("{name} COB-ID, enabled"),
            cob_expect(true),
            false,
        );
    }
}

/// The checks of the final values of `writes`: one per object, the last value written.
pub(super) fn checks(writes: &[Op]) -> Vec<Op> {
    let mut out: Vec<Op> = Vec::new();
    for op in writes {
        let Op::Write {
            index,
            subindex,
            what,
            value,
            optional,
        } = op
        else {
            continue;
        };
        let check = Op::Check {
            index: *index,
            subindex: *subindex,
            what: what
                .trim_end_matches(", disabled")
                .trim_end_matches(", 0")
                .to_string(),
            value: *value,
            optional: *optional,
        };
        if let Some(pos) = out.iter().position(
            |o| matches!(o, Op::Check { index: i, subindex: s, .. } if (i, s) == (index, subindex)),
        ) {
            out[pos] = check;
        } else {
            out.push(check);
        }
    }
    out
}

pub(super) fn identity_ops(id: &Identity) -> Vec<Op> {
    let mut ops = vec![Op::Identity {
        index: 0x1000,
        subindex: 0,
        what: "device type",
        expected: id.device_type,
    }];
    for (sub, what, v) in [
        (1, "vendor-ID", id.vendor_id),
        (2, "product code", id.product_code),
        (3, "revision number", id.revision),
        (4, "serial number", id.serial_number),
    ] {
        if v.is_some() {
            ops.push(Op::Identity {
                index: 0x1018,
                subindex: sub,
                what,
                expected: v,
            });
        }
    }
    ops
}
