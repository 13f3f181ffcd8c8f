//! The reader of one serial link: KVH frames into samples.

use std::sync::Arc;

use ratebench_kvh::DecoderStats;
use tokio::io::AsyncReadExt;
use tokio_util::sync::CancellationToken;

use super::reconnect::{Session, reconnecting};
use super::shared::{Shared, lock};
use crate::config::Settings;
use crate::links::{KvhSamples, SerialLink, SerialStream};
use crate::samples::Sample;

/// Reads serial link `index` into the sample store (and the recording) until `cancel`,
/// reopening it when it fails or ends. A read is stamped when it returns.
pub(super) async fn serial_task(
    shared: Arc<Shared>,
    settings: Arc<Settings>,
    index: usize,
    link: SerialLink,
    cancel: CancellationToken,
) {
    let name = link.config.name.clone();
    let gyro_unit = settings
        .bench
        .channels
        .gyro
        .as_ref()
        .map(|g| g.unit())
        .unwrap_or_default();
    let mut reader = Reader {
        shared: &shared,
        name: &name,
        index,
        kvh: KvhSamples::new(&link.config, gyro_unit),
        buf: vec![0u8; 4096],
        samples: Vec::with_capacity(64),
        last: Default::default(),
    };
    reader.last = *reader.kvh.stats();
    let opener = &link.opener;
    reconnecting(
        &name,
        &opener.describe(),
        &shared.metrics,
        &cancel,
        || opener.open(),
        &mut reader,
    )
    .await;
}

impl Session for Reader<'_> {
    type Conn = SerialStream;

    async fn run(&mut self, stream: SerialStream, reopened: bool, cancel: &CancellationToken) {
        if reopened {
            self.kvh.reopened();
            if let Some(r) = &self.shared.recorder {
                r.reopen(self.index, self.shared.now_us());
            }
        }
        self.read_until_closed(stream, cancel).await;
    }
}

/// The decoding state of one serial link, kept across reopenings.
struct Reader<'a> {
    shared: &'a Shared,
    name: &'a str,
    index: usize,
    kvh: KvhSamples,
    buf: Vec<u8>,
    samples: Vec<Sample>,
    /// The decoder's counters when last counted into the metrics.
    last: DecoderStats,
}

impl Reader<'_> {
    /// Reads `stream` until it ends or fails, or `cancel`.
    async fn read_until_closed(&mut self, mut stream: SerialStream, cancel: &CancellationToken) {
        let name = self.name;
        loop {
            let read = tokio::select! {
                r = stream.read(&mut self.buf) => r,
                () = cancel.cancelled() => return,
            };
            let n = match read {
                Ok(0) => {
                    tracing::warn!(link = %name, "link closed");
                    return;
                }
                Ok(n) => n,
                Err(e) => {
                    tracing::warn!(link = %name, "read failed: {e}");
                    return;
                }
            };
            self.take(n);
        }
    }

    /// Decodes the `n` bytes just read into the store, records them and counts them.
    fn take(&mut self, n: usize) {
        let shared = self.shared;
        let last = self.last;
        let t_us = {
            let mut store = lock(&shared.store);
            let t_us = shared.now_us();
            self.samples.clear();
            self.kvh.feed(&self.buf[..n], t_us, &mut self.samples);
            for s in &self.samples {
                store.push(*s);
            }
            t_us
        };
        if let Some(r) = &shared.recorder {
            r.serial(self.index, t_us, &self.buf[..n]);
        }
        let s = self.kvh.stats();
        let l = &[self.name];
        let m = &shared.metrics;
        m.link_frames
            .with_label_values(l)
            .inc_by(s.frames - last.frames);
        m.link_crc_errors
            .with_label_values(l)
            .inc_by(s.crc_errors - last.crc_errors);
        m.link_bytes_skipped
            .with_label_values(l)
            .inc_by(s.bytes_skipped - last.bytes_skipped);
        m.link_sequence_gaps
            .with_label_values(l)
            .inc_by(s.sequence_gaps - last.sequence_gaps);
        if s.crc_errors > last.crc_errors {
            tracing::debug!(link = %self.name, total = s.crc_errors, "KVH CRC errors");
        }
        self.last = *s;
    }
}
