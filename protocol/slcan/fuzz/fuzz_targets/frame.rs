//! A minimal `embedded_can::Frame` for fuzzing, so the fuzz build needs no socketcan.

use embedded_can::Id;

/// A classical CAN frame: id, remote flag, DLC, data.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TestFrame {
    id: Id,
    remote: bool,
    dlc: usize,
    data: Vec<u8>,
}

impl embedded_can::Frame for TestFrame {
    fn new(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        (data.len() <= 8).then(|| TestFrame {
            id: id.into(),
            remote: false,
            dlc: data.len(),
            data: data.to_vec(),
        })
    }

    fn new_remote(id: impl Into<Id>, dlc: usize) -> Option<Self> {
        (dlc <= 8).then(|| TestFrame {
            id: id.into(),
            remote: true,
            dlc,
            data: Vec::new(),
        })
    }

    fn is_extended(&self) -> bool {
        matches!(self.id, Id::Extended(_))
    }

    fn is_remote_frame(&self) -> bool {
        self.remote
    }

    fn id(&self) -> Id {
        self.id
    }

    fn dlc(&self) -> usize {
        self.dlc
    }

    fn data(&self) -> &[u8] {
        &self.data
    }
}
