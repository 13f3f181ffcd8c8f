//! The CANopen nodes on an in-memory bus, driven by a test master with ratebench-canopen: NMT,
//! heartbeat, SYNC-triggered PDOs, SDO, EMCY, the drive's state machine and torque on the
//! simulated plant, and each injected fault as the master sees it.

mod common;

use std::time::Duration;

use common::{MEMORY_NODES, Master, count, data_of, id_of, start_on_memory};
use embedded_can::Frame as _;
use ratebench_canopen::NodeId;
use ratebench_canopen::accel::AccelConfig;
use ratebench_canopen::cia402::{self, DriveFeedback, DriveState, Goal, controlword as cw};
use ratebench_canopen::cia406::{Encoder, EncoderConfig};
use ratebench_canopen::emcy::Emcy;
use ratebench_canopen::heartbeat::{Heartbeat, HeartbeatConsumer, HeartbeatEvent};
use ratebench_canopen::nmt::NmtState;
use ratebench_canopen::pdo::PdoMapping;
use ratebench_canopen::sdo::{ExpeditedData, SdoOutcome, SdoTransaction};
use ratebench_devices::VirtualBench;
use ratebench_link::CanFrame;

fn node(n: u8) -> NodeId {
    NodeId::new(n).unwrap()
}

async fn start() -> (VirtualBench, Master) {
    start_on_memory("test", common::profile(MEMORY_NODES)).await
}

/// Runs one SDO transaction to its outcome (3 s for each reply); an abort or a timeout as
/// text.
async fn sdo(m: &mut Master, t: SdoTransaction) -> Result<SdoOutcome, String> {
    m.tx.send(t.request_frame().unwrap()).await.unwrap();
    loop {
        let Some((f, _)) = m.recv(Duration::from_secs(3)).await.unwrap() else {
            return Err("no SDO reply".into());
        };
        match t.on_frame(&f) {
            None => continue,
            Some(Ok(outcome)) => return Ok(outcome),
            Some(Err(e)) => return Err(e.to_string()),
        }
    }
}

/// Reads an object over SDO.
async fn sdo_read(m: &mut Master, n: u8, index: u16, sub: u8) -> Result<u32, String> {
    let t = SdoTransaction::upload(node(n), index, sub, m.now(), Duration::from_secs(2));
    match sdo(m, t).await? {
        SdoOutcome::Uploaded(d) => Ok(d.to_u32()),
        other => Err(format!("{other:?}")),
    }
}

async fn sdo_write(m: &mut Master, n: u8, index: u16, sub: u8, data: &[u8]) -> Result<(), String> {
    let t = SdoTransaction::download(
        node(n),
        index,
        sub,
        ExpeditedData::new(data).unwrap(),
        m.now(),
        Duration::from_secs(2),
    );
    match sdo(m, t).await? {
        SdoOutcome::Downloaded => Ok(()),
        other => Err(format!("{other:?}")),
    }
}

/// `n` SYNCs 5 ms apart, each followed by the frames `each`, and `settle_ms` after: every
/// frame heard meanwhile.
async fn syncs_5ms(m: &mut Master, n: usize, settle_ms: u64, each: &[CanFrame]) -> Vec<CanFrame> {
    m.syncs(
        n,
        Duration::from_millis(5),
        Duration::from_millis(settle_ms),
        |_| each.to_vec(),
    )
    .await
}

/// The encoder's decoder: node 5, 2^24 units per revolution (as in `MEMORY_NODES`).
fn encoder5() -> Encoder {
    let mut ec = EncoderConfig::new(node(5));
    ec.units_per_revolution = 1 << 24;
    Encoder::new(ec).unwrap()
}

/// The accelerometer's decoder: node 6, two f32 in g (as in `MEMORY_NODES`).
fn accel6() -> AccelConfig {
    toml::from_str(
        "node = 6\ntangential = { byte_offset = 0, type = \"f32\", scale = 1.0 }\n\
         centripetal = { byte_offset = 4, type = \"f32\", scale = 1.0 }",
    )
    .unwrap()
}

/// The drive's EMCYs (COB-ID 0x081) among `frames`, decoded.
fn drive_emcys(frames: &[CanFrame]) -> Vec<Emcy> {
    frames
        .iter()
        .filter(|f| id_of(f) == 0x081)
        .map(|f| Emcy::decode(f).unwrap())
        .collect()
}

/// Heartbeat events from `hb` (frames heard and its own polls) for up to `within`, until
/// `until` is among them; then that some were a timeout of `n` and that `until` came.
async fn heartbeat_timeout_then(
    m: &mut Master,
    hb: &mut HeartbeatConsumer,
    n: u8,
    within: Duration,
    until: HeartbeatEvent,
) {
    let mut events = Vec::new();
    let deadline = m.now() + within;
    while m.now() < deadline && !events.contains(&until) {
        if let Ok(Some((f, at))) = m.recv(Duration::from_millis(20)).await {
            events.extend(hb.on_frame(&f, at).unwrap());
        }
        events.extend(hb.poll(m.now()));
    }
    assert!(
        events
            .iter()
            .any(|e| matches!(e, HeartbeatEvent::Timeout { node: t, .. } if *t == node(n))),
        "{events:?}"
    );
    assert!(events.contains(&until), "{events:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nodes_boot_pre_operational_and_send_pdos_after_start_on_every_sync() {
    let (bench, mut m) = start().await;
    // Heartbeats say pre-operational; SYNC gives no PDO before NMT start.
    let mut hb = HeartbeatConsumer::new();
    for n in [1, 5, 6] {
        hb.watch(node(n), Duration::from_secs(1), m.now());
    }
    let heard = m.collect(Duration::from_millis(300)).await;
    for (f, at) in &heard {
        hb.on_frame(f, *at).unwrap();
    }
    for n in [1, 5, 6] {
        assert_eq!(
            hb.status(node(n)).unwrap().state,
            Some(NmtState::PreOperational),
            "node {n}"
        );
    }
    let before = m
        .syncs(
            5,
            Duration::from_millis(10),
            Duration::from_millis(100),
            |_| vec![],
        )
        .await;
    for id in [0x185, 0x186, 0x181, 0x281] {
        assert_eq!(count(&before, id), 0, "PDO {id:#x} before NMT start");
    }

    m.nmt_start_all().await;
    let frames = syncs_5ms(&mut m, 40, 200, &[]).await;
    assert_eq!(m.lost, 0);
    for id in [0x185, 0x186, 0x181, 0x281] {
        assert_eq!(count(&frames, id), 40, "PDO {id:#x}: one per SYNC");
    }
    assert!(
        frames
            .iter()
            .any(|f| id_of(f) == 0x705 && f.data() == [NmtState::Operational.code()]),
        "operational heartbeat"
    );
    // The PDOs decode with the protocol crate, and carry the simulated sensors.
    let enc = encoder5();
    let truth = bench.true_state();
    let f = frames.iter().rev().find(|f| id_of(f) == 0x185).unwrap();
    let r = enc.decode(f).unwrap().unwrap();
    let angle = ratebench_canopen::cia406::position_to_angle(r.position, 1 << 24);
    // The table is still (stiction): the encoder reads 0 plus its systematic error (< 3″),
    // its random error (~0.3″) and one LSB, wrapped to [0, 2π).
    let err = (angle + 1.0).rem_euclid(std::f64::consts::TAU) - 1.0;
    assert!(err.abs() < 3e-5, "encoder reads {angle} rad at rest");
    assert!(truth.omega_rad_s.abs() < 1e-9);
    let accel = accel6();
    let f = frames.iter().rev().find(|f| id_of(f) == 0x186).unwrap();
    let a = accel.decode(f).unwrap().unwrap();
    // At rest: the accelerometers' biases b0 ± d (2e-4 ± 5e-5 g, -1e-4 ± 5e-5 g) and noise.
    assert!((a.tangential - 2e-4).abs() < 3e-4, "{a:?}");
    assert!((a.centripetal + 1e-4).abs() < 3e-4, "{a:?}");

    // SDO: identity, a write that sticks, aborts for what is not there.
    assert_eq!(sdo_read(&mut m, 1, 0x1000, 0).await.unwrap(), 0x0002_0192);
    assert_eq!(sdo_read(&mut m, 1, 0x6076, 0).await.unwrap(), 2000);
    sdo_write(&mut m, 5, 0x1017, 0, &200u16.to_le_bytes())
        .await
        .unwrap();
    assert_eq!(sdo_read(&mut m, 5, 0x1017, 0).await.unwrap(), 200);
    let e = sdo_read(&mut m, 5, 0x2000, 0).await.unwrap_err();
    assert!(
        e.contains("0x2000") || e.to_lowercase().contains("abort"),
        "{e}"
    );
    let e = sdo_write(&mut m, 1, 0x6060, 0, &[3]).await.unwrap_err();
    assert!(e.to_lowercase().contains("abort"), "mode 3 refused: {e}");
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn injected_can_faults_show_as_missing_pdos_bad_frames_and_missing_heartbeats() {
    let (bench, mut m) = start().await;
    m.nmt_start_all().await;
    let enc = bench.faults().encoder.clone().unwrap();
    let decoder = encoder5();
    // Settle: every node operational.
    m.collect(Duration::from_millis(100)).await;

    // Faults apply to every frame the node sends: heartbeat off (0x1017 = 0) so that the
    // commanded ones all fall on PDOs.
    sdo_write(&mut m, 5, 0x1017, 0, &0u16.to_le_bytes())
        .await
        .unwrap();
    m.collect(Duration::from_millis(100)).await;
    enc.drop_next(3);
    enc.corrupt_next(2);
    let frames = syncs_5ms(&mut m, 30, 200, &[]).await;
    let pdos = data_of(&frames, 0x185);
    assert_eq!(pdos.len(), 30 - 3, "3 dropped");
    let bad = frames
        .iter()
        .filter(|f| id_of(f) == 0x185)
        .filter(|f| decoder.decode(*f).is_err())
        .count();
    assert_eq!(bad, 2, "2 damaged PDOs refused by the decoder");
    let c = enc.counts();
    assert_eq!((c.dropped, c.corrupted), (3, 2));

    assert_eq!(count(&frames, 0x705), 0, "no heartbeat with 0x1017 = 0");

    // A stall: the heartbeat consumer reports the node silent, then recovered.
    sdo_write(&mut m, 5, 0x1017, 0, &50u16.to_le_bytes())
        .await
        .unwrap();
    let mut hb = HeartbeatConsumer::new();
    hb.watch(node(5), Duration::from_millis(200), m.now());
    enc.stall(Duration::from_millis(600));
    let recovered = HeartbeatEvent::Recovered(node(5));
    heartbeat_timeout_then(&mut m, &mut hb, 5, Duration::from_secs(3), recovered).await;

    // Vanish: silent, then a boot-up message and pre-operational again.
    let drive = bench.faults().drive.clone().unwrap();
    drive.vanish(Duration::from_millis(400));
    let mut hb = HeartbeatConsumer::new();
    hb.watch(node(1), Duration::from_millis(200), m.now());
    let boot_up = HeartbeatEvent::BootUp(node(1));
    heartbeat_timeout_then(&mut m, &mut hb, 1, Duration::from_secs(4), boot_up).await;
    let after = m.collect(Duration::from_millis(150)).await;
    let hb1 = after.iter().find(|(f, _)| id_of(f) == 0x701).unwrap();
    assert_eq!(
        Heartbeat::decode(&hb1.0).unwrap().state,
        NmtState::PreOperational
    );
    assert_eq!(drive.counts().reboots, 1);
    bench.shutdown().await;
}

/// RPDO1 (controlword, target torque ‰, mode) for node 1.
fn rpdo1(controlword: u16, torque_permille: i16) -> CanFrame {
    let m = PdoMapping::from_raw(&cia402::DEFAULT_RPDO1).unwrap();
    let cmd = cia402::DriveCommand {
        controlword,
        target_torque: torque_permille,
        target_velocity: 0,
        mode: cia402::Mode::CyclicSyncTorque.code(),
    };
    m.pack_frame(0x201, &cmd.raw_values(&m).unwrap()).unwrap()
}

/// The drive's state by its last TPDO1 among `frames`.
fn drive_state(frames: &[CanFrame]) -> DriveState {
    DriveState::from_statusword(statusword(frames).unwrap()).unwrap()
}

fn statusword(frames: &[CanFrame]) -> Option<u16> {
    let m = PdoMapping::from_raw(&cia402::DEFAULT_TPDO1).unwrap();
    let f = frames.iter().rev().find(|f| id_of(f) == 0x181)?;
    let mut fb = DriveFeedback::default();
    fb.apply(&m, &m.unpack(f).ok()?);
    Some(fb.statusword)
}

/// NMT start, then "shutdown" and "enable operation" in RPDO1 with 100 ‰ of the rated 2 N·m:
/// returns once the plant sees 0.2 N·m.
async fn start_and_enable_with_100_permille(bench: &VirtualBench, m: &mut Master) {
    m.nmt_start_all().await;
    enable_with_100_permille(
        bench,
        m,
        &[cw::SHUTDOWN, cw::ENABLE_OPERATION],
        "enabled with 0.2 N·m",
    )
    .await;
}

/// Sends each controlword in `words` for 4 SYNCs in RPDO1 with 100 ‰ of the rated 2 N·m;
/// returns once the plant sees 0.2 N·m (else fails with `what`).
async fn enable_with_100_permille(bench: &VirtualBench, m: &mut Master, words: &[u16], what: &str) {
    for &word in words {
        syncs_5ms(m, 4, 20, &[rpdo1(word, 100)]).await;
    }
    bench
        .wait_until(Duration::from_secs(3), |s| s.commanded_torque_nm == 0.2)
        .await
        .expect(what);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drive_applies_no_torque_before_operation_enabled_and_stops_on_quick_stop() {
    let (bench, mut m) = start().await;
    m.nmt_start_all().await;
    let mut truth = bench.subscribe();
    // 250 ‰ of 2 N·m commanded while the controlword says "disable voltage", then
    // "shutdown" and "switch on": no torque reaches the plant.
    for word in [cw::DISABLE_VOLTAGE, cw::SHUTDOWN, cw::SWITCH_ON] {
        truth.borrow_and_update();
        let frames = syncs_5ms(&mut m, 20, 50, &[rpdo1(word, 250)]).await;
        let s = *truth.borrow();
        assert_eq!(s.commanded_torque_nm, 0.0, "cw {word:#x}");
        assert_eq!(s.motor_torque_nm, 0.0, "cw {word:#x}");
        assert_ne!(s.drive_state, Some(DriveState::OperationEnabled));
        let sw = statusword(&frames).unwrap();
        assert_ne!(
            DriveState::from_statusword(sw).unwrap(),
            DriveState::OperationEnabled
        );
    }
    // The master's state machine brings it to "operation enabled": now the torque applies.
    let mut master = cia402::Master::new(Goal::OperationEnabled);
    let mut word = cw::SWITCH_ON;
    for _ in 0..20 {
        let frames = syncs_5ms(&mut m, 2, 20, &[rpdo1(word, 250)]).await;
        let sw = statusword(&frames).unwrap();
        if DriveState::from_statusword(sw).unwrap() == DriveState::OperationEnabled {
            break;
        }
        word = master.next(sw).unwrap();
    }
    let s = bench
        .wait_until(Duration::from_secs(3), |s| {
            s.drive_state == Some(DriveState::OperationEnabled) && s.motor_torque_nm > 0.45
        })
        .await
        .expect("torque applied in operation enabled");
    assert_eq!(s.commanded_torque_nm, 0.5);
    // Spin up for a while (0.5 N·m against ~0.06 N·m of friction, J = 0.5 kg·m²).
    syncs_5ms(&mut m, 60, 0, &[rpdo1(cw::ENABLE_OPERATION, 250)]).await;
    let spinning = bench.true_state();
    assert!(spinning.omega_rad_s > 0.05, "{spinning:?}");

    // Quick stop: the drive brakes against the rate (never drives it), then cuts the torque.
    let mut braking = 0;
    let mut seen_quick_stop = false;
    let mut rx = bench.subscribe();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    let mut stopped = None;
    while tokio::time::Instant::now() < deadline {
        syncs_5ms(&mut m, 1, 0, &[rpdo1(cw::QUICK_STOP, 250)]).await;
        let s = *rx.borrow_and_update();
        if s.drive_state == Some(DriveState::QuickStopActive) {
            seen_quick_stop = true;
        }
        if seen_quick_stop {
            assert!(
                s.commanded_torque_nm * s.omega_rad_s <= 0.0,
                "quick stop never drives the table: {s:?}"
            );
            if s.commanded_torque_nm != 0.0 {
                braking += 1;
            }
        }
        if s.drive_state == Some(DriveState::SwitchOnDisabled) && s.motor_torque_nm.abs() < 1e-3 {
            stopped = Some(s);
            break;
        }
    }
    let s = stopped.expect("the quick stop ended with no torque");
    assert!(
        seen_quick_stop && braking > 0,
        "it braked ({braking} samples)"
    );
    assert_eq!(s.commanded_torque_nm, 0.0);
    assert!(s.omega_rad_s.abs() < 0.05, "{s:?}");
    // The commanded 250 ‰ is still in the RPDOs, and still not applied.
    syncs_5ms(&mut m, 20, 20, &[rpdo1(cw::QUICK_STOP, 250)]).await;
    assert_eq!(bench.true_state().commanded_torque_nm, 0.0);
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_fault_sends_emcy_cuts_the_torque_and_resets_only_once_cleared() {
    let (bench, mut m) = start().await;
    start_and_enable_with_100_permille(&bench, &mut m).await;
    let drive = bench.faults().drive.clone().unwrap();
    drive.raise_fault(0x2310).unwrap();
    let f = m
        .wait_for(Duration::from_secs(3), |f| id_of(f) == 0x081)
        .await
        .expect("EMCY");
    let e = Emcy::decode(&f).unwrap();
    assert_eq!((e.node, e.error_code), (node(1), 0x2310));
    assert_ne!(e.error_register & 1, 0);
    let frames = syncs_5ms(&mut m, 5, 50, &[rpdo1(cw::ENABLE_OPERATION, 100)]).await;
    assert_eq!(drive_state(&frames), DriveState::Fault);
    let s = bench.true_state();
    assert_eq!(s.commanded_torque_nm, 0.0);
    assert_eq!(sdo_read(&mut m, 1, 0x1001, 0).await.unwrap() & 1, 1);
    // A fault reset while the fault is present is refused.
    for word in [0, cw::FAULT_RESET] {
        syncs_5ms(&mut m, 3, 30, &[rpdo1(word, 100)]).await;
    }
    let frames = syncs_5ms(&mut m, 2, 30, &[]).await;
    assert_eq!(drive_state(&frames), DriveState::Fault);
    assert_eq!(sdo_read(&mut m, 1, 0x603F, 0).await.unwrap(), 0x2310);
    // Cleared: the drive stays in fault (0x1001 and 0x603F keep the fault, no EMCY yet) until
    // the master resets it; then EMCY 0000 with the error register 0.
    drive.clear_fault().unwrap();
    let heard = m.collect(Duration::from_millis(200)).await;
    assert_eq!(
        count(&heard.iter().map(|(f, _)| *f).collect::<Vec<_>>(), 0x081),
        0
    );
    assert_eq!(sdo_read(&mut m, 1, 0x1001, 0).await.unwrap(), 0x03);
    assert_eq!(sdo_read(&mut m, 1, 0x603F, 0).await.unwrap(), 0x2310);
    let mut reset_frames = Vec::new();
    for word in [0, cw::FAULT_RESET] {
        reset_frames.extend(syncs_5ms(&mut m, 3, 30, &[rpdo1(word, 100)]).await);
    }
    let emcy = drive_emcys(&reset_frames);
    assert_eq!(emcy.len(), 1, "{emcy:?}");
    assert_eq!((emcy[0].error_code, emcy[0].error_register), (0, 0));
    let frames = syncs_5ms(&mut m, 2, 30, &[]).await;
    assert_eq!(drive_state(&frames), DriveState::SwitchOnDisabled);
    assert_eq!(sdo_read(&mut m, 1, 0x1001, 0).await.unwrap(), 0);
    assert_eq!(sdo_read(&mut m, 1, 0x603F, 0).await.unwrap(), 0);
    assert_eq!(drive.counts().emcy_sent, 2);
    bench.shutdown().await;
}

/// RPDO2 (controlword, target velocity) for node 1.
fn rpdo2(controlword: u16, velocity: i32) -> CanFrame {
    let m = PdoMapping::from_raw(&cia402::DEFAULT_RPDO2).unwrap();
    let cmd = cia402::DriveCommand {
        controlword,
        target_torque: 0,
        target_velocity: velocity,
        mode: 0,
    };
    m.pack_frame(0x301, &cmd.raw_values(&m).unwrap()).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn in_csv_mode_the_drive_closes_its_velocity_loop_on_the_plant() {
    let (bench, mut m) = start().await;
    m.nmt_start_all().await;
    m.collect(Duration::from_millis(50)).await;
    // Mode 9 over SDO, then enable with RPDO2 carrying 0.2 rad/s (200 mrad/s).
    sdo_write(&mut m, 1, 0x6060, 0, &[9]).await.unwrap();
    assert_eq!(sdo_read(&mut m, 1, 0x6061, 0).await.unwrap(), 9);
    for word in [cw::SHUTDOWN, cw::ENABLE_OPERATION] {
        syncs_5ms(&mut m, 4, 10, &[rpdo2(word, 200)]).await;
    }
    bench
        .wait_until(Duration::from_secs(8), |s| {
            (s.omega_rad_s - 0.2).abs() < 0.005
        })
        .await
        .unwrap_or_else(|| {
            panic!(
                "the velocity loop reaches 0.2 rad/s: {:?}",
                bench.true_state()
            )
        });
    // Settled (the default gains damp the loop at 0.8): it stays there.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let s = bench.true_state();
    assert!((s.omega_rad_s - 0.2).abs() < 0.01, "{s:?}");
    assert_eq!(s.drive_state, Some(DriveState::OperationEnabled));
    // TPDO2 reports the velocity in the drive's units (1000 per rad/s).
    let frames = syncs_5ms(&mut m, 3, 30, &[rpdo2(cw::ENABLE_OPERATION, 200)]).await;
    let t2 = PdoMapping::from_raw(&cia402::DEFAULT_TPDO2).unwrap();
    let f = frames.iter().rev().find(|f| id_of(f) == 0x281).unwrap();
    let mut fb = DriveFeedback::default();
    fb.apply(&t2, &t2.unpack(f).unwrap());
    assert!(
        (fb.velocity - 200).abs() <= 10,
        "velocity actual {}",
        fb.velocity
    );
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_encoder_on_its_cyclic_timer_sends_without_sync_and_follows_0x6200() {
    let profile = common::profile(
        "[can]\nbus = \"memory\"\n[can.encoder]\nnode = 5\ntransmission = 255\ncyclic_timer_ms = 10\nheartbeat_ms = 0\n",
    );
    let (bench, mut m) = start_on_memory("test", profile).await;
    m.nmt_start_all().await;
    let heard: Vec<CanFrame> = m.frames(Duration::from_millis(500)).await;
    let n = count(&heard, 0x185);
    // 50 due in 500 ms; a loaded machine may skip some ticks, never add any.
    assert!((5..=52).contains(&n), "{n} timer PDOs in 500 ms");
    // Timer off (0x6200 = 0): silence.
    sdo_write(&mut m, 5, 0x6200, 0, &0u16.to_le_bytes())
        .await
        .unwrap();
    m.collect(Duration::from_millis(30)).await;
    let heard: Vec<CanFrame> = m.frames(Duration::from_millis(300)).await;
    assert_eq!(count(&heard, 0x185), 0);
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_drive_goes_silent_but_obeys_and_a_vanished_one_applies_no_torque() {
    let (bench, mut m) = start().await;
    start_and_enable_with_100_permille(&bench, &mut m).await;
    let drive = bench.faults().drive.clone().unwrap();
    // Stalled: no heartbeat, no TPDO, yet the torque stays on (the dangerous case the service
    // must catch by its heartbeat timeout) and a quick stop in the RPDO still works.
    drive.stall(Duration::from_millis(800));
    let frames = syncs_5ms(&mut m, 40, 0, &[rpdo1(cw::ENABLE_OPERATION, 100)]).await;
    for id in [0x181, 0x281, 0x701] {
        assert_eq!(count(&frames, id), 0, "{id:#x} while stalled");
    }
    assert_eq!(bench.true_state().commanded_torque_nm, 0.2);
    syncs_5ms(&mut m, 4, 0, &[rpdo1(cw::QUICK_STOP, 100)]).await;
    let s = bench
        .wait_until(Duration::from_secs(5), |s| {
            s.drive_state == Some(DriveState::SwitchOnDisabled) && s.commanded_torque_nm == 0.0
        })
        .await
        .expect("the quick stop acts while the drive is silent");
    assert!(s.omega_rad_s.abs() < 0.05);
    // Enabled again, then vanished: the power is gone, and so is the torque.
    enable_with_100_permille(
        &bench,
        &mut m,
        &[cw::DISABLE_VOLTAGE, cw::SHUTDOWN, cw::ENABLE_OPERATION],
        "enabled again after the stall",
    )
    .await;
    drive.vanish(Duration::from_millis(300));
    let s = bench
        .wait_until(Duration::from_secs(3), |s| s.drive_state.is_none())
        .await
        .expect("vanished");
    assert_eq!(s.commanded_torque_nm, 0.0);
    let back = bench
        .wait_until(Duration::from_secs(3), |s| s.drive_state.is_some())
        .await
        .expect("back");
    assert_eq!(back.drive_state, Some(DriveState::SwitchOnDisabled));
    assert_eq!(back.commanded_torque_nm, 0.0);
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nmt_reset_node_boots_again_with_the_profiles_parameters() {
    let (bench, mut m) = start().await;
    m.collect(Duration::from_millis(50)).await;
    sdo_write(&mut m, 5, 0x1017, 0, &20u16.to_le_bytes())
        .await
        .unwrap();
    sdo_write(&mut m, 5, 0x6200, 0, &7u16.to_le_bytes())
        .await
        .unwrap();
    m.send(0x000, &[0x81, 5]).await;
    let f = m
        .wait_for(Duration::from_secs(3), |f| {
            id_of(f) == 0x705 && f.data() == [0]
        })
        .await
        .expect("boot-up message after reset node");
    assert_eq!(f.data(), [NmtState::BootUp.code()]);
    assert_eq!(sdo_read(&mut m, 5, 0x1017, 0).await.unwrap(), 50);
    assert_eq!(sdo_read(&mut m, 5, 0x6200, 0).await.unwrap(), 0);
    assert_eq!(bench.faults().encoder.as_ref().unwrap().counts().reboots, 1);
    // The others did not hear a command for them.
    assert_eq!(bench.faults().drive.as_ref().unwrap().counts().reboots, 0);
    bench.shutdown().await;
}

/// The master's heartbeat (node 127, operational).
fn master_heartbeat() -> CanFrame {
    common::frame(0x77F, &[0x05])
}

/// The drive watches node 127's heartbeat within 300 ms (0x1016) and takes `option` (0x6007)
/// when it stops. Runs the table up at 100 per mille with heartbeats every 100 ms, then the
/// master dies (no heartbeat, SYNC or RPDO): returns the time from its last heartbeat to the
/// drive leaving operation enabled, the state it went to, the rate then, and what the master's
/// port heard meanwhile.
async fn master_dies(option: i16) -> (VirtualBench, Master, Duration, DriveState, f64) {
    let (bench, mut m) = start().await;
    sdo_write(&mut m, 1, 0x1016, 1, &0x007F_012Cu32.to_le_bytes())
        .await
        .unwrap();
    sdo_write(&mut m, 1, 0x6007, 0, &option.to_le_bytes())
        .await
        .unwrap();
    assert_eq!(sdo_read(&mut m, 1, 0x1016, 1).await.unwrap(), 0x007F_012C);
    m.send(0x77F, &[0x05]).await;
    start_and_enable_with_100_permille(&bench, &mut m).await;
    // 1 s at 100 per mille, SYNC every 5 ms, heartbeat every 100 ms.
    m.syncs(200, Duration::from_millis(5), Duration::ZERO, |k| {
        let mut v = vec![rpdo1(cw::ENABLE_OPERATION, 100)];
        if k % 20 == 0 {
            v.push(master_heartbeat());
        }
        v
    })
    .await;
    m.send(0x77F, &[0x05]).await;
    let last = tokio::time::Instant::now();
    let omega = bench.true_state().omega_rad_s;
    assert!(omega > 0.1, "the table turns: {omega} rad/s");
    assert_eq!(
        bench.true_state().drive_state,
        Some(DriveState::OperationEnabled)
    );
    let s = bench
        .wait_until(Duration::from_secs(2), |s| {
            s.drive_state != Some(DriveState::OperationEnabled)
        })
        .await
        .expect("the drive leaves operation enabled");
    let after = last.elapsed();
    (bench, m, after, s.drive_state.unwrap(), s.omega_rad_s)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_master_heartbeat_lost_the_drive_quick_stops_within_the_consumer_time() {
    let (bench, mut m, after, state, omega) = master_dies(3).await;
    println!("option 3: left operation enabled {after:?} after the last heartbeat, {omega} rad/s");
    assert!(
        after >= Duration::from_millis(280) && after <= Duration::from_millis(340),
        "0x1016 is 300 ms: {after:?}"
    );
    assert_eq!(state, DriveState::QuickStopActive);
    // The drive's own quick stop brings the table to rest, with no master on the bus.
    let t0 = tokio::time::Instant::now();
    let s = bench
        .wait_until(Duration::from_secs(3), |s| s.omega_rad_s.abs() <= 0.005)
        .await
        .expect("the table comes to rest");
    println!("at rest {:?} later", t0.elapsed());
    let s2 = bench
        .wait_until(Duration::from_secs(1), |s| {
            s.drive_state == Some(DriveState::SwitchOnDisabled)
        })
        .await
        .expect("quick stop done: switch on disabled");
    assert_eq!(s2.commanded_torque_nm, 0.0);
    assert!(s.omega_rad_s.abs() <= 0.005);
    let heard: Vec<CanFrame> = m.frames(Duration::from_millis(50)).await;
    let emcy = drive_emcys(&heard);
    assert_eq!(
        emcy.iter()
            .map(|e| (e.error_code, e.error_register))
            .collect::<Vec<_>>(),
        [(0x8130, 0x11)]
    );
    // The heartbeat back: EMCY 0000, the error register clear.
    m.send(0x77F, &[0x05]).await;
    let f = m
        .wait_for(Duration::from_secs(1), |f| id_of(f) == 0x081)
        .await
        .expect("EMCY reset");
    let e = Emcy::decode(&f).unwrap();
    assert_eq!((e.error_code, e.error_register), (0, 0));
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_master_heartbeat_lost_the_drive_faults_or_disables_as_0x6007_says() {
    for (option, expected) in [(1, DriveState::Fault), (2, DriveState::SwitchOnDisabled)] {
        let (bench, mut m, after, state, omega) = master_dies(option).await;
        println!("option {option}: {state:?} {after:?} after the last heartbeat, {omega} rad/s");
        assert!(
            after >= Duration::from_millis(280) && after <= Duration::from_millis(340),
            "option {option}: {after:?}"
        );
        // Fault: through fault reaction active to fault.
        let s = bench
            .wait_until(Duration::from_secs(1), |s| s.drive_state == Some(expected))
            .await
            .unwrap_or_else(|| panic!("option {option}: {expected:?}"));
        assert_eq!(s.commanded_torque_nm, 0.0);
        // No torque: the table coasts down on its friction.
        let later = bench
            .wait_until(Duration::from_secs(3), |s| s.omega_rad_s < omega - 0.05)
            .await
            .unwrap_or_else(|| panic!("option {option}: the table decelerates"));
        assert_eq!(later.commanded_torque_nm, 0.0);
        if option == 1 {
            assert_eq!(sdo_read(&mut m, 1, 0x603F, 0).await.unwrap(), 0x8130);
            assert_eq!(sdo_read(&mut m, 1, 0x1001, 0).await.unwrap(), 0x11);
        }
        bench.shutdown().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rpdos_that_stop_past_their_deadline_quick_stop_the_drive() {
    let (bench, mut m) = start().await;
    sdo_write(&mut m, 1, 0x1400, 5, &50u16.to_le_bytes())
        .await
        .unwrap();
    sdo_write(&mut m, 1, 0x6007, 0, &3i16.to_le_bytes())
        .await
        .unwrap();
    start_and_enable_with_100_permille(&bench, &mut m).await;
    syncs_5ms(&mut m, 100, 0, &[rpdo1(cw::ENABLE_OPERATION, 100)]).await;
    let last = tokio::time::Instant::now();
    // SYNCs go on; the RPDOs stop.
    let frames = syncs_5ms(&mut m, 30, 0, &[]).await;
    let s = bench.true_state();
    assert_ne!(s.drive_state, Some(DriveState::OperationEnabled));
    let emcy = drive_emcys(&frames);
    assert_eq!(emcy.len(), 1, "{emcy:?}");
    assert_eq!(emcy[0].error_code, 0x8250);
    // When it stopped: the first TPDO1 without operation enabled, 5 ms apart.
    let m1 = PdoMapping::from_raw(&cia402::DEFAULT_TPDO1).unwrap();
    let first = frames
        .iter()
        .filter(|f| id_of(f) == 0x181)
        .position(|f| {
            let mut fb = DriveFeedback::default();
            fb.apply(&m1, &m1.unpack(f).unwrap());
            DriveState::from_statusword(fb.statusword).unwrap() != DriveState::OperationEnabled
        })
        .expect("a TPDO1 out of operation enabled");
    let at_ms = first * 5;
    println!(
        "quick stop {at_ms} ms (+-5) after the last RPDO; {:?} since",
        last.elapsed()
    );
    assert!((40..=80).contains(&at_ms), "deadline 50 ms: {at_ms} ms");
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_encoders_preset_code_sequence_and_range_objects_act_on_the_position() {
    let (bench, mut m) = start().await;
    // 2^24 units per turn over the 2^32 counter: 0x6002 reads 0 (2^32 does not fit in 32 bits).
    assert_eq!(sdo_read(&mut m, 5, 0x6002, 0).await.unwrap(), 0);
    assert_eq!(sdo_read(&mut m, 5, 0x6001, 0).await.unwrap(), 1 << 24);
    assert_eq!(sdo_read(&mut m, 5, 0x6501, 0).await.unwrap(), 1 << 24);
    assert_eq!(sdo_read(&mut m, 5, 0x6502, 0).await.unwrap(), 256);
    assert_eq!(sdo_read(&mut m, 5, 0x6000, 0).await.unwrap(), 0x0004);
    assert_eq!(sdo_read(&mut m, 5, 0x6030, 0).await.unwrap(), 1);
    assert_eq!(sdo_read(&mut m, 5, 0x6509, 0).await.unwrap(), 0);
    // The table is at rest: the position holds within the encoder's noise (a few units).
    let near = |a: u32, b: u32, tol: u32| (a.wrapping_sub(b) as i32).unsigned_abs() <= tol;
    let p0 = sdo_read(&mut m, 5, 0x6004, 0).await.unwrap();
    // Preset: the position reads the preset now, and 0x6509 holds the shift.
    sdo_write(&mut m, 5, 0x6003, 0, &1000u32.to_le_bytes())
        .await
        .unwrap();
    let p1 = sdo_read(&mut m, 5, 0x6004, 0).await.unwrap();
    assert!(near(p1, 1000, 50), "preset 1000, position {p1}");
    let offset = sdo_read(&mut m, 5, 0x6509, 0).await.unwrap() as i32;
    assert!(
        near(p0.wrapping_add(offset as u32), 1000, 50),
        "p0 {p0} + offset {offset}"
    );
    // Code sequence (0x6000 bit 0): the count runs the other way: position = offset − count.
    sdo_write(&mut m, 5, 0x6000, 0, &0x0005u16.to_le_bytes())
        .await
        .unwrap();
    assert_eq!(sdo_read(&mut m, 5, 0x6500, 0).await.unwrap(), 0x0005);
    let p2 = sdo_read(&mut m, 5, 0x6004, 0).await.unwrap();
    let want = 1000u32.wrapping_sub(p0.wrapping_mul(2));
    assert!(near(p2, want, 100), "offset - count = {want}, read {p2}");
    let e = sdo_write(&mut m, 5, 0x6000, 0, &0x0002u16.to_le_bytes())
        .await
        .unwrap_err();
    assert!(e.contains("0x06090030"), "bits other than 0 and 2: {e}");
    // A range of 100000 units: the position wraps below it; a preset beyond it is refused.
    sdo_write(&mut m, 5, 0x6002, 0, &100_000u32.to_le_bytes())
        .await
        .unwrap();
    assert!(sdo_read(&mut m, 5, 0x6004, 0).await.unwrap() < 100_000);
    let e = sdo_write(&mut m, 5, 0x6003, 0, &100_000u32.to_le_bytes())
        .await
        .unwrap_err();
    assert!(e.contains("0x06090031"), "{e}");
    assert_eq!(
        sdo_read(&mut m, 5, 0x6002, 0).await.unwrap(),
        100_000,
        "the range as written"
    );
    let e = sdo_write(&mut m, 5, 0x6002, 0, &1u32.to_le_bytes())
        .await
        .unwrap_err();
    assert!(e.contains("0x06090032"), "{e}");
    bench.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_synchronous_rpdo_takes_effect_at_the_next_sync_an_event_one_at_once() {
    let (bench, mut m) = start().await;
    m.nmt_start_all().await;
    let state = |sw: u32| DriveState::from_statusword(sw as u16).unwrap();
    // Type 255 (the default): applied when received.
    assert_eq!(sdo_read(&mut m, 1, 0x1400, 2).await.unwrap(), 255);
    m.tx.send(rpdo1(cw::SHUTDOWN, 0)).await.unwrap();
    m.collect(Duration::from_millis(30)).await;
    let sw = sdo_read(&mut m, 1, 0x6041, 0).await.unwrap();
    assert_eq!(state(sw), DriveState::ReadyToSwitchOn, "{sw:#06x}");
    // Type 1: held until the next SYNC.
    sdo_write(&mut m, 1, 0x1400, 2, &[1]).await.unwrap();
    m.tx.send(rpdo1(cw::SWITCH_ON, 0)).await.unwrap();
    m.collect(Duration::from_millis(50)).await;
    let sw = sdo_read(&mut m, 1, 0x6041, 0).await.unwrap();
    assert_eq!(
        state(sw),
        DriveState::ReadyToSwitchOn,
        "not before the SYNC: {sw:#06x}"
    );
    m.send(0x080, &[]).await;
    m.collect(Duration::from_millis(30)).await;
    let sw = sdo_read(&mut m, 1, 0x6041, 0).await.unwrap();
    assert_eq!(state(sw), DriveState::SwitchedOn, "at the SYNC: {sw:#06x}");
    // Of two RPDOs before one SYNC, the last one counts.
    m.tx.send(rpdo1(cw::ENABLE_OPERATION, 0)).await.unwrap();
    m.tx.send(rpdo1(cw::SHUTDOWN, 0)).await.unwrap();
    m.collect(Duration::from_millis(30)).await;
    m.send(0x080, &[]).await;
    m.collect(Duration::from_millis(30)).await;
    let sw = sdo_read(&mut m, 1, 0x6041, 0).await.unwrap();
    assert_eq!(state(sw), DriveState::ReadyToSwitchOn, "{sw:#06x}");
    bench.shutdown().await;
}

/// 0x1019 (CiA 301 synchronous counter overflow value): 0 or 2..=240 is stored, 1 (reserved)
/// and 241 are refused; a node set to count takes SYNCs with their counter byte.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sync_counter_overflow_value_is_checked_and_counted_syncs_are_answered() {
    let (bench, mut m) = start().await;
    assert_eq!(sdo_read(&mut m, 5, 0x1019, 0).await.unwrap(), 0);
    for bad in [1u8, 241] {
        let e = sdo_write(&mut m, 5, 0x1019, 0, &[bad]).await.unwrap_err();
        assert!(
            e.to_lowercase().contains("abort") || e.contains("0609"),
            "{bad}: {e}"
        );
    }
    sdo_write(&mut m, 5, 0x1019, 0, &[8]).await.unwrap();
    assert_eq!(sdo_read(&mut m, 5, 0x1019, 0).await.unwrap(), 8);
    m.nmt_start_all().await;
    m.collect(Duration::from_millis(50)).await;
    let mut heard = Vec::new();
    for k in 0..20u8 {
        m.send(0x080, &[k % 8 + 1]).await;
        heard.extend(m.frames(Duration::from_millis(5)).await);
    }
    heard.extend(m.frames(Duration::from_millis(100)).await);
    let n = count(&heard, 0x185);
    assert!(
        (18..=20).contains(&n),
        "{n} encoder TPDOs for 20 counted SYNCs"
    );
    bench.shutdown().await;
}

/// SYNCs faster than the physics steps (about three per 1 ms step): every SYNC gets readings of
/// its own instant, with a new draw of the sensors' noise. Before, the accelerometer sent the
/// latest physics step's sample, so two SYNCs in one step repeated a reading (43 stuck
/// samples per accelerometer in 30 s at rest, on the live service). At rest the readings are
/// the accelerometers' bias plus their white noise (sigma 3e-5 g) and the encoder's count
/// plus its random error (sigma 1.5e-6 rad, LSB 3.7e-7 rad).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn syncs_faster_than_the_physics_each_get_a_reading_of_their_own() {
    let (bench, mut m) = start().await;
    // SYNCs before the physics' first step find no truth, and a node then sends 0 g (twice
    // in a row is a repeat this test is not about): start once the physics runs.
    let first = std::time::Instant::now();
    while bench.truth().newest().is_none() && first.elapsed() < Duration::from_secs(5) {
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    assert!(bench.truth().newest().is_some(), "no physics step in 5 s");
    m.nmt_start_all().await;
    let n = 600;
    let frames = m
        .syncs(
            n,
            Duration::from_micros(300),
            Duration::from_millis(200),
            |_| vec![],
        )
        .await;
    let accel = accel6();
    let readings: Vec<(f64, f64)> = frames
        .iter()
        .filter(|f| id_of(f) == 0x186)
        .map(|f| {
            let a = accel.decode(f).unwrap().unwrap();
            (a.tangential, a.centripetal)
        })
        .collect();
    assert!(readings.len() >= n * 9 / 10, "{} readings", readings.len());
    let repeats: Vec<(usize, (f64, f64))> = readings
        .windows(2)
        .enumerate()
        .filter(|(_, w)| w[0] == w[1])
        .map(|(i, w)| (i, w[0]))
        .collect();
    assert!(
        repeats.is_empty(),
        "repeated accelerometer readings (index, value) of {}: {repeats:?}",
        readings.len()
    );
    let sd = |x: &[f64]| {
        let m = x.iter().sum::<f64>() / x.len() as f64;
        (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64).sqrt()
    };
    let tan: Vec<f64> = readings.iter().map(|r| r.0).collect();
    let cen: Vec<f64> = readings.iter().map(|r| r.1).collect();
    for (what, x) in [("tangential", &tan), ("centripetal", &cen)] {
        let s = sd(x);
        assert!((2.4e-5..3.6e-5).contains(&s), "{what}: sd {s} g, law 3e-5");
    }
    let enc = encoder5();
    let angles: Vec<f64> = frames
        .iter()
        .filter(|f| id_of(f) == 0x185)
        .map(|f| {
            let r = enc.decode(f).unwrap().unwrap();
            let a = ratebench_canopen::cia406::position_to_angle(r.position, 1 << 24);
            (a + 1.0).rem_euclid(std::f64::consts::TAU) - 1.0
        })
        .collect();
    assert!(
        angles.len() >= n * 9 / 10,
        "{} encoder readings",
        angles.len()
    );
    let s = sd(&angles);
    assert!(
        (1.2e-6..1.9e-6).contains(&s),
        "encoder: sd {s} rad, law 1.5e-6"
    );
}
