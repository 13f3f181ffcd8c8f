//! The virtual bench and the service as separate processes (`ratebench virtual-bench
//! --service-config`, then `ratebench run --config`), as on a real bench: the service is
//! killed with SIGKILL at 10 °/s, and the drive, watching the master's heartbeat (100 ms,
//! consumer time 3 periods), takes its own quick stop and brings the table to rest.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use ratebench_system_tests::{free_port, ratebench_binary, write_bench_files};

/// The bench process's log lines, each with the time it was read, ANSI colours removed.
fn lines(child: &mut Child) -> mpsc::Receiver<(Instant, String)> {
    let (tx, rx) = mpsc::channel();
    let err = child.stderr.take().expect("stderr piped");
    std::thread::spawn(move || {
        for l in BufReader::new(err).lines() {
            let Ok(l) = l else { return };
            let mut plain = String::with_capacity(l.len());
            let mut esc = false;
            for c in l.chars() {
                match (esc, c) {
                    (false, '\u{1b}') => esc = true,
                    (true, 'm') => esc = false,
                    (true, _) => {}
                    (false, c) => plain.push(c),
                }
            }
            if tx.send((Instant::now(), plain)).is_err() {
                return;
            }
        }
    });
    rx
}

/// The first line containing every one of `words` within `timeout`.
fn wait_for(
    rx: &mpsc::Receiver<(Instant, String)>,
    words: &[&str],
    timeout: Duration,
) -> (Instant, String) {
    let end = Instant::now() + timeout;
    loop {
        let left = end.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok((t, l)) if words.iter().all(|w| l.contains(w)) => return (t, l),
            Ok(_) => {}
            Err(_) => panic!("no bench log line with {words:?} within {timeout:?}"),
        }
    }
}

/// `key=value` in a log line, as a number.
fn field(line: &str, key: &str) -> f64 {
    let at = line.find(&format!("{key}=")).expect(key) + key.len() + 1;
    let v: String = line[at..]
        .chars()
        .take_while(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | 'e'))
        .collect();
    v.parse().unwrap_or_else(|_| panic!("{key} in {line}"))
}

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn kill_9_of_the_service_leaves_the_drive_to_stop_the_table() {
    let bin = ratebench_binary().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let profile = write_bench_files(dir.path(), 7).unwrap();
    let svc = dir.path().join("service.toml");
    let p10 = dir.path().join("p10.toml");
    std::fs::write(
        &p10,
        "unit = \"deg\"\n[[segment]]\nkind = \"ramp\"\nrate = 10.0\naccel = 20.0\n",
    )
    .unwrap();
    let mut bench = Kill(
        Command::new(&bin)
            .arg("virtual-bench")
            .arg("--config")
            .arg(&profile)
            .arg("--service-config")
            .arg(&svc)
            .current_dir(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let log = lines(&mut bench.0);
    wait_for(&log, &["wrote"], Duration::from_secs(30));
    let port = free_port().unwrap();
    let mut service = Kill(
        Command::new(&bin)
            .arg("run")
            .arg("--config")
            .arg(&svc)
            .arg("--profile")
            .arg(&p10)
            .arg("--listen")
            .arg(format!("127.0.0.1:{port}"))
            .current_dir(dir.path())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Booted over SDO, enabled, at 10 °/s after the 0.5 s ramp.
    wait_for(
        &log,
        &["bench: drive state", "OperationEnabled"],
        Duration::from_secs(30),
    );
    std::thread::sleep(Duration::from_secs(4));
    service.0.kill().unwrap();
    let killed = Instant::now();
    let _ = service.0.wait();
    let (t_qs, qs) = wait_for(
        &log,
        &["bench: drive state", "QuickStopActive"],
        Duration::from_secs(3),
    );
    let rate = field(&qs, "rate_rad_s");
    let (t_rest, _) = wait_for(&log, &["bench: table at rest"], Duration::from_secs(5));
    let to_qs = t_qs.duration_since(killed);
    let to_rest = t_rest.duration_since(killed);
    println!(
        "kill -9 at {rate:.4} rad/s: drive left operation enabled after {:.0} ms, table at rest after {:.0} ms",
        to_qs.as_secs_f64() * 1e3,
        to_rest.as_secs_f64() * 1e3
    );
    assert!(
        (rate - 10f64.to_radians()).abs() < 0.02,
        "not at 10 °/s when killed: {rate} rad/s"
    );
    // The drive's consumer time is 3 master periods (300 ms) from the last heartbeat, which
    // came at most a period before the kill; 50 ms for the log pipe.
    assert!(
        to_qs <= Duration::from_millis(350),
        "quick stop after {to_qs:?}"
    );
    // 0.17 rad/s under 1 N·m of braking on 0.5 kg·m²: about 0.09 s.
    assert!(
        to_rest <= to_qs + Duration::from_secs(1),
        "at rest after {to_rest:?}"
    );
}
