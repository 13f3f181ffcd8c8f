//! The virtual CAN DUT's EDS (CiA 306), from its link: what a DUT vendor's EDS tells a lab,
//! for the tools that decode its TPDO.

use ratebench_canopen::accel::{ByteOrder, FieldType};
use ratebench_core::ConfigError;

use super::can::{CanDutLink, HEARTBEAT_PERIOD};

/// A dummy UNSIGNED8 mapping entry (object 0x0005, 8 bits), over a byte not the output's.
const DUMMY: u32 = 0x0005_0008;

/// The EDS's file and device information, dummy usage and mandatory object list.
const HEADER: &[&str] = &[
    "[FileInfo]",
    "FileName=virtual_can_dut.eds",
    "FileVersion=1",
    "FileRevision=0",
    "EDSVersion=4.0",
    "Description=ratebench virtual CAN DUT: its output in one TPDO per SYNC",
    "CreatedBy=ratebench-devices",
    "",
    "[DeviceInfo]",
    "VendorName=ratebench",
    "ProductName=virtual CAN DUT",
    "BaudRate_500=1",
    "SimpleBootUpSlave=1",
    "Granularity=8",
    "NrOfRXPDO=0",
    "NrOfTXPDO=1",
    "",
    "[DummyUsage]",
    "Dummy0001=0",
    "Dummy0002=0",
    "Dummy0003=0",
    "Dummy0004=0",
    "Dummy0005=1",
    "Dummy0006=0",
    "Dummy0007=0",
    "",
    "[MandatoryObjects]",
    "SupportedObjects=2",
    "1=0x1000",
    "2=0x1001",
    "",
];

/// An EDS's text, CRLF line ends.
#[derive(Default)]
struct Eds(String);

impl Eds {
    fn line(&mut self, l: &str) {
        self.0.push_str(l);
        self.0.push_str("\r\n");
    }

    fn lines(&mut self, ls: &[&str]) {
        for l in ls {
            self.line(l);
        }
    }

    /// A VAR object (or sub-object) in section `sec`.
    fn var(&mut self, sec: &str, name: &str, data_type: u16, access: &str, default: &str) {
        self.line(&format!("[{sec}]"));
        self.line(&format!("ParameterName={name}"));
        self.line("ObjectType=0x7");
        self.line(&format!("DataType=0x{data_type:04X}"));
        self.line(&format!("AccessType={access}"));
        self.line(&format!("DefaultValue={default}"));
        self.line("PDOMapping=0");
        self.line("");
    }

    /// A RECORD/ARRAY object `index` with read-only sub-objects `subs` (name, type, default).
    fn record(&mut self, index: u16, name: &str, subs: &[(String, u16, String)]) {
        self.line(&format!("[{index:04X}]"));
        self.line(&format!("ParameterName={name}"));
        self.line("ObjectType=0x9");
        self.line(&format!("SubNumber={}", subs.len() + 1));
        self.line("");
        let n = subs.len().to_string();
        let sub0 = format!("{index:04X}sub0");
        self.var(&sub0, "Highest sub-index supported", 0x0005, "const", &n);
        for (i, (name, dt, def)) in subs.iter().enumerate() {
            self.var(&format!("{index:04X}sub{}", i + 1), name, *dt, "ro", def);
        }
    }
}

impl CanDutLink {
    /// The node's EDS (CiA 306): device type 0, error register, producer heartbeat
    /// (1000 ms, the node's period), the TPDO's communication parameters (its COB-ID, `$NODEID+…`
    /// when it is the predefined one of TPDO n, then in 0x1800 + n − 1; else in 0x1800;
    /// transmission type 1, every SYNC) and mapping (the output 0x2000, dummy entries
    /// 0x0005 over the other bytes up to `length`), the output 0x2000 (the field's raw type)
    /// and its scale and offset (0x2001:01/02, REAL32). What a DUT vendor's EDS tells a lab,
    /// for tools that decode the TPDO; the virtual node itself serves no SDO. A big-endian
    /// field has no CiA 301 mapping: refused, naming `rate.byte_order`.
    pub fn eds(&self) -> Result<String, ConfigError> {
        let (_, len) = self.check()?;
        let f = &self.layout;
        if f.byte_order == ByteOrder::Big {
            return Err(ConfigError::Invalid {
                file: "(virtual CAN DUT)".into(),
                key: "rate.byte_order".into(),
                value: "big".into(),
                allowed: "little: a CiA 301 PDO maps objects little-endian (an EDS cannot \
                          describe a big-endian field)"
                    .into(),
            });
        }
        let (data_type, bits) = match f.kind {
            FieldType::I16 => (0x0003, 16),
            FieldType::I32 => (0x0004, 32),
            FieldType::F32 => (0x0008, 32),
        };
        // The TPDO slot: n for the predefined COB-ID of TPDO n, else 1.
        let node = u16::from(self.node);
        let predefined = (1..=4u16).find(|n| self.cob_id == 0x180 + 0x100 * (n - 1) + node);
        let slot = predefined.unwrap_or(1) - 1;
        let cob = match predefined {
            Some(n) => format!("$NODEID+0x{:X}", 0x180 + 0x100 * (n - 1)),
            None => format!("0x{:X}", self.cob_id),
        };
        let mut mapping = vec![DUMMY; usize::from(f.byte_offset)];
        mapping.push(0x2000_0000 | bits);
        mapping.extend(std::iter::repeat_n(DUMMY, len - f.byte_end()));
        let (comm, map) = (0x1800 + slot, 0x1A00 + slot);
        let mut e = Eds::default();
        e.lines(HEADER);
        e.var("1000", "Device type", 0x0007, "ro", "0");
        e.var("1001", "Error register", 0x0005, "ro", "0");
        e.lines(&["[OptionalObjects]", "SupportedObjects=3", "1=0x1017"]);
        e.line(&format!("2=0x{comm:04X}"));
        e.line(&format!("3=0x{map:04X}"));
        e.line("");
        let hb = HEARTBEAT_PERIOD.as_millis().to_string();
        e.var("1017", "Producer heartbeat time", 0x0006, "ro", &hb);
        let comm_subs = [
            ("COB-ID".to_string(), 0x0007, cob),
            ("Transmission type".to_string(), 0x0005, "1".to_string()),
        ];
        e.record(
            comm,
            &format!("TPDO {} communication parameter", slot + 1),
            &comm_subs,
        );
        let entries: Vec<(String, u16, String)> = mapping
            .iter()
            .enumerate()
            .map(|(i, m)| {
                (
                    format!("Mapped object {}", i + 1),
                    0x0007,
                    format!("0x{m:08X}"),
                )
            })
            .collect();
        e.record(
            map,
            &format!("TPDO {} mapping parameter", slot + 1),
            &entries,
        );
        e.lines(&[
            "[ManufacturerObjects]",
            "SupportedObjects=2",
            "1=0x2000",
            "2=0x2001",
            "",
        ]);
        e.lines(&["[2000]", "ParameterName=DUT output", "ObjectType=0x7"]);
        e.line(&format!("DataType=0x{data_type:04X}"));
        e.lines(&["AccessType=ro", "DefaultValue=0", "PDOMapping=1", ""]);
        let scaling = [
            ("Scale".to_string(), 0x0008, format!("{:e}", f.scale as f32)),
            (
                "Offset".to_string(),
                0x0008,
                format!("{:e}", f.offset as f32),
            ),
        ];
        e.record(
            0x2001,
            "DUT output scaling: output = raw * scale + offset",
            &scaling,
        );
        Ok(e.0)
    }
}
