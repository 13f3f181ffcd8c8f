//! Fuzzes the host-side decoder (adapter bytes -> `Message`s).
//!
//! Checks, beyond "no panic": the input cut into reads of any sizes decodes to the same items
//! as the whole input; every decoded message re-encodes to a line that decodes to itself.
#![no_main]

mod frame;

use frame::TestFrame;
use libfuzzer_sys::fuzz_target;
use ratebench_slcan::{HostDecoder, Message};

fn decode(data: &[u8], step: usize) -> Vec<String> {
    let mut dec = HostDecoder::<TestFrame>::new();
    let mut out = Vec::new();
    for chunk in data.chunks(step.max(1)) {
        for item in dec.decode_iter(chunk) {
            out.push(format!("{item:?}"));
        }
    }
    if let Some(e) = dec.finish() {
        out.push(format!("{:?}", Err::<Message<TestFrame>, _>(e)));
    }
    out
}

fuzz_target!(|data: &[u8]| {
    let Some((&step, data)) = data.split_first() else {
        return;
    };
    let whole = decode(data, data.len());
    assert_eq!(whole, decode(data, usize::from(step % 32) + 1));
    let mut dec = HostDecoder::<TestFrame>::new();
    for m in dec.decode_iter(data).flatten() {
        let mut bytes = Vec::new();
        m.encode(&mut bytes).expect("a decoded message re-encodes");
        let mut again = HostDecoder::<TestFrame>::new();
        let back: Vec<_> = again.decode_iter(&bytes).collect();
        assert_eq!(back.len(), 1);
        assert_eq!(back[0].as_ref().expect("re-encoded line is valid"), &m);
    }
});
