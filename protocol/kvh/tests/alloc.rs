//! The decoders do not allocate: a counting global allocator watches a long decode.
//!
//! This file is its own test binary (a global allocator is per binary) and holds one test,
//! so no other test allocates while it counts; it counts on its own thread only.

// A `GlobalAlloc` impl is `unsafe` by definition; it only forwards to `System`.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use ratebench_kvh::{Decoded, Decoder, Frame, Sequence, StreamDecoder};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    let _ = COUNTING.try_with(|c| {
        if c.get() {
            let _ = ALLOCS.try_with(|a| a.set(a.get() + 1));
        }
    });
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: the caller upholds `alloc`'s contract, passed on as is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_during(f: impl FnOnce()) -> u64 {
    ALLOCS.with(|a| a.set(0));
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    ALLOCS.with(|a| a.get())
}

#[test]
fn decoding_does_not_allocate() {
    let mut stream = Vec::new();
    for i in 0..2000u64 {
        let f = Frame {
            gyro: [i as f32, 0.0, 1.0],
            sequence: Sequence::wrapping(i * (1 + i % 3 / 2)), // some gaps
            timestamp_us: (i % 3 == 0).then_some(i as u32),
            ..Frame::default()
        };
        f.encode(&mut stream);
        if i % 7 == 0 {
            stream.extend_from_slice(&[0xFE, 0x81, 0xFF, 0x55, 9, 9]); // garbage with a header
        }
        if i % 11 == 0 {
            let n = stream.len();
            stream[n - 3] ^= 0x10; // a damaged frame
        }
    }

    // Sanity check that the counter sees allocations at all.
    assert!(allocations_during(|| drop(std::hint::black_box(vec![1u8; 10]))) > 0);

    let mut frames = 0u64;
    let mut d = Decoder::new();
    let n = allocations_during(|| {
        let mut buf = &stream[..];
        while let Decoded::Frame { consumed, .. } = d.decode(buf) {
            frames += 1;
            buf = &buf[consumed..];
        }
    });
    assert_eq!(n, 0, "Decoder::decode allocated");
    assert!(
        frames > 1700 && d.stats().crc_errors > 400,
        "{:?}",
        d.stats()
    );

    let mut sd = StreamDecoder::default();
    let mut frames2 = 0u64;
    let n = allocations_during(|| {
        for chunk in stream.chunks(13) {
            sd.feed(chunk, |_| frames2 += 1);
        }
        sd.finish();
    });
    assert_eq!(n, 0, "StreamDecoder::feed allocated");
    assert_eq!(frames2, frames);
}
