//! Shared by the tests against python canopen: the SKIPPED/RATEBENCH_REQUIRE_TOOLS pattern,
//! finding python with canopen and python-can, and the Rust end of an slcan pty (an slcan
//! adapter from `ratebench-slcan` on the pty's master side; python-can's `slcan` interface
//! opens the slave with `channel=<path>`).
// Each test binary uses its own subset of these.
#![allow(dead_code)]

use nix::fcntl::OFlag;
use nix::pty::PtyMaster;
use nix::sys::stat::Mode;
use nix::sys::termios;
use ratebench_slcan::{Adapter, AdapterDecoder, Decoded, Message};
use socketcan::CanFrame;
use std::io::{Read, Write};
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

pub fn tools_required() -> bool {
    std::env::var("RATEBENCH_REQUIRE_TOOLS").is_ok_and(|v| v == "1")
}

/// Prints a skip notice, or panics when `RATEBENCH_REQUIRE_TOOLS=1`.
pub fn skip_or_fail(test: &str, why: &str) {
    if tools_required() {
        panic!("{test}: {why}, and RATEBENCH_REQUIRE_TOOLS=1 makes that a failure");
    }
    println!("SKIPPED: {test}: {why}");
}

/// python3 if it has canopen and python-can, else `None` after [`skip_or_fail`].
pub fn python(test: &str) -> Option<PathBuf> {
    let found = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|dir| dir.join("python3"))
            .find(|c| c.is_file())
    });
    let Some(py) = found else {
        skip_or_fail(test, "python3 not installed");
        return None;
    };
    let ok = Command::new(&py)
        .args(["-c", "import canopen, can, serial"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        skip_or_fail(
            test,
            "python canopen/python-can/pyserial not installed (pip install canopen python-can pyserial)",
        );
        return None;
    }
    Some(py)
}

pub fn data(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(file)
}

/// The Rust end of the pty: an slcan adapter between the python host and the master.
pub struct PtyBus {
    master: PtyMaster,
    /// The slave's path, for python-can's `channel`.
    pub slave: PathBuf,
    adapter: Adapter,
    decoder: AdapterDecoder<CanFrame>,
    out: Vec<u8>,
    /// Frames the host transmitted.
    pub frames_in: u64,
    /// Frames delivered to the host.
    pub frames_out: u64,
}

impl PtyBus {
    /// A new pty: master non-blocking, slave raw.
    pub fn open() -> Self {
        let master = nix::pty::posix_openpt(OFlag::O_RDWR | OFlag::O_NOCTTY).unwrap();
        nix::pty::grantpt(&master).unwrap();
        nix::pty::unlockpt(&master).unwrap();
        let slave = PathBuf::from(nix::pty::ptsname_r(&master).unwrap());
        {
            let fd = nix::fcntl::open(
                &slave,
                OFlag::O_RDWR | OFlag::O_NOCTTY | OFlag::O_NONBLOCK,
                Mode::empty(),
            )
            .unwrap();
            let mut t = termios::tcgetattr(fd.as_fd()).unwrap();
            termios::cfmakeraw(&mut t);
            termios::tcsetattr(fd.as_fd(), termios::SetArg::TCSANOW, &t).unwrap();
        }
        nix::fcntl::fcntl(
            master.as_fd(),
            nix::fcntl::FcntlArg::F_SETFL(OFlag::O_NONBLOCK),
        )
        .unwrap();
        Self {
            master,
            slave,
            adapter: Adapter::new("1013", "RBT1"),
            decoder: AdapterDecoder::new(),
            out: Vec::new(),
            frames_in: 0,
            frames_out: 0,
        }
    }

    /// Reads what the host sent: answers its commands, returns the frames it transmitted.
    pub fn recv(&mut self) -> Vec<CanFrame> {
        let mut frames = Vec::new();
        let mut buf = [0u8; 4096];
        loop {
            let n = match (&self.master).read(&mut buf) {
                Ok(0) | Err(_) => break, // nothing yet (WouldBlock), or no host (EIO)
                Ok(n) => n,
            };
            let mut bytes = &buf[..n];
            while !bytes.is_empty() {
                let (used, d) = self.decoder.decode(bytes);
                bytes = &bytes[used..];
                let reply = match d {
                    Decoded::NeedMore => break,
                    Decoded::Error(_) => Message::Nack,
                    Decoded::Item(cmd) => {
                        let r = self.adapter.handle(cmd);
                        if let Some(f) = r.transmit {
                            self.frames_in += 1;
                            frames.push(f);
                        }
                        r.reply
                    }
                };
                reply.encode(&mut self.out).unwrap();
            }
        }
        self.flush();
        frames
    }

    /// Delivers a frame from the master to the host.
    pub fn send(&mut self, f: CanFrame) {
        if let Some(m) = self.adapter.received(f, 0) {
            m.encode(&mut self.out).unwrap();
            self.frames_out += 1;
        }
        self.flush();
    }

    fn flush(&mut self) {
        let mut rest = &self.out[..];
        let deadline = Instant::now() + Duration::from_secs(2);
        while !rest.is_empty() && Instant::now() < deadline {
            match (&self.master).write(rest) {
                Ok(n) => rest = &rest[n..],
                Err(_) => std::thread::sleep(Duration::from_micros(100)),
            }
        }
        self.out.clear();
    }
}
