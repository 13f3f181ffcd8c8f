//! Helpers shared by the integration tests.
// Each test binary uses its own subset of these.
#![allow(dead_code)]

use embedded_can::{Frame, StandardId};
use proptest::prelude::ProptestConfig;
use ratebench_canopen::NodeId;
use socketcan::CanFrame;

/// A standard data frame.
pub fn frame(id: u16, data: &[u8]) -> CanFrame {
    CanFrame::new(StandardId::new(id).expect("test id"), data).expect("test frame")
}

/// A node-ID the test knows to be valid.
pub fn node(n: u8) -> NodeId {
    NodeId::new(n).expect("test node")
}

/// A deterministic proptest configuration with a fixed seed.
pub fn proptest_config(seed: u64) -> ProptestConfig {
    ProptestConfig {
        rng_seed: proptest::test_runner::RngSeed::Fixed(seed),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}
