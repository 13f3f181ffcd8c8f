//! Fuzzes the candump line parser through the `Reader` (bytes -> entries).
//!
//! Checks, beyond "no panic": every entry read re-writes to a line that parses back to the
//! same entry, and error line numbers never run past the lines in the input.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ratebench_candump::{Entry, Error, Reader, format_line, parse_line};
use socketcan::CanFrame;

fuzz_target!(|data: &[u8]| {
    let lines = data.iter().filter(|&&b| b == b'\n').count() as u64 + 1;
    for item in Reader::<_, CanFrame>::new(data) {
        match item {
            Ok(entry) => {
                let mut line = String::new();
                format_line(&entry, &mut line).expect("a parsed entry re-writes");
                let back: Entry<CanFrame> = parse_line(&line, 1).expect("re-written line parses");
                assert_eq!(back, entry);
            }
            Err(Error::Syntax { line, .. })
            | Err(Error::Unsupported { line, .. })
            | Err(Error::FrameRejected { line, .. })
            | Err(Error::LineTooLong { line, .. })
            | Err(Error::NotText { line }) => assert!(line >= 1 && line <= lines),
            Err(e) => panic!("unexpected error from an in-memory reader: {e}"),
        }
    }
});
