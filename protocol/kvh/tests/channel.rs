//! Field names and the channel map, from config text to values.

use ratebench_kvh::{Axis, ChannelMap, ChannelSample, Error, Field, Frame, Sequence, Status};

#[test]
fn field_names_are_snake_case_in_config() {
    #[derive(serde::Deserialize)]
    struct W {
        f: Vec<Field>,
    }
    let w: W =
        toml::from_str(r#"f = ["gyro_x", "gyro_y", "gyro_z", "accel_x", "accel_y", "accel_z"]"#)
            .unwrap();
    assert_eq!(w.f, Field::ALL);
    for f in Field::ALL {
        assert_eq!(f.name().parse::<Field>().unwrap(), f);
        assert_eq!(f.to_string(), f.name());
    }
    let e = "GyroZ".parse::<Field>().unwrap_err().to_string();
    assert!(e.contains("\"GyroZ\"") && e.contains("gyro_z"), "{e}");
    assert!(toml::from_str::<W>(r#"f = ["gyro_w"]"#).is_err());
}

#[test]
fn channel_map_defaults_and_full_config() {
    let m: ChannelMap = toml::from_str("").unwrap();
    assert_eq!(m, ChannelMap::default());
    assert_eq!(
        (m.gyro, m.tangential, m.centripetal),
        (Field::GyroZ, None, None)
    );
    let m: ChannelMap =
        toml::from_str("gyro = \"gyro_x\"\ntangential = \"accel_z\"\ncentripetal = \"accel_y\"")
            .unwrap();
    assert_eq!(
        m,
        ChannelMap::new(Field::GyroX, Some(Field::AccelZ), Some(Field::AccelY)).unwrap()
    );
    // Serialising and reading back gives the same map.
    let text = toml::to_string(&ChannelMap::imu_at_radius()).unwrap();
    assert_eq!(
        toml::from_str::<ChannelMap>(&text).unwrap(),
        ChannelMap::imu_at_radius()
    );
}

#[test]
fn channel_map_rejects_bad_config_with_the_key() {
    let e = toml::from_str::<ChannelMap>("gyro = \"gyro_z\"\nradial = \"accel_y\"").unwrap_err();
    assert!(e.to_string().contains("radial"), "{e}");
    let e = toml::from_str::<ChannelMap>("gyro = \"accel_z\"").unwrap_err();
    assert!(e.to_string().contains("`gyro` = \"accel_z\""), "{e}");
    let e = toml::from_str::<ChannelMap>("tangential = \"gyro_x\"").unwrap_err();
    assert!(e.to_string().contains("`tangential` = \"gyro_x\""), "{e}");
    let e = toml::from_str::<ChannelMap>("tangential = \"accel_x\"\ncentripetal = \"accel_x\"")
        .unwrap_err();
    assert!(e.to_string().contains("both \"accel_x\""), "{e}");
    assert!(matches!(
        ChannelMap::new(Field::GyroZ, None, Some(Field::GyroY)),
        Err(Error::ChannelKind {
            channel: "centripetal",
            field: Field::GyroY,
            ..
        })
    ));
}

#[test]
fn sample_maps_values_and_masks_invalid_sensors() {
    let frame = Frame {
        gyro: [0.1, 0.2, 0.3],
        accel: [0.01, 0.02, 1.0],
        status: Status::NORMAL,
        sequence: Sequence::new(1).unwrap(),
        temperature: 30,
        timestamp_us: None,
    };
    let map = ChannelMap::imu_at_radius();
    assert_eq!(
        map.sample(&frame),
        ChannelSample {
            gyro: Some(0.3),
            tangential: Some(0.01),
            centripetal: Some(0.02)
        }
    );
    let bad_y = Frame {
        status: Status::NORMAL.with_accel_valid(Axis::Y, false),
        ..frame
    };
    assert_eq!(
        map.sample(&bad_y),
        ChannelSample {
            gyro: Some(0.3),
            tangential: Some(0.01),
            centripetal: None
        }
    );
    let bad_gz = Frame {
        status: Status::NORMAL.with_gyro_valid(Axis::Z, false),
        ..frame
    };
    assert_eq!(map.sample(&bad_gz).gyro, None);
    assert_eq!(
        ChannelMap::default().sample(&frame),
        ChannelSample {
            gyro: Some(0.3),
            tangential: None,
            centripetal: None
        }
    );
}
