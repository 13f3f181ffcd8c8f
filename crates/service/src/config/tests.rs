//! The `[service]` checks: every bad value refused with its key, the defaults valid.

use super::*;

pub(crate) const BENCH: &str = r#"
[bench]
radius_m = 0.15
sample_rate_hz = 1000
window_s = 0.01

[channels.gyro]
unit = "rad/s"
sigma = 1e-4

[channels.encoder]
sigma = 1e-5
"#;

fn settings(service: &str) -> Result<Settings, ConfigError> {
    let text = format!("{BENCH}\n[service]\n{service}");
    let bench = BenchConfig::from_toml(&text, "bench.toml", Path::new("/cfg"))?;
    Settings::from_bench(bench)
}

fn bad_key(service: &str) -> (String, String) {
    match settings(service) {
        Err(ConfigError::Invalid { key, allowed, .. }) => (key, allowed),
        other => panic!("expected an invalid value for {service:?}, got {other:?}"),
    }
}

#[test]
fn defaults_are_valid_and_loopback() {
    let s = settings("").unwrap();
    assert_eq!(s.listen.to_string(), DEFAULT_LISTEN);
    assert_eq!(s.rated_torque_mnm, 2000);
    assert_eq!(s.service.control.rate_hz, 1000.0);
}

#[test]
fn bad_values_name_their_key() {
    let cases = [
        (
            "[service.control]\nrate_hz = 500",
            "service.control.rate_hz",
        ),
        (
            "[service.control]\nrate_hz = 20000",
            "service.control.rate_hz",
        ),
        (
            "[service.control]\ntiming = \"tokio\"\nrate_hz = 2000",
            "service.control.rate_hz",
        ),
        (
            "[service.control]\nrealtime_priority = 100",
            "service.control.realtime_priority",
        ),
        (
            "[service.control]\ntiming = \"tokio\"\nrealtime_priority = 10",
            "service.control.realtime_priority",
        ),
        (
            "[service.control]\nmax_torque_nm = -1",
            "service.control.max_torque_nm",
        ),
        (
            "[service.control]\ntrip_rate_rad_s = 5",
            "service.control.trip_rate_rad_s",
        ),
        (
            "[service.estimator]\nmethod = \"best\"",
            "service.estimator.method",
        ),
        (
            "[service.estimator]\nrate_hz = 0",
            "service.estimator.rate_hz",
        ),
        ("[service.drive]\nnode = 0", "service.drive.node"),
        ("[service.drive]\nnode = 200", "service.drive.node"),
        (
            "[service.drive]\nrpdo1 = [0x60400011, 0x60710070]",
            "service.drive.rpdo1",
        ),
        ("listen = \"localhost\"", "service.listen"),
        ("listen = \"0.0.0.0:9187\"", "service.token"),
        ("token = \"short\"", "service.token"),
        (
            "[service.channel_timeout_s]\ngyro = 0",
            "service.channel_timeout_s.gyro",
        ),
        (
            "[[service.serial]]\npath = \"/dev/x\"\nchannels = { gyro = \"gyro_z\", tangential = \"accel_x\" }",
            "service.serial[0].channels.tangential",
        ),
        (
            "[service.can]\nsync_rate_hz = 5000",
            "service.can.sync_rate_hz",
        ),
        (
            "[service.can]\nencoder = { node = 1 }",
            "service.can.encoder.node",
        ),
        (
            "[service.can]\nsync_counter = 1",
            "service.can.sync_counter",
        ),
        (
            "[service.estimator]\nwindow_lag_s = -0.001",
            "service.estimator.window_lag_s",
        ),
        (
            "[service.estimator]\nwindow_lag_s = 1.5",
            "service.estimator.window_lag_s",
        ),
        (
            "[service.estimator]\nwindow_lag_s = nan",
            "service.estimator.window_lag_s",
        ),
        ("[service.can]\nlatency_s = 0.2", "service.can.latency_s"),
        (
            "[service.can]\nround_trip_margin_s = 5e-5",
            "service.can.round_trip_margin_s",
        ),
        (
            "[service.can]\nround_trip_margin_s = -0.001",
            "service.can.round_trip_margin_s",
        ),
        (
            "[service.can]\nround_trip_margin_s = 2.0",
            "service.can.round_trip_margin_s",
        ),
        (
            "[service.can]\nround_trip_margin_s = nan",
            "service.can.round_trip_margin_s",
        ),
        (
            "[service.can]\nencoder_round_trip_margin_s = 0.0",
            "service.can.encoder_round_trip_margin_s",
        ),
        (
            "[service.can]\nencoder_round_trip_margin_s = nan",
            "service.can.encoder_round_trip_margin_s",
        ),
        (
            "[service.can]\nencoder_time_u = \"round_trip\"\nstamp = \"receipt\"\nencoder = { node = 5 }",
            "service.can.encoder_time_u",
        ),
        ("[service.can]\nlatency_s = -1e-4", "service.can.latency_s"),
        (
            "[[service.serial]]\npath = \"/dev/x\"\nlatency_s = inf",
            "service.serial[0].latency_s",
        ),
        (
            "[service.can]\nsync_counter = 241",
            "service.can.sync_counter",
        ),
        (
            "[service.can]\ntpdo_sync = [{ cob_id = 0x185, every = 2, start = 1 }]",
            "service.can.tpdo_sync[0].cob_id",
        ),
        (
            "[service.can]\nsync_counter = 4\ntpdo_sync = [{ cob_id = 0x080, every = 1, start = 1 }]",
            "service.can.tpdo_sync[0].cob_id",
        ),
        (
            "[service.can]\nsync_counter = 4\ntpdo_sync = [{ cob_id = 0x185, every = 3, start = 1 }]",
            "service.can.tpdo_sync[0].every",
        ),
        (
            "[service.can]\nsync_counter = 4\ntpdo_sync = [{ cob_id = 0x185, every = 2, start = 5 }]",
            "service.can.tpdo_sync[0].start",
        ),
    ];
    for (text, key) in cases {
        assert_eq!(bad_key(text).0, key, "{text}");
    }
}

#[test]
fn unknown_keys_and_types_are_refused() {
    for text in [
        "lisen = \"127.0.0.1:1\"",
        "[service.control]\nkp = 1.0",
        "[service.drive]\nmode = \"csp\"",
    ] {
        match settings(text) {
            Err(ConfigError::Parse { message, .. }) => {
                assert!(message.contains("[service]"), "{message}")
            }
            other => panic!("{text}: expected a parse error, got {other:?}"),
        }
    }
}

#[test]
fn the_method_is_the_estimators_type() {
    assert_eq!(settings("").unwrap().service.estimator.method, Method::Ml);
    let s = settings("[service.estimator]\nmethod = \"kalman\"").unwrap();
    assert_eq!(s.service.estimator.method, Method::Kalman);
    let (_, allowed) = bad_key("[service.estimator]\nmethod = \"best\"");
    assert_eq!(allowed, "one of ml, ml-paper, mean, switching, ivw, kalman");
    // Not a string: the parser names the type.
    match settings("[service.estimator]\nmethod = 3") {
        Err(ConfigError::Parse { message, .. }) => {
            assert!(message.contains("[service]"), "{message}")
        }
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn off_loopback_with_a_token_is_accepted() {
    let s = settings("listen = \"0.0.0.0:0\"\ntoken = \"abcdefgh12\"").unwrap();
    assert!(!s.listen.ip().is_loopback());
}

#[test]
fn links_parse() {
    let s = settings(
        r#"
[[service.serial]]
path = "/dev/ttyUSB0"
format = "b"
gyro_output = "delta-angle"
gyro_angle_unit = "deg"

[service.can]
link = { transport = "slcan", path = "/dev/ttyACM0", bitrate = 500000 }
encoder = { node = 5 }
"#,
    )
    .unwrap();
    assert_eq!(s.service.serial[0].format, KvhFormat::B);
    let can = s.service.can.unwrap();
    assert_eq!(can.encoder.unwrap().node.get(), 5);
    assert!(matches!(
        can.link,
        Some(ratebench_link::CanLinkConfig::Slcan { .. })
    ));
}

#[test]
fn boot_up_settings_name_their_key() {
    // Nodes without the master's heartbeat: their consumer heartbeats would watch nothing.
    let (key, allowed) = bad_key("[service.can]\n[[service.can.node]]\nnode_id = 1");
    assert_eq!(key, "service.can.master");
    assert!(allowed.contains("node_id, period_ms"), "{allowed}");
    // A consumer time beyond 3 master periods.
    let (key, allowed) = bad_key(
        "[service.can]\nmaster = { node_id = 127, period_ms = 100 }\n\
         [[service.can.node]]\nnode_id = 1\nheartbeat_consumer_ms = 301",
    );
    assert_eq!(key, "service.can.node: node 1: heartbeat_consumer_ms");
    assert!(allowed.contains("101..=300 ms"), "{allowed}");
    // The master's own node-ID.
    let (key, _) = bad_key(
        "[service.can]\nmaster = { node_id = 1, period_ms = 100 }\n[[service.can.node]]\nnode_id = 1",
    );
    assert_eq!(key, "service.can.node: node 1: node_id");
    let (key, _) = bad_key("[service.can]\nmaster = { node_id = 127, period_ms = 0 }");
    assert_eq!(key, "service.can.master: period_ms");
    let (key, _) = bad_key("[service.can]\nsdo_timeout_ms = 0");
    assert_eq!(key, "service.can.sdo_timeout_ms");
    // A valid one parses into the setups.
    let s = settings(
        "[service.can]\nmaster = { node_id = 127, period_ms = 100 }\n\
         [[service.can.node]]\nnode_id = 1\nheartbeat_consumer_ms = 300\n\
         identity = { vendor_id = 0x1234 }",
    )
    .unwrap();
    let can = s.service.can.unwrap();
    assert_eq!(can.node[0].identity.vendor_id, Some(0x1234));
    assert_eq!(can.boot_options().sdo_timeout.as_millis(), 500);
}

#[test]
fn can_stamping_keys_reach_the_dispatcher() {
    let s = settings(
        "[service.can]\nsync_rate_hz = 500\nstamp = \"receipt\"\nsync_counter = 4\n\
         tpdo_sync = [{ cob_id = 0x185, every = 2, start = 1 }]",
    )
    .unwrap();
    let d = crate::links::CanDispatch::from_settings(&s).unwrap();
    assert_eq!(d.stamping.mode, crate::samples::CanStamp::Receipt);
    assert_eq!(d.stamping.counter_overflow, 4);
    assert_eq!(d.stamping.period_us, 2000);
    assert_eq!(
        d.stamping.tpdos,
        vec![crate::samples::TpdoSync {
            cob_id: 0x185,
            every: 2,
            start: 1
        }]
    );
    // By default: SYNC stamps, no counter.
    let d = crate::links::CanDispatch::from_settings(&settings("[service.can]").unwrap()).unwrap();
    assert_eq!(d.stamping.mode, crate::samples::CanStamp::Sync);
    assert_eq!(d.stamping.counter_overflow, 0);
    // The round-trip margin: 2 ms by default, in µs; 0 turns the check off.
    assert_eq!(d.stamping.round_trip_margin_us, Some(2000));
    let off = settings("[service.can]\nround_trip_margin_s = 0").unwrap();
    let d = crate::links::CanDispatch::from_settings(&off).unwrap();
    assert_eq!(d.stamping.round_trip_margin_us, None);
    assert!(d.stamping.tpdo_margins_us.is_empty());
    // The encoder's own margin, by its TPDO1's COB-ID (its node 5: 0x185).
    let e = settings("[service.can]\nencoder = { node = 5 }\nencoder_round_trip_margin_s = 0.001")
        .unwrap();
    let d = crate::links::CanDispatch::from_settings(&e).unwrap();
    assert_eq!(d.stamping.tpdo_margins_us, [(0x185, 1000)]);
    assert_eq!(d.stamping.round_trip_margin_us, Some(2000));
    // A recording made before the check: no margin at all.
    let d = d.with_round_trip_margin(None);
    assert!(d.stamping.tpdo_margins_us.is_empty());
    let m = settings("[service.can]\nround_trip_margin_s = 0.0035").unwrap();
    let d = crate::links::CanDispatch::from_settings(&m).unwrap();
    assert_eq!(d.stamping.round_trip_margin_us, Some(3500));
    // The encoder's own time uncertainty: off by default; "round_trip" for its TPDO1.
    assert_eq!(d.stamping.time_u_cob_id, None);
    let u =
        settings("[service.can]\nencoder = { node = 5 }\nencoder_time_u = \"round_trip\"").unwrap();
    let d = crate::links::CanDispatch::from_settings(&u).unwrap();
    assert_eq!(d.stamping.time_u_cob_id, Some(0x185));
    assert_eq!(d.stamping.learn, None);
    // A recording made before it: none.
    assert_eq!(
        d.with_time_u(EncoderTimeU::Off, &u).stamping.time_u_cob_id,
        None
    );
    // "learned": its TPDO1 too, with the prior from the channel (time_jitter_s 0 here, sigma
    // 1e-5 rad) and the round-trip model's constants.
    let l =
        settings("[service.can]\nencoder = { node = 5 }\nencoder_time_u = \"learned\"").unwrap();
    let d = crate::links::CanDispatch::from_settings(&l).unwrap();
    assert_eq!(d.stamping.time_u_cob_id, Some(0x185));
    let p = d.stamping.learn.expect("a prior");
    assert_eq!((p.shift, p.spread, p.jitter_us), (0.35, 0.27, 0.0));
    assert!((p.sigma_rad - 1e-5).abs() < 1e-18, "{p:?}");
    assert_eq!(
        d.with_time_u(EncoderTimeU::RoundTrip, &l).stamping.learn,
        None
    );
    let e = settings(
        "[service.can]\nencoder = { node = 5 }\nencoder_time_u = \"learned\"\nstamp = \"receipt\"",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("learned") && e.contains("stamped by its SYNC"),
        "{e}"
    );
    let e = settings("[service.can]\nencoder_time_u = \"always\"")
        .unwrap_err()
        .to_string();
    assert!(e.contains("always") && e.contains("round_trip"), "{e}");
    let e = settings("[service.can]\nencoder_time_u = \"round_trip\"")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("encoder_time_u") && e.contains("an encoder"),
        "{e}"
    );
    let e = settings("[service.can]\nstamp = \"later\"")
        .unwrap_err()
        .to_string();
    assert!(e.contains("later") && e.contains("sync"), "{e}");
}

#[test]
fn lag_and_latency_keys_reach_the_stampers() {
    let s = settings("").unwrap();
    assert_eq!(
        s.window_lag_us(),
        (DEFAULT_WINDOW_LAG_S * 1e6).round() as u64,
        "the default lag"
    );
    let s = settings(
        "[service.estimator]\nwindow_lag_s = 0.02\n[service.can]\nlatency_s = 0.00025\n\
         [[service.serial]]\npath = \"/dev/x\"\nlatency_s = 0.0005",
    )
    .unwrap();
    assert_eq!(s.window_lag_us(), 20_000);
    assert_eq!(s.service.serial[0].latency_s, 0.0005);
    let d = crate::links::CanDispatch::from_settings(&s).unwrap();
    assert_eq!(d.stamping.latency_us, 250);
}
