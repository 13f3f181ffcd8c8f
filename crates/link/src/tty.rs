//! A serial port (or pty) served by a thread of its own: the reads, the writes and the waits for
//! readiness run there, and the caller's runtime exchanges bytes with it over channels.
//!
//! Why: Linux's tty layer can hold a thread in uninterruptible sleep while it reads or polls a
//! tty. When a tty has no input ready, `n_tty_read` and `n_tty_poll` wait for the port's
//! flip-buffer work (`flush_work`), which runs on a kernel worker thread; on a loaded host that
//! worker can wait seconds for a CPU. A runtime whose reactor has the tty in its epoll set is
//! held in `epoll_wait` all that time, and with it every timer and socket of that runtime (a
//! CANopen master's heartbeat among them). Here only the port's own thread waits.

use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::sync::{mpsc, oneshot};
use tokio::time::Instant;

use crate::LinkError;

/// Chunks read and not yet taken that the port's thread holds before it stops reading (the
/// tty's own buffer then fills, as a real port's does when nobody reads it).
const READ_QUEUE: usize = 256;
/// Bytes written and not yet sent to the port beyond which a write is refused: the port takes
/// nothing (a stuck adapter), and the queue must not grow without bound.
const WRITE_QUEUE_MAX: usize = 1 << 20;
/// Bytes the port's thread reads at a time.
const READ_SIZE: usize = 4096;

/// What one read of the port's thread gave: the bytes (empty at end of file) and the instant
/// the read returned.
#[derive(Debug)]
pub(crate) struct Chunk {
    pub(crate) bytes: Vec<u8>,
    pub(crate) at: Instant,
}

/// The receiving half: the chunks the port's thread read.
#[derive(Debug)]
pub(crate) struct TtyReader {
    chunks: mpsc::Receiver<io::Result<Chunk>>,
    /// The chunk being taken by `poll_read`, and how much of it was taken.
    pending: Vec<u8>,
    taken: usize,
}

/// The sending half (cheap to clone): the bytes queued for the port's thread, in order.
#[derive(Debug, Clone)]
pub(crate) struct TtyWriter {
    tx: mpsc::UnboundedSender<Vec<u8>>,
    queued: Arc<AtomicUsize>,
    failed: Arc<Mutex<Option<String>>>,
    name: Arc<str>,
}

/// A serial port (or pty) read and written on a thread of its own (see the module docs):
/// [`AsyncRead`] and [`AsyncWrite`] for the caller's runtime. Made by [`open_serial_thread`].
#[derive(Debug)]
pub struct TtyPort {
    reader: TtyReader,
    writer: TtyWriter,
}

/// Opens the serial port (or pty) at `path` with `baud` (8N1, no flow control) on a thread of
/// its own (`tty:<path>`), which reads it and writes it until both halves are dropped (or the
/// port fails or ends). Its reads, writes and readiness waits never run on the caller's
/// runtime.
pub async fn open_serial_thread(path: &str, baud: u32) -> Result<TtyPort, LinkError> {
    let (reader, writer) = open(path, baud).await?;
    Ok(TtyPort { reader, writer })
}

/// Opens the port on its thread: its two halves.
pub(crate) async fn open(path: &str, baud: u32) -> Result<(TtyReader, TtyWriter), LinkError> {
    let (opened_tx, opened) = oneshot::channel();
    let (chunks_tx, chunks) = mpsc::channel(READ_QUEUE);
    let (tx, writes) = mpsc::unbounded_channel();
    let queued = Arc::new(AtomicUsize::new(0));
    let failed = Arc::new(Mutex::new(None));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|source| LinkError::Open {
            what: format!("{path} (its thread's runtime)"),
            source,
        })?;
    let serve = Serve {
        path: path.to_string(),
        baud,
        chunks: chunks_tx,
        writes,
        queued: queued.clone(),
        failed: failed.clone(),
    };
    std::thread::Builder::new()
        .name(format!("tty:{path}"))
        .spawn(move || runtime.block_on(serve.run(opened_tx)))
        .map_err(|source| LinkError::Open {
            what: format!("{path} (its thread)"),
            source,
        })?;
    match opened.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e),
        Err(_) => return Err(LinkError::Closed(path.to_string())),
    }
    Ok((
        TtyReader {
            chunks,
            pending: Vec::new(),
            taken: 0,
        },
        TtyWriter {
            tx,
            queued,
            failed,
            name: path.into(),
        },
    ))
}

/// The port's thread.
struct Serve {
    path: String,
    baud: u32,
    chunks: mpsc::Sender<io::Result<Chunk>>,
    writes: mpsc::UnboundedReceiver<Vec<u8>>,
    queued: Arc<AtomicUsize>,
    failed: Arc<Mutex<Option<String>>>,
}

impl Serve {
    async fn run(self, opened: oneshot::Sender<Result<(), LinkError>>) {
        let stream = match crate::open_serial(&self.path, self.baud) {
            Ok(s) => s,
            Err(e) => {
                let _ = opened.send(Err(e));
                return;
            }
        };
        if opened.send(Ok(())).is_err() {
            return;
        }
        let (mut r, mut w) = tokio::io::split(stream);
        let Serve {
            chunks,
            mut writes,
            queued,
            failed,
            ..
        } = self;
        let reading = async move {
            // One buffer for every read; a chunk holds only the bytes it was given.
            let mut buf = vec![0u8; READ_SIZE];
            loop {
                let n = tokio::select! {
                    n = r.read(&mut buf) => n,
                    () = chunks.closed() => return,
                };
                let at = Instant::now();
                let last = !matches!(n, Ok(n) if n > 0);
                let sent = chunks.send(n.map(|n| Chunk {
                    bytes: buf[..n].to_vec(),
                    at,
                }));
                if sent.await.is_err() || last {
                    return;
                }
            }
        };
        let writing = async move {
            while let Some(bytes) = writes.recv().await {
                let r = w.write_all(&bytes).await;
                queued.fetch_sub(bytes.len(), Ordering::Relaxed);
                if let Err(e) = r {
                    *failed.lock().unwrap_or_else(|e| e.into_inner()) = Some(e.to_string());
                    return;
                }
            }
        };
        tokio::join!(reading, writing);
    }
}

impl TtyReader {
    /// The next chunk the port's thread read; `None` when the thread has ended (an end of file
    /// or an error was the last chunk).
    pub(crate) async fn recv(&mut self) -> Option<io::Result<Chunk>> {
        self.chunks.recv().await
    }

    /// The next chunk if one is there, without waiting: `Ok(None)` when there is none,
    /// `Err(())` when the thread has ended.
    pub(crate) fn try_recv(&mut self) -> Result<Option<io::Result<Chunk>>, ()> {
        match self.chunks.try_recv() {
            Ok(c) => Ok(Some(c)),
            Err(mpsc::error::TryRecvError::Empty) => Ok(None),
            Err(mpsc::error::TryRecvError::Disconnected) => Err(()),
        }
    }
}

impl AsyncRead for TtyReader {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let me = &mut *self;
        if me.taken == me.pending.len() {
            match me.chunks.poll_recv(cx) {
                Poll::Pending => return Poll::Pending,
                // The thread ended after its last chunk: end of file.
                Poll::Ready(None) => return Poll::Ready(Ok(())),
                Poll::Ready(Some(Err(e))) => return Poll::Ready(Err(e)),
                Poll::Ready(Some(Ok(c))) => {
                    me.pending = c.bytes;
                    me.taken = 0;
                }
            }
        }
        let n = buf.remaining().min(me.pending.len() - me.taken);
        buf.put_slice(&me.pending[me.taken..me.taken + n]);
        me.taken += n;
        Poll::Ready(Ok(()))
    }
}

impl TtyWriter {
    /// Queues `bytes` for the port. An error names the port: its thread failed to write
    /// before (the error it had), or the queue is full (the port takes nothing).
    pub(crate) fn write(&self, bytes: Vec<u8>) -> io::Result<()> {
        if let Some(e) = &*self.failed.lock().unwrap_or_else(|e| e.into_inner()) {
            return Err(io::Error::other(format!("{}: {e}", self.name)));
        }
        let len = bytes.len();
        if self.queued.load(Ordering::Relaxed) + len > WRITE_QUEUE_MAX {
            return Err(io::Error::other(format!(
                "{}: {} bytes queued, the port takes none (at most {WRITE_QUEUE_MAX})",
                self.name,
                self.queued.load(Ordering::Relaxed)
            )));
        }
        self.queued.fetch_add(len, Ordering::Relaxed);
        self.tx.send(bytes).map_err(|_| {
            self.queued.fetch_sub(len, Ordering::Relaxed);
            io::Error::new(
                io::ErrorKind::BrokenPipe,
                format!("{}: the port's thread has ended", self.name),
            )
        })
    }
}

impl AsyncRead for TtyPort {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        Pin::new(&mut self.reader).poll_read(cx, buf)
    }
}

impl AsyncWrite for TtyPort {
    fn poll_write(
        self: Pin<&mut Self>,
        _: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Poll::Ready(self.writer.write(buf.to_vec()).map(|()| buf.len()))
    }

    /// The bytes are queued in order for the port's thread; a failure of its writing is
    /// reported by the next write.
    fn poll_flush(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }

    fn poll_shutdown(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(Ok(()))
    }
}

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};
    use std::time::Duration;

    use serialport::SerialPort;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    use super::*;

    /// Bytes both ways over a pty, in order, with the port's thread reading and writing: what
    /// the far end writes comes out of `read`, what `write_all` queues reaches the far end.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_port_on_its_thread_carries_bytes_both_ways() {
        let (mut far, near) = serialport::TTYPort::pair().unwrap();
        let mut port = open_serial_thread(&near.name().unwrap(), 115_200)
            .await
            .unwrap();
        far.write_all(b"hello\r\nworld").unwrap();
        let mut got = Vec::new();
        let mut buf = [0u8; 64];
        while got.len() < 12 {
            let n = tokio::time::timeout(Duration::from_secs(2), port.read(&mut buf))
                .await
                .expect("bytes within 2 s")
                .unwrap();
            assert!(n > 0, "end of file after {got:?}");
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, b"hello\r\nworld");
        for k in 0..100u8 {
            port.write_all(&[b'a' + k % 26]).await.unwrap();
        }
        let sent = tokio::task::spawn_blocking(move || {
            far.set_timeout(Duration::from_millis(50)).unwrap();
            let mut got = Vec::new();
            let deadline = std::time::Instant::now() + Duration::from_secs(2);
            while got.len() < 100 && std::time::Instant::now() < deadline {
                if let Ok(n) = far.read(&mut buf) {
                    got.extend_from_slice(&buf[..n]);
                }
            }
            got
        })
        .await
        .unwrap();
        let want: Vec<u8> = (0..100u8).map(|k| b'a' + k % 26).collect();
        assert_eq!(sent, want);
        drop(near);
    }

    #[tokio::test]
    async fn a_port_that_cannot_be_opened_is_named() {
        let err = open_serial_thread("/nonexistent/ttyX", 9600)
            .await
            .unwrap_err()
            .to_string();
        assert!(err.contains("/nonexistent/ttyX"), "{err}");
    }
}
