//! Strategies and helpers shared by the slcan tests.
#![allow(dead_code)]

use embedded_can::{ExtendedId, Frame, Id, StandardId};
use proptest::prelude::*;
use ratebench_slcan::{Bitrate, BusErrorKind, BusState, Command, Message, StatusFlags, Timestamp};
use socketcan::CanFrame;

pub fn std_id(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).expect("test id is 11-bit"))
}

pub fn ext_id(raw: u32) -> Id {
    Id::Extended(ExtendedId::new(raw).expect("test id is 29-bit"))
}

pub fn data_frame(id: Id, data: &[u8]) -> CanFrame {
    <CanFrame as Frame>::new(id, data).expect("classical data frame")
}

pub fn remote_frame(id: Id, dlc: usize) -> CanFrame {
    <CanFrame as Frame>::new_remote(id, dlc).expect("classical remote frame")
}

pub fn arb_id() -> impl Strategy<Value = Id> {
    prop_oneof![
        (0u16..=0x7FF).prop_map(std_id),
        (0u32..=0x1FFF_FFFF).prop_map(ext_id),
    ]
}

pub fn arb_frame() -> impl Strategy<Value = CanFrame> {
    prop_oneof![
        (arb_id(), proptest::collection::vec(any::<u8>(), 0..=8))
            .prop_map(|(id, d)| data_frame(id, &d)),
        (arb_id(), 0usize..=8).prop_map(|(id, dlc)| remote_frame(id, dlc)),
    ]
}

pub fn arb_text() -> impl Strategy<Value = String> {
    "[0-9A-Za-z]{1,16}"
}

pub fn arb_message() -> impl Strategy<Value = Message<CanFrame>> {
    let bus_error = prop_oneof![
        Just(BusErrorKind::Ack),
        Just(BusErrorKind::Bit0),
        Just(BusErrorKind::Bit1),
        Just(BusErrorKind::Crc),
        Just(BusErrorKind::Form),
        Just(BusErrorKind::RxOverrun),
        Just(BusErrorKind::TxOverrun),
        Just(BusErrorKind::Stuff),
    ];
    let state = prop_oneof![
        Just(BusState::ErrorActive),
        Just(BusState::ErrorWarning),
        Just(BusState::ErrorPassive),
        Just(BusState::BusOff),
    ];
    prop_oneof![
        Just(Message::Ack),
        Just(Message::Nack),
        any::<bool>().prop_map(|extended| Message::TransmitAck { extended }),
        (arb_frame(), proptest::option::of(0u16..60_000)).prop_map(|(frame, ts)| {
            Message::Frame {
                frame,
                timestamp: ts.map(|t| Timestamp::new(t).expect("below 60000")),
            }
        }),
        arb_text().prop_map(Message::Version),
        arb_text().prop_map(Message::Serial),
        any::<u8>().prop_map(|f| Message::Status(StatusFlags(f))),
        (state, 0u16..=999, 0u16..=999).prop_map(|(state, rx_errors, tx_errors)| {
            Message::State {
                state,
                rx_errors,
                tx_errors,
            }
        }),
        proptest::collection::vec(bus_error, 1..=8).prop_map(Message::BusErrors),
    ]
}

pub fn arb_command() -> impl Strategy<Value = Command<CanFrame>> {
    prop_oneof![
        Just(Command::Empty),
        Just(Command::Open),
        Just(Command::ListenOnly),
        Just(Command::Close),
        (0u8..=8).prop_map(|c| Command::SetBitrate(Bitrate::from_code(c).expect("0..=8"))),
        (any::<u8>(), any::<u8>()).prop_map(|(btr0, btr1)| Command::SetBtr { btr0, btr1 }),
        any::<bool>().prop_map(Command::Timestamps),
        Just(Command::ReadVersion),
        Just(Command::ReadSerial),
        Just(Command::ReadStatus),
        arb_frame().prop_map(Command::Transmit),
    ]
}

/// Encodes every message into one stream.
pub fn encode_messages(msgs: &[Message<CanFrame>]) -> Vec<u8> {
    let mut out = Vec::new();
    for m in msgs {
        m.encode(&mut out).expect("encodable message");
    }
    out
}
