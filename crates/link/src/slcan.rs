//! slcan (Lawicel) on a serial port or pty: the host side of the protocol, the port served by
//! a thread of its own ([`crate::tty`]).

use std::sync::Arc;

use ratebench_slcan::{Bitrate, Command, Decoded, HostDecoder, Message};
use socketcan::CanFrame;
use tokio::time::Instant;

use crate::tty::{Chunk, TtyReader, TtyWriter};
use crate::{CanEvent, LinkError};

/// Sending half: encodes frames as slcan transmit commands.
#[derive(Debug, Clone)]
pub(crate) struct SlcanTx {
    port: TtyWriter,
    name: Arc<str>,
}

/// Receiving half: decodes the adapter's lines.
pub(crate) struct SlcanRx {
    port: TtyReader,
    decoder: HostDecoder<CanFrame>,
    /// The bytes of the last read, decoded up to `start`.
    buf: Vec<u8>,
    start: usize,
    /// When the read that gave `buf` returned (on the port's thread): the receipt time of
    /// every message that read completed (not the time the caller asks for it, which lags
    /// when frames come in bursts).
    read_at: Instant,
    name: Arc<str>,
    /// The set-up commands sent at open, in order (`C`, `Sn`, `O`), as text. A Lawicel
    /// adapter answers each with CR, or BEL when it refuses.
    init: Vec<String>,
    /// Replies (CR or BEL) received so far to `init`.
    init_replies: usize,
}

pub(crate) async fn open(
    path: &str,
    bitrate: u32,
    baud: u32,
) -> Result<(SlcanTx, SlcanRx), LinkError> {
    let rate = Bitrate::from_bits_per_second(bitrate).ok_or_else(|| {
        LinkError::Config(format!(
            "slcan {path}: bit rate {bitrate} bit/s is not an slcan rate: expected one of 10000, 20000, 50000, 100000, 125000, 250000, 500000, 800000, 1000000"
        ))
    })?;
    let (r, w) = crate::tty::open(path, baud).await?;
    let name: Arc<str> = format!("slcan:{path}").into();
    // Close (in case it was left open), set the bit rate, open. The replies (CR or BEL) reach
    // the receiver, which passes over acknowledgements and a refused `C` (the channel was
    // already closed), and reports a refused `Sn` or `O` as a bus error naming it.
    let mut init = Vec::new();
    let mut init_text = Vec::new();
    for c in [
        Command::<CanFrame>::Close,
        Command::SetBitrate(rate),
        Command::Open,
    ] {
        let start = init.len();
        c.encode(&mut init)
            .map_err(|e| LinkError::Config(format!("{name}: {e}")))?;
        init_text.push(String::from_utf8_lossy(&init[start..init.len() - 1]).into_owned());
    }
    w.write(init).map_err(|source| LinkError::Io {
        what: name.to_string(),
        source,
    })?;
    Ok((
        SlcanTx {
            port: w,
            name: name.clone(),
        },
        SlcanRx {
            port: r,
            decoder: HostDecoder::new(),
            buf: Vec::new(),
            start: 0,
            read_at: Instant::now(),
            name,
            init: init_text,
            init_replies: 0,
        },
    ))
}

impl SlcanTx {
    pub(crate) fn name(&self) -> &str {
        &self.name
    }

    pub(crate) async fn send(&self, frame: CanFrame) -> Result<(), LinkError> {
        let mut line = Vec::with_capacity(32);
        Command::Transmit(frame)
            .encode(&mut line)
            .map_err(|e| LinkError::Protocol {
                what: self.name.to_string(),
                message: e.to_string(),
            })?;
        self.port.write(line).map_err(|source| LinkError::Io {
            what: self.name.to_string(),
            source,
        })
    }
}

impl SlcanRx {
    pub(crate) fn name(&self) -> &str {
        &self.name
    }

    /// Waits for the next event.
    pub(crate) async fn recv(&mut self) -> Result<CanEvent, LinkError> {
        loop {
            if let Some(ev) = self.decode_buffered() {
                return Ok(ev);
            }
            let chunk = self.port.recv().await;
            self.take(chunk)?;
        }
    }

    /// The next event if the bytes already read complete one, without waiting.
    pub(crate) fn try_recv(&mut self) -> Result<Option<CanEvent>, LinkError> {
        loop {
            if let Some(ev) = self.decode_buffered() {
                return Ok(Some(ev));
            }
            match self.port.try_recv() {
                Ok(None) => return Ok(None),
                Ok(Some(chunk)) => self.take(Some(chunk))?,
                Err(()) => self.take(None)?,
            }
        }
    }

    /// A chunk of the port's thread into the buffer (`None`: the thread has ended).
    fn take(&mut self, chunk: Option<std::io::Result<Chunk>>) -> Result<(), LinkError> {
        match chunk {
            Some(Ok(Chunk { bytes, at })) if !bytes.is_empty() => {
                self.buf = bytes;
                self.start = 0;
                self.read_at = at;
                Ok(())
            }
            Some(Err(source)) => Err(LinkError::Io {
                what: self.name.to_string(),
                source,
            }),
            _ => Err(LinkError::Closed(self.name.to_string())),
        }
    }

    /// Decodes the buffered bytes up to the next event (the decoder keeps a partial line).
    fn decode_buffered(&mut self) -> Option<CanEvent> {
        while self.start < self.buf.len() {
            let (used, out) = self.decoder.decode(&self.buf[self.start..]);
            self.start += used;
            let at = self.read_at;
            match out {
                Decoded::NeedMore => break,
                Decoded::Error(e) => {
                    return Some(CanEvent::Rejected(format!("{}: {e}", self.name)));
                }
                Decoded::Item(m) => {
                    if let Some(ev) = self.message(m, at) {
                        return Some(ev);
                    }
                }
            }
        }
        self.start = self.buf.len();
        None
    }

    /// The event of one adapter message, if it is one.
    fn message(&mut self, m: Message<CanFrame>, at: Instant) -> Option<CanEvent> {
        match m {
            Message::Frame { frame, .. } => Some(CanEvent::Frame { frame, at }),
            Message::Ack if self.init_replies < self.init.len() => {
                self.init_replies += 1;
                None
            }
            Message::Nack if self.init_replies < self.init.len() => {
                let cmd = &self.init[self.init_replies];
                self.init_replies += 1;
                // `C` on a channel that is already closed is refused by a Lawicel adapter;
                // that is the normal case, not a bus error.
                (cmd != "C").then(|| CanEvent::BusError {
                    frame: None,
                    description: format!("adapter refused the set-up command {cmd} (BEL)"),
                    at,
                })
            }
            Message::Nack => Some(CanEvent::BusError {
                frame: None,
                description: "adapter refused a command (BEL)".into(),
                at,
            }),
            Message::State {
                state,
                rx_errors,
                tx_errors,
            } => Some(CanEvent::BusError {
                frame: None,
                description: format!(
                    "bus state {state:?}, rx errors {rx_errors}, tx errors {tx_errors}"
                ),
                at,
            }),
            Message::BusErrors(kinds) => Some(CanEvent::BusError {
                frame: None,
                description: format!("bus errors {kinds:?}"),
                at,
            }),
            // Acknowledgements and replies to queries carry no bus traffic.
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};
    use std::time::Duration;

    use embedded_can::{Frame as _, StandardId};
    use serialport::SerialPort;

    use crate::{CanEvent, CanLinkConfig, open_can};

    /// Reads from the pty's master side until `want` bytes have come or a second has passed.
    fn read_exact_for(port: &mut serialport::TTYPort, want: usize) -> Vec<u8> {
        port.set_timeout(Duration::from_millis(50)).unwrap();
        let mut got = Vec::new();
        let mut buf = [0u8; 256];
        let deadline = std::time::Instant::now() + Duration::from_secs(1);
        while got.len() < want && std::time::Instant::now() < deadline {
            if let Ok(n) = port.read(&mut buf) {
                got.extend_from_slice(&buf[..n]);
            }
        }
        got
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn slcan_over_a_pty_initialises_sends_and_receives() {
        let (mut adapter, host_end) = serialport::TTYPort::pair().unwrap();
        let path = host_end.name().unwrap();
        let config = CanLinkConfig::Slcan {
            path: path.clone(),
            bitrate: 500_000,
            baud: 115_200,
        };
        let (tx, mut rx) = open_can(&config).await.unwrap();
        let init = tokio::task::spawn_blocking({
            let mut a = adapter.try_clone_native().unwrap();
            move || read_exact_for(&mut a, 6)
        })
        .await
        .unwrap();
        assert_eq!(init, b"C\rS6\rO\r");

        // The adapter refuses `C` (the channel was closed: not an error) and acknowledges
        // `S6` and `O`, then sends a garbled line and a frame with a time stamp.
        adapter
            .write_all(b"\x07\r\rxyz\rt18131122331234\r")
            .unwrap();
        match rx.recv().await.unwrap() {
            CanEvent::Rejected(why) => assert!(why.contains("slcan:"), "{why}"),
            other => panic!("expected the garbled line rejected, got {other:?}"),
        }
        match rx.recv().await.unwrap() {
            CanEvent::Frame { frame, .. } => {
                assert_eq!(frame.id(), StandardId::new(0x181).unwrap().into());
                assert_eq!(frame.data(), &[0x11, 0x22, 0x33]);
            }
            other => panic!("{other:?}"),
        }

        let f = socketcan::CanFrame::new(StandardId::new(0x201).unwrap(), &[0xAB, 0x01]).unwrap();
        tx.send(f).await.unwrap();
        let line = tokio::task::spawn_blocking({
            let mut a = adapter.try_clone_native().unwrap();
            move || read_exact_for(&mut a, 10)
        })
        .await
        .unwrap();
        assert_eq!(line, b"t2012AB01\r");
        // Once set up, a BEL is a refused command.
        adapter.write_all(b"\x07").unwrap();
        match rx.recv().await.unwrap() {
            CanEvent::BusError { description, .. } => {
                assert!(description.contains("refused a command"), "{description}")
            }
            other => panic!("{other:?}"),
        }
        drop(host_end);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_adapter_that_refuses_to_open_is_reported() {
        let (mut adapter, host_end) = serialport::TTYPort::pair().unwrap();
        let config = CanLinkConfig::Slcan {
            path: host_end.name().unwrap(),
            bitrate: 125_000,
            baud: 115_200,
        };
        let (_tx, mut rx) = open_can(&config).await.unwrap();
        // CR to `C`, CR to `S4`, BEL to `O`.
        adapter.write_all(b"\r\r\x07").unwrap();
        match rx.recv().await.unwrap() {
            CanEvent::BusError { description, .. } => {
                assert!(description.contains("set-up command O "), "{description}")
            }
            other => panic!("{other:?}"),
        }
        drop(host_end);
    }

    /// `try_recv` over a pty: nothing before the adapter sends, then its frames once the port's
    /// thread has read them, and nothing after them; `recv` goes on as before.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn slcan_try_recv_takes_what_the_adapter_sent_and_never_waits() {
        let (mut adapter, host_end) = serialport::TTYPort::pair().unwrap();
        let config = CanLinkConfig::Slcan {
            path: host_end.name().unwrap(),
            bitrate: 500_000,
            baud: 115_200,
        };
        let (_tx, mut rx) = open_can(&config).await.unwrap();
        let started = std::time::Instant::now();
        assert_eq!(rx.try_recv().unwrap(), None);
        assert!(started.elapsed() < Duration::from_millis(50));
        // Acknowledgements of `C`, `S6`, `O`, then two frames in one write.
        adapter
            .write_all(b"\r\r\rt18131122331234\rt2820\r")
            .unwrap();
        let mut got = Vec::new();
        let deadline = std::time::Instant::now() + Duration::from_secs(2);
        while got.len() < 2 && std::time::Instant::now() < deadline {
            match rx.try_recv().unwrap() {
                Some(CanEvent::Frame { frame, .. }) => got.push(frame),
                Some(other) => panic!("{other:?}"),
                None => tokio::time::sleep(Duration::from_millis(1)).await,
            }
        }
        assert_eq!(got.len(), 2, "{got:?}");
        assert_eq!(got[0].id(), StandardId::new(0x181).unwrap().into());
        assert_eq!(got[0].data(), &[0x11, 0x22, 0x33]);
        assert_eq!(got[1].id(), StandardId::new(0x282).unwrap().into());
        assert!(got[1].data().is_empty());
        assert_eq!(rx.try_recv().unwrap(), None);
        // A later line comes through `recv` as before: `try_recv` left the port's waker alone.
        adapter.write_all(b"t701110\r").unwrap();
        let next = tokio::time::timeout(Duration::from_secs(2), rx.recv()).await;
        match next {
            Ok(Ok(CanEvent::Frame { frame, .. })) => {
                assert_eq!(frame.id(), StandardId::new(0x701).unwrap().into());
                assert_eq!(frame.data(), &[0x10]);
            }
            other => panic!("{other:?}"),
        }
        drop(host_end);
    }

    #[tokio::test]
    async fn a_bit_rate_slcan_cannot_set_is_refused() {
        let config = CanLinkConfig::Slcan {
            path: "/dev/null".into(),
            bitrate: 333_000,
            baud: 115_200,
        };
        let err = open_can(&config).await.unwrap_err().to_string();
        assert!(err.contains("333000"), "{err}");
    }
}
