//! EDS files (CiA 306) of the virtual CANopen nodes, written from each node's own object
//! dictionary as it boots, so an EDS cannot list an object the node does not have, or miss
//! one it has. `devices/eds/*.eds` are these files for `devices/virtual-bench.toml`; a test
//! regenerates them and fails on any difference (`RATEBENCH_WRITE_EDS=1` rewrites them).
//!
//! COB-IDs and other node-ID-dependent defaults are written as `$NODEID+…`, so one file serves
//! a node on any ID. Live values (position, statusword, readings) have the power-on value as
//! their default.

use std::fmt::Write as _;
use std::sync::{Arc, Mutex};

use ratebench_canopen::NodeId;
use ratebench_canopen::pdo::Mappable;
use ratebench_canopen::sdo::{Access, ObjectDictionary, Value};
use ratebench_link::MemoryBus;
use tokio::sync::watch;

use crate::DeviceError;
use crate::config::{Identity, VirtualBenchConfig};
use crate::drive::{DriveCore, DriveRole};
use crate::faults::{Caps, FaultHandle, FaultSettings};
use crate::node::{AccelRole, EncoderRole, Node, Role};

/// One virtual node as it boots: its dictionary and what its PDOs may map.
#[derive(Debug, Clone)]
pub struct NodeDescription {
    /// `encoder`, `accelerometer` or `drive`.
    pub device: &'static str,
    /// Its node-ID.
    pub node: NodeId,
    /// The object dictionary after power-on.
    pub dictionary: ObjectDictionary,
    /// The objects a PDO may map.
    pub mappable: Vec<Mappable>,
    /// Its identity.
    pub identity: Identity,
}

/// The CANopen nodes of a profile as they boot (no bus, no task: each node is built and booted
/// once).
pub fn describe(config: &VirtualBenchConfig) -> Result<Vec<NodeDescription>, DeviceError> {
    config.validate()?;
    let Some(can) = &config.can else {
        return Ok(Vec::new());
    };
    let bus = MemoryBus::new("eds", 64);
    let (_state_tx, state_rx) = watch::channel(crate::runner::TrueState::default());
    // The sensors are not sampled here (no SYNC), but the roles are built with them.
    let sim = ratebench_sim::Simulator::new(&config.bench, &config.sim, config.seed)?;
    let sampler =
        || crate::node::NodeSampler::new(crate::truth::TruthHistory::default(), sim.sensors(0));
    let mut out = Vec::new();
    let mut add = |device: &'static str, node: NodeId, identity: Identity, role: Role| {
        let (tx, _rx) = bus.open();
        let faults = FaultHandle::new(
            device,
            FaultSettings::default(),
            Caps {
                garbage: false,
                device_fault: true,
            },
        );
        let mut n = Node::new(
            device,
            node,
            100,
            identity.clone(),
            role,
            faults,
            0,
            0,
            tx,
            state_rx.clone(),
        );
        n.power_on_boot();
        let (dictionary, mappable) = n.dictionary();
        out.push(NodeDescription {
            device,
            node,
            dictionary,
            mappable,
            identity,
        });
    };
    if let Some(e) = &can.encoder {
        let role =
            EncoderRole::new(e, sampler()).map_err(|err| DeviceError::protocol("encoder", err))?;
        add(
            "encoder",
            e.encoder.node,
            e.identity.resolve(0x0406, e.encoder.node, "encoder"),
            Role::Encoder(role),
        );
    }
    if let Some(a) = &can.accelerometer {
        add(
            "accelerometer",
            a.layout.node(),
            a.identity.resolve(0x0404, a.layout.node(), "accelerometer"),
            Role::Accel(AccelRole::new(a, sampler())),
        );
    }
    if let Some(d) = &can.drive {
        let core = Arc::new(Mutex::new(DriveCore::new(d.clone())));
        let role = DriveRole::new(core);
        role.pdo_set(d.node)?;
        add(
            "drive",
            d.node,
            d.identity.resolve(0x0402, d.node, "drive"),
            Role::Drive(Box::new(role)),
        );
    }
    Ok(out)
}

/// The CiA 306 data type code and the EDS type of an object (REAL32 objects hold their bits
/// as UNSIGNED32 in the dictionary).
fn data_type(index: u16, sub: u8, v: &Value, device: &str) -> u16 {
    if device == "accelerometer" && index == crate::node::ACCEL_SCALING && sub > 0 {
        return 0x0008;
    }
    if device == "accelerometer"
        && index == crate::node::ACCEL_READINGS
        && sub > 0
        && matches!(v, Value::U32(_))
    {
        return 0x0008;
    }
    match v {
        Value::U8(_) => 0x0005,
        Value::U16(_) => 0x0006,
        Value::U32(_) => 0x0007,
        Value::I8(_) => 0x0002,
        Value::I16(_) => 0x0003,
        Value::I32(_) => 0x0004,
        Value::VisibleString(_) => 0x0009,
        Value::OctetString(_) => 0x000A,
        Value::Domain(_) => 0x000F,
    }
}

fn access(a: Access) -> &'static str {
    match a {
        Access::ReadOnly => "ro",
        Access::WriteOnly => "wo",
        Access::ReadWrite => "rw",
        Access::Const => "const",
    }
}

/// The EDS default of a value; node-ID-dependent COB-IDs as `$NODEID+…`.
fn default_value(index: u16, sub: u8, v: &Value, node: NodeId) -> String {
    let n = u32::from(node.get());
    let cob = matches!((index, sub), (0x1014, 0))
        || (matches!(index, 0x1400..=0x1403 | 0x1800..=0x1803) && sub == 1);
    match v {
        Value::U32(x) if cob && x & 0x7F == n && (x & 0x7FF) > 0x7F => {
            format!("$NODEID+{:#X}", x - n)
        }
        Value::U32(x) => format!("{x:#X}"),
        Value::U16(x) => format!("{x:#X}"),
        Value::U8(x) => format!("{x:#X}"),
        Value::I8(x) => x.to_string(),
        Value::I16(x) => x.to_string(),
        Value::I32(x) => x.to_string(),
        Value::VisibleString(s) => s.clone(),
        Value::OctetString(b) | Value::Domain(b) => {
            b.iter().map(|x| format!("{x:02X}")).collect::<String>()
        }
    }
}

/// The name of an object (sub 0 of a VAR, or the array/record) and of its sub-indices.
fn names(index: u16, device: &str) -> (&'static str, &'static [&'static str]) {
    const COMM_RX: &[&str] = &[
        "Highest sub-index supported",
        "COB-ID used by RPDO",
        "Transmission type",
        "Inhibit time",
        "Reserved",
        "Event timer",
    ];
    const COMM_TX: &[&str] = &[
        "Highest sub-index supported",
        "COB-ID used by TPDO",
        "Transmission type",
        "Inhibit time",
        "Reserved",
        "Event timer",
        "SYNC start value",
    ];
    const MAP: &[&str] = &[
        "Number of mapped objects",
        "Mapped object 1",
        "Mapped object 2",
        "Mapped object 3",
        "Mapped object 4",
        "Mapped object 5",
        "Mapped object 6",
        "Mapped object 7",
        "Mapped object 8",
    ];
    match (index, device) {
        (0x1000, _) => ("Device type", &[]),
        (0x1001, _) => ("Error register", &[]),
        (0x1005, _) => ("COB-ID SYNC message", &[]),
        (0x1006, _) => ("Communication cycle period", &[]),
        (0x1019, _) => ("Synchronous counter overflow value", &[]),
        (0x1008, _) => ("Manufacturer device name", &[]),
        (0x1009, _) => ("Manufacturer hardware version", &[]),
        (0x100A, _) => ("Manufacturer software version", &[]),
        (0x1014, _) => ("COB-ID EMCY", &[]),
        (0x1016, _) => (
            "Consumer heartbeat time",
            &[
                "Highest sub-index supported",
                "Consumer heartbeat time 1",
                "Consumer heartbeat time 2",
                "Consumer heartbeat time 3",
                "Consumer heartbeat time 4",
            ],
        ),
        (0x1017, _) => ("Producer heartbeat time", &[]),
        (0x1018, _) => (
            "Identity object",
            &[
                "Highest sub-index supported",
                "Vendor-ID",
                "Product code",
                "Revision number",
                "Serial number",
            ],
        ),
        (0x1400..=0x1403, _) => ("RPDO communication parameter", COMM_RX),
        (0x1600..=0x1603, _) => ("RPDO mapping parameter", MAP),
        (0x1800..=0x1803, _) => ("TPDO communication parameter", COMM_TX),
        (0x1A00..=0x1A03, _) => ("TPDO mapping parameter", MAP),
        (0x2000, _) => (
            "Acceleration readings (raw)",
            &["Highest sub-index supported", "Tangential", "Centripetal"],
        ),
        (0x2001, _) => (
            "Acceleration scaling (g = raw * scale + offset)",
            &[
                "Highest sub-index supported",
                "Tangential scale",
                "Tangential offset",
                "Centripetal scale",
                "Centripetal offset",
            ],
        ),
        (0x6000, "encoder") => ("Operating parameters", &[]),
        (0x6001, "encoder") => ("Measuring units per revolution", &[]),
        (0x6002, "encoder") => ("Total measuring range in measuring units", &[]),
        (0x6003, "encoder") => ("Preset value", &[]),
        (0x6004, "encoder") => ("Position value", &[]),
        (0x6030, "encoder") => (
            "Speed value",
            &["Highest sub-index supported", "Speed value channel 1"],
        ),
        (0x6200, "encoder") => ("Cyclic timer", &[]),
        (0x6500, "encoder") => ("Operating status", &[]),
        (0x6501, "encoder") => ("Single-turn resolution", &[]),
        (0x6502, "encoder") => ("Number of distinguishable revolutions", &[]),
        (0x6503, "encoder") => ("Alarms", &[]),
        (0x6504, "encoder") => ("Supported alarms", &[]),
        (0x6505, "encoder") => ("Warnings", &[]),
        (0x6506, "encoder") => ("Supported warnings", &[]),
        (0x6507, "encoder") => ("Profile and software version", &[]),
        (0x6508, "encoder") => ("Operating time", &[]),
        (0x6509, "encoder") => ("Offset value", &[]),
        (0x603F, _) => ("Error code", &[]),
        (0x6007, _) => ("Abort connection option code", &[]),
        (0x6040, _) => ("Controlword", &[]),
        (0x6041, _) => ("Statusword", &[]),
        (0x605A, _) => ("Quick stop option code", &[]),
        (0x6060, _) => ("Modes of operation", &[]),
        (0x6061, _) => ("Modes of operation display", &[]),
        (0x6064, _) => ("Position actual value", &[]),
        (0x606C, _) => ("Velocity actual value", &[]),
        (0x6071, _) => ("Target torque", &[]),
        (0x6076, _) => ("Motor rated torque", &[]),
        (0x6077, _) => ("Torque actual value", &[]),
        (0x60FF, _) => ("Target velocity", &[]),
        (0x6502, _) => ("Supported drive modes", &[]),
        _ => ("Object", &[]),
    }
}

/// One sub-index: its number, value and access.
type Sub<'a> = (u8, &'a Value, Access);

/// The EDS of a node.
pub fn eds(d: &NodeDescription) -> String {
    let mut objects: Vec<(u16, Vec<Sub<'_>>)> = Vec::new();
    for (i, s, v, a) in d.dictionary.objects() {
        match objects.last_mut() {
            Some((last, subs)) if *last == i => subs.push((s, v, a)),
            _ => objects.push((i, vec![(s, v, a)])),
        }
    }
    let mut out = String::new();
    write_info(&mut out, d);
    write_object_lists(&mut out, &objects);
    write_objects(&mut out, d, &objects);
    out
}

/// The file-level sections: [FileInfo], [DeviceInfo], [DummyUsage] and [Comments].
fn write_info(w: &mut String, d: &NodeDescription) {
    let id = &d.identity;
    let (product, profile) = match d.device {
        "encoder" => ("ratebench virtual encoder (CiA 406)", "CiA 406"),
        "accelerometer" => (
            "ratebench virtual accelerometer (device type 0, manufacturer objects 0x2000/0x2001)",
            "none",
        ),
        _ => ("ratebench virtual drive (CiA 402)", "CiA 402"),
    };
    let _ = writeln!(
        w,
        "; Generated by ratebench-devices from the node's object dictionary."
    );
    let _ = writeln!(
        w,
        "; Do not edit: RATEBENCH_WRITE_EDS=1 cargo test -p ratebench-devices --test eds"
    );
    let _ = writeln!(w, "\n[FileInfo]");
    let _ = writeln!(w, "FileName={}.eds", d.device);
    let _ = writeln!(w, "FileVersion=1\nFileRevision=0\nEDSVersion=4.0");
    let _ = writeln!(w, "Description={product}");
    let _ = writeln!(w, "CreatedBy=ratebench-devices");
    let _ = writeln!(w, "\n[DeviceInfo]");
    let _ = writeln!(w, "VendorName=ratebench (virtual device)");
    let _ = writeln!(w, "VendorNumber={:#010X}", id.vendor_id);
    let _ = writeln!(w, "ProductName={}", id.device_name);
    let _ = writeln!(w, "ProductNumber={:#010X}", id.product_code);
    let _ = writeln!(w, "RevisionNumber={:#010X}", id.revision);
    for b in [10, 20, 50, 125, 250, 500, 800, 1000] {
        let _ = writeln!(w, "BaudRate_{b}=1");
    }
    let _ = writeln!(
        w,
        "SimpleBootUpMaster=0\nSimpleBootUpSlave=1\nGranularity=8"
    );
    let _ = writeln!(w, "DynamicChannelsSupported=0\nGroupMessaging=0");
    let _ = writeln!(w, "NrOfRXPDO=4\nNrOfTXPDO=4\nLSS_Supported=0");
    let _ = writeln!(w, "\n[DummyUsage]");
    for t in 1..=7 {
        let used = d.mappable.iter().any(|m| m.index == t);
        let _ = writeln!(w, "Dummy{t:04X}={}", u8::from(used));
    }
    let _ = writeln!(w, "\n[Comments]");
    let comments = [
        format!("Device profile: {profile}. Node-ID of the default bench: {}.", d.node),
        "Block SDO transfer is not offered (refused with abort 0x05040001).".to_string(),
        "PDO mapping: disable the PDO (COB-ID bit 31), set sub 0 to 0, write the entries, set sub 0, enable.".to_string(),
    ];
    let _ = writeln!(w, "Lines={}", comments.len());
    for (i, c) in comments.iter().enumerate() {
        let _ = writeln!(w, "Line{}={c}", i + 1);
    }
}

/// The lists of the objects: [MandatoryObjects], [OptionalObjects], [ManufacturerObjects].
fn write_object_lists(w: &mut String, objects: &[(u16, Vec<Sub<'_>>)]) {
    let mandatory: Vec<u16> = [0x1000u16, 0x1001, 0x1018]
        .into_iter()
        .filter(|i| objects.iter().any(|(o, _)| o == i))
        .collect();
    let optional: Vec<u16> = objects
        .iter()
        .map(|(i, _)| *i)
        .filter(|i| (0x1000..0x2000).contains(i) && !mandatory.contains(i) || *i >= 0x6000)
        .collect();
    let manufacturer: Vec<u16> = objects
        .iter()
        .map(|(i, _)| *i)
        .filter(|i| (0x2000..0x6000).contains(i))
        .collect();
    for (section, list) in [
        ("MandatoryObjects", &mandatory),
        ("OptionalObjects", &optional),
        ("ManufacturerObjects", &manufacturer),
    ] {
        let _ = writeln!(w, "\n[{section}]");
        let _ = writeln!(w, "SupportedObjects={}", list.len());
        for (k, i) in list.iter().enumerate() {
            let _ = writeln!(w, "{}={i:#06X}", k + 1);
        }
    }
}

/// One section per object, and one per subindex of an array or a record.
fn write_objects(w: &mut String, d: &NodeDescription, objects: &[(u16, Vec<Sub<'_>>)]) {
    let mappable = |i: u16, s: u8| d.mappable.iter().any(|m| m.index == i && m.subindex == s);
    for (index, subs) in objects {
        let (name, sub_names) = names(*index, d.device);
        let single = subs.len() == 1 && subs[0].0 == 0 && sub_names.is_empty();
        let _ = writeln!(w, "\n[{index:04X}]");
        let _ = writeln!(w, "ParameterName={name}");
        if single {
            let (s, v, a) = subs[0];
            let _ = writeln!(w, "ObjectType=0x7");
            let _ = writeln!(w, "DataType={:#06X}", data_type(*index, s, v, d.device));
            let _ = writeln!(w, "AccessType={}", access(a));
            let _ = writeln!(w, "DefaultValue={}", default_value(*index, s, v, d.node));
            let _ = writeln!(w, "PDOMapping={}", u8::from(mappable(*index, s)));
            continue;
        }
        // Arrays hold one type after sub 0; the rest (identity, PDO parameters) are records.
        let first = subs.iter().find(|(s, _, _)| *s > 0);
        let array = subs.iter().filter(|(s, _, _)| *s > 0).all(|(s, v, _)| {
            first.is_some_and(|(fs, fv, _)| {
                data_type(*index, *s, v, d.device) == data_type(*index, *fs, fv, d.device)
            })
        }) && !matches!(*index, 0x1018 | 0x1400..=0x1BFF);
        let _ = writeln!(w, "ObjectType={}", if array { "0x8" } else { "0x9" });
        let _ = writeln!(w, "SubNumber={}", subs.len());
        for (s, v, a) in subs {
            let sub_name = sub_names.get(usize::from(*s)).copied().unwrap_or("Entry");
            let _ = writeln!(w, "\n[{index:04X}sub{s:X}]");
            let _ = writeln!(w, "ParameterName={sub_name}");
            let _ = writeln!(w, "ObjectType=0x7");
            let _ = writeln!(w, "DataType={:#06X}", data_type(*index, *s, v, d.device));
            let _ = writeln!(w, "AccessType={}", access(*a));
            let _ = writeln!(w, "DefaultValue={}", default_value(*index, *s, v, d.node));
            let _ = writeln!(w, "PDOMapping={}", u8::from(mappable(*index, *s)));
        }
    }
}
