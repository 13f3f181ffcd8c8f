//! Pseudo-terminals for the devices on serial links, and the stable links that name them.
//!
//! The device keeps the master side; a client opens the slave through a stable symbolic link
//! (`<link_dir>/kvh`), so when a device vanishes and comes back on a new pty, a client that
//! reopens the same path finds it. The device does not hold the slave open itself: a slave that
//! nobody else holds open means "no client", and a client's `TIOCEXCL` ends with its close.
//! The slave is put in raw mode once at creation (Linux keeps the settings across opens); the
//! client's own settings (its baud rate among them) are accepted whatever they are.

use std::io;
use std::os::fd::AsFd;
use std::path::{Path, PathBuf};

use nix::fcntl::{FcntlArg, OFlag, fcntl};
use nix::pty::PtyMaster;
use nix::sys::stat::Mode;
use nix::sys::termios;

/// A pty: the master the device speaks on, and the slave's path.
#[derive(Debug)]
pub(crate) struct Pty {
    pub(crate) master: PtyMaster,
    pub(crate) slave: PathBuf,
}

/// Opens a new pty: master non-blocking, slave raw.
pub(crate) fn open_pty() -> io::Result<Pty> {
    let master = nix::pty::posix_openpt(OFlag::O_RDWR | OFlag::O_NOCTTY)?;
    nix::pty::grantpt(&master)?;
    nix::pty::unlockpt(&master)?;
    let slave = PathBuf::from(nix::pty::ptsname_r(&master)?);
    {
        let fd = nix::fcntl::open(
            &slave,
            OFlag::O_RDWR | OFlag::O_NOCTTY | OFlag::O_NONBLOCK,
            Mode::empty(),
        )?;
        let mut t = termios::tcgetattr(fd.as_fd())?;
        termios::cfmakeraw(&mut t);
        termios::tcsetattr(fd.as_fd(), termios::SetArg::TCSANOW, &t)?;
        // `fd` closes here: the device does not hold the slave.
    }
    fcntl(master.as_fd(), FcntlArg::F_SETFL(OFlag::O_NONBLOCK))?;
    Ok(Pty { master, slave })
}

/// Discards what the pty holds for a client that does not read (a UART overrun).
pub(crate) fn discard_pending(master: &PtyMaster) {
    // Failing to flush only means the client gets older bytes first.
    let _ = termios::tcflush(master.as_fd(), termios::FlushArg::TCIOFLUSH);
}

/// The baud rate the client set on the slave: the number for a standard rate, or `custom` for
/// a rate set through `termios2` (`BOTHER`, as serialport does for every rate; its value is
/// not visible through the portable `termios`, and the device accepts any rate anyway).
pub(crate) fn peer_baud(master: &PtyMaster) -> Option<String> {
    use nix::libc;
    let t = termios::tcgetattr(master.as_fd()).ok()?;
    let cbaud = t.control_flags.bits() & libc::CBAUD;
    let known = [
        (libc::B1200, 1200),
        (libc::B2400, 2400),
        (libc::B4800, 4800),
        (libc::B9600, 9600),
        (libc::B19200, 19200),
        (libc::B38400, 38400),
        (libc::B57600, 57600),
        (libc::B115200, 115_200),
        (libc::B230400, 230_400),
        (libc::B460800, 460_800),
        (libc::B500000, 500_000),
        (libc::B576000, 576_000),
        (libc::B921600, 921_600),
        (libc::B1000000, 1_000_000),
        (libc::B2000000, 2_000_000),
        (libc::B4000000, 4_000_000),
    ];
    Some(match known.iter().find(|(b, _)| *b == cbaud) {
        Some((_, n)) => n.to_string(),
        None if cbaud == libc::BOTHER => "custom".to_string(),
        None => format!("termios speed code {cbaud:#o}"),
    })
}

/// A symbolic link that names the current pty of a device.
#[derive(Debug)]
pub(crate) struct StableLink {
    path: PathBuf,
}

impl StableLink {
    pub(crate) fn new(path: PathBuf) -> Self {
        StableLink { path }
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Points the link at `target`, atomically (a new link renamed over the old one).
    pub(crate) fn point_to(&self, target: &Path) -> io::Result<()> {
        let mut tmp = self.path.clone().into_os_string();
        tmp.push(".new");
        let tmp = PathBuf::from(tmp);
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink(target, &tmp)?;
        std::fs::rename(&tmp, &self.path)
    }

    /// Removes the link (the device is gone); a missing link is not an error.
    pub(crate) fn remove(&self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    #[test]
    fn a_client_opening_the_stable_link_reads_what_the_device_writes() {
        let dir = tempfile::tempdir().unwrap();
        let pty = open_pty().unwrap();
        let link = StableLink::new(dir.path().join("dev"));
        link.point_to(&pty.slave).unwrap();
        let mut client = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(link.path())
            .unwrap();
        (&pty.master).write_all(b"\r\nabc\x00\xff").unwrap();
        let mut buf = [0u8; 7];
        client.read_exact(&mut buf).unwrap();
        // Raw mode: no CR/NL translation, every byte as written.
        assert_eq!(&buf, b"\r\nabc\x00\xff");
        // And the other way, without echo back to the device.
        client.write_all(b"C\r").unwrap();
        let mut got = [0u8; 8];
        std::thread::sleep(std::time::Duration::from_millis(20));
        let n = (&pty.master).read(&mut got).unwrap();
        assert_eq!(&got[..n], b"C\r");
        // Re-pointing is atomic and the old link is replaced.
        let second = open_pty().unwrap();
        link.point_to(&second.slave).unwrap();
        assert_eq!(std::fs::read_link(link.path()).unwrap(), second.slave);
        link.remove();
        assert!(!link.path().exists());
    }
}
