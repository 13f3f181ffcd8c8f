//! Reading does not allocate in steady state: a counting global allocator watches a long read.
//!
//! This file is its own test binary (a global allocator is per binary) and holds one test,
//! so no other test allocates while it counts; it counts on its own thread only.

// A `GlobalAlloc` impl is `unsafe` by definition; it only forwards to `System`.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::BufReader;

use embedded_can::{ExtendedId, Frame, Id, StandardId};
use ratebench_candump::{Direction, Entry, ErrorFrame, Reader, Record, Writer, parse_line_ref};
use socketcan::CanFrame;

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

fn allocations_during<T>(f: impl FnOnce() -> T) -> (u64, T) {
    ALLOCS.with(|a| a.set(0));
    COUNTING.with(|c| c.set(true));
    let out = f();
    COUNTING.with(|c| c.set(false));
    (ALLOCS.with(|a| a.get()), out)
}

/// Every kind of line: standard and extended data of 0..=8 bytes, remote frames with and
/// without a DLC, error frames, with and without a direction, two interface names.
fn log(lines: u64) -> Vec<u8> {
    let mut w = Writer::new(Vec::new());
    for i in 0..lines {
        let id = if i % 5 == 0 {
            Id::Extended(
                ExtendedId::new((i as u32).wrapping_mul(2_654_435_761) & 0x1FFF_FFFF)
                    .expect("29-bit"),
            )
        } else {
            Id::Standard(StandardId::new((i % 0x800) as u16).expect("11-bit"))
        };
        let record = match i % 13 {
            0 => Record::Frame(
                <CanFrame as Frame>::new_remote(id, (i % 9) as usize).expect("remote"),
            ),
            1 => Record::Error(ErrorFrame {
                class: 0x80 | (i as u32 & 0x3F),
                data: i.to_le_bytes(),
            }),
            _ => Record::Frame(
                <CanFrame as Frame>::new(id, &i.to_be_bytes()[..(i % 9) as usize]).expect("frame"),
            ),
        };
        let e: Entry<CanFrame> = Entry {
            timestamp_us: 1_700_000_000_000_000 + i * 123,
            interface: if i % 2 == 0 { "can0" } else { "vcan12" }.into(),
            record,
            direction: [None, Some(Direction::Rx), Some(Direction::Tx)][(i % 3) as usize],
        };
        w.write(&e).expect("write");
    }
    w.into_inner()
}

#[test]
fn reading_does_not_allocate() {
    const LINES: u64 = 5000;
    const WARM: u64 = 50;
    let log = log(LINES);
    // Sanity check that the counter sees allocations at all.
    assert!(allocations_during(|| drop(std::hint::black_box(vec![1u8; 10]))).0 > 0);

    // A small buffer, so that many lines straddle its end and go through the reader's own
    // line buffer; the whole log as one slice, so that none do.
    for cap in [100, 1000, usize::MAX] {
        let mut r = if cap == usize::MAX {
            Reader::<_, CanFrame>::new(BufReader::with_capacity(log.len(), &log[..]))
        } else {
            Reader::<_, CanFrame>::new(BufReader::with_capacity(cap, &log[..]))
        };
        for _ in 0..WARM {
            assert!(r.next_ref().expect("good line").is_some());
        }
        let (allocs, (n, stamps)) = allocations_during(|| {
            let (mut n, mut stamps) = (0u64, 0u64);
            while let Some(e) = r.next_ref().expect("good line") {
                n += 1;
                stamps = stamps.wrapping_add(e.timestamp_us);
                assert!(e.interface == "can0" || e.interface == "vcan12");
            }
            (n, stamps)
        });
        assert_eq!(n, LINES - WARM, "capacity {cap}");
        let want: u64 = (WARM..LINES).map(|i| 1_700_000_000_000_000 + i * 123).sum();
        assert_eq!(stamps, want, "capacity {cap}");
        assert_eq!(
            allocs, 0,
            "{allocs} allocations reading {n} lines, capacity {cap}"
        );
    }

    // One line at a time from text.
    let text = std::str::from_utf8(&log).expect("text");
    let (allocs, n) = allocations_during(|| {
        text.lines()
            .enumerate()
            .map(|(i, l)| parse_line_ref::<CanFrame>(l, i as u64 + 1).expect("good line"))
            .filter(|e| !e.interface.is_empty())
            .count()
    });
    assert_eq!(n as u64, LINES);
    assert_eq!(allocs, 0, "{allocs} allocations parsing {n} lines");

    // The owned entries cost their interface names, one allocation a line, and nothing else.
    let mut r = Reader::<_, CanFrame>::new(&log[..]);
    let _ = r.next_entry().expect("good line");
    let (allocs, n) = allocations_during(|| {
        r.by_ref()
            .filter(|e| e.as_ref().is_ok_and(|e| !e.interface.is_empty()))
            .count()
    });
    assert_eq!(n as u64, LINES - 1);
    assert_eq!(allocs, n as u64, "owned entries");
}
