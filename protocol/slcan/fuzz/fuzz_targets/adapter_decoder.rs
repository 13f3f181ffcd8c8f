//! Fuzzes the adapter-side decoder (host bytes -> `Command`s) and the adapter state machine.
//!
//! Checks, beyond "no panic": any read sizes give the same items; every decoded command
//! re-encodes to a line that parses to itself; the adapter answers every command with a
//! reply that encodes.
#![no_main]

mod frame;

use frame::TestFrame;
use libfuzzer_sys::fuzz_target;
use ratebench_slcan::{Adapter, AdapterDecoder, Command};

fn decode(data: &[u8], step: usize) -> Vec<String> {
    let mut dec = AdapterDecoder::<TestFrame>::new();
    let mut out = Vec::new();
    for chunk in data.chunks(step.max(1)) {
        for item in dec.decode_iter(chunk) {
            out.push(format!("{item:?}"));
        }
    }
    out
}

fuzz_target!(|data: &[u8]| {
    let Some((&step, data)) = data.split_first() else {
        return;
    };
    assert_eq!(
        decode(data, data.len()),
        decode(data, usize::from(step % 32) + 1)
    );
    let mut dec = AdapterDecoder::<TestFrame>::new();
    let mut adapter = Adapter::new("1013", "FUZZ");
    for cmd in dec.decode_iter(data).flatten() {
        let mut bytes = Vec::new();
        cmd.encode(&mut bytes)
            .expect("a decoded command re-encodes");
        let line = &bytes[..bytes.len() - 1];
        assert_eq!(
            Command::<TestFrame>::parse(line).expect("re-encoded line is valid"),
            cmd
        );
        let mut reply = Vec::new();
        adapter
            .handle(cmd)
            .reply
            .encode(&mut reply)
            .expect("the adapter's reply encodes");
    }
});
