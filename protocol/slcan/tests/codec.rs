//! The `tokio_util::codec` adapters: a host and an adapter talking over an in-memory duplex
//! pipe, and a byte stream with bad lines and a cut-off end.

mod common;

use common::*;
use futures::{SinkExt, StreamExt};
use ratebench_slcan::codec::{AdapterCodec, HostCodec};
use ratebench_slcan::{Adapter, Bitrate, Command, Error, Message, Timestamp};
use socketcan::CanFrame;
use tokio_util::codec::{Framed, FramedRead};

#[tokio::test]
async fn host_and_adapter_codecs_talk_over_a_pipe() {
    let (host_io, adapter_io) = tokio::io::duplex(64);
    let mut host = Framed::new(host_io, HostCodec::<CanFrame>::new());
    let mut dev = Framed::new(adapter_io, AdapterCodec::<CanFrame>::new());

    let adapter_task = tokio::spawn(async move {
        let mut adapter = Adapter::new("1013", "RB01");
        let mut sent = Vec::new();
        while let Some(item) = dev.next().await {
            let cmd = item.expect("no IO error").expect("valid command");
            let r = adapter.handle(cmd);
            dev.send(r.reply).await.expect("reply");
            if let Some(f) = r.transmit {
                sent.push(f);
                // Echo it back as a received frame with a time stamp.
                let m = adapter.received(f, 61_000).expect("open");
                dev.send(m).await.expect("echo");
            }
        }
        sent
    });

    let frame = data_frame(std_id(0x321), &[1, 2, 3, 4]);
    let script = [
        (Command::SetBitrate(Bitrate::K250), vec![Message::Ack]),
        (Command::Timestamps(true), vec![Message::Ack]),
        (Command::Open, vec![Message::Ack]),
        (Command::Open, vec![Message::Nack]),
        (
            Command::Transmit(frame),
            vec![
                Message::TransmitAck { extended: false },
                Message::Frame {
                    frame,
                    timestamp: Timestamp::new(1_000),
                },
            ],
        ),
        (Command::Close, vec![Message::Ack]),
    ];
    for (cmd, replies) in script {
        host.send(cmd.clone()).await.expect("send");
        for want in replies {
            let got = host.next().await.expect("a reply").expect("no IO error");
            assert_eq!(got.expect("valid reply"), want, "after {cmd:?}");
        }
    }
    drop(host);
    assert_eq!(adapter_task.await.expect("adapter task"), vec![frame]);
}

#[tokio::test]
async fn host_codec_reports_bad_and_cut_off_lines_and_goes_on() {
    let bytes: &[u8] = b"t1230\rjunk\r\x07t4561AA\rt12";
    let items: Vec<_> = FramedRead::new(bytes, HostCodec::<CanFrame>::new())
        .map(|r| r.expect("no IO error"))
        .collect()
        .await;
    assert_eq!(items.len(), 5, "{items:?}");
    assert!(items[0].is_ok());
    assert!(matches!(
        items[1],
        Err(Error::UnknownLine { offset: 6, .. })
    ));
    assert!(matches!(items[2], Ok(Message::Nack)));
    assert!(items[3].is_ok());
    assert!(matches!(
        items[4],
        Err(Error::Truncated {
            by: "end of stream",
            ..
        })
    ));
}

mod round_trip {
    use super::common::*;
    use bytes::BytesMut;
    use proptest::prelude::*;
    use ratebench_slcan::codec::{AdapterCodec, HostCodec};
    use socketcan::CanFrame;
    use tokio_util::codec::{Decoder, Encoder};

    proptest! {
        /// Host encoder -> adapter decoder, and adapter encoder -> host decoder, over one
        /// buffer fed in two pieces.
        #[test]
        fn codecs_round_trip(
            cmds in proptest::collection::vec(arb_command(), 0..10),
            msgs in proptest::collection::vec(arb_message(), 0..10),
            cut in any::<prop::sample::Index>(),
        ) {
            let mut host = HostCodec::<CanFrame>::new();
            let mut dev = AdapterCodec::<CanFrame>::new();

            let mut wire = BytesMut::new();
            for c in &cmds {
                host.encode(c.clone(), &mut wire).expect("encodable");
            }
            let mut rest = wire.split_off(cut.index(wire.len() + 1));
            let mut got = Vec::new();
            while let Some(item) = dev.decode(&mut wire).expect("no IO error") {
                got.push(item.expect("valid"));
            }
            while let Some(item) = dev.decode_eof(&mut rest).expect("no IO error") {
                got.push(item.expect("valid"));
            }
            prop_assert_eq!(got, cmds);

            let mut wire = BytesMut::new();
            for m in &msgs {
                dev.encode(m.clone(), &mut wire).expect("encodable");
            }
            let mut got = Vec::new();
            while let Some(item) = host.decode_eof(&mut wire).expect("no IO error") {
                got.push(item.expect("valid"));
            }
            prop_assert_eq!(got, msgs);
        }
    }
}
