//! Byte-exact CRTP vectors built by hand from the firmware's packed, little-endian struct
//! layouts (bitcraze/crazyflie-firmware: `crtp.h`, `crtp_commander.c`,
//! `crtp_commander_rpyt.c`, `crtp_commander_generic.c`, `crtp_localization_service.h`,
//! `param_logic.c`), round trips through the decoder, and the promise that decoding never
//! panics on arbitrary bytes. If our encoder drifts from the firmware layout, the drone
//! would misread every command: these vectors are the contract.

use groundstation::link::crtp::{
    ext_pose_packed, param_write, quat_compress, quat_decompress, CrtpError, Decoded, ExtPose,
    ExtPosition, PackedPoseItem, Packet, ParamToc, ParamValue, Setpoint,
};
use proptest::prelude::*;

fn le(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[test]
fn rate_thrust_is_generic_manual_type_11_with_rate_flag() {
    let sp = Setpoint::RateThrust {
        roll_rate_deg_s: 10.0,
        pitch_rate_deg_s: -20.5,
        yaw_rate_deg_s: 30.25,
        thrust: 0xABCD,
    };
    // Header: port 7 << 4 | channel 0. Then type 11, f32 roll, pitch, yawrate, u16, u8 rate.
    let mut expected = vec![0x70, 11];
    expected.extend(le(&[10.0, -20.5, 30.25]));
    expected.extend([0xCD, 0xAB, 1]);
    assert_eq!(sp.encode().to_bytes(), expected);
    assert_eq!(expected.len(), 1 + 16);
    assert_eq!(Packet::decode(&expected), Ok(Decoded::Setpoint(sp)));
}

#[test]
fn attitude_manual_has_rate_flag_zero() {
    let sp = Setpoint::AttitudeThrust {
        roll_deg: 1.0,
        pitch_deg: 2.0,
        yaw_rate_deg_s: 3.0,
        thrust: 1,
    };
    let bytes = sp.encode().to_bytes();
    assert_eq!(bytes[bytes.len() - 1], 0);
    assert_eq!(Packet::decode(&bytes), Ok(Decoded::Setpoint(sp)));
}

#[test]
fn body_rates_map_to_firmware_signs() {
    // Right-handed (p, q, r) = (1, 1, 1) rad/s: pitch is negated for the firmware, yaw not.
    match Setpoint::rate_thrust_from_body_rates([1.0, 1.0, 1.0], 100) {
        Setpoint::RateThrust {
            roll_rate_deg_s,
            pitch_rate_deg_s,
            yaw_rate_deg_s,
            thrust,
        } => {
            let deg = 1f32.to_degrees();
            assert!((roll_rate_deg_s - deg).abs() < 1e-4);
            assert!((pitch_rate_deg_s + deg).abs() < 1e-4);
            assert!((yaw_rate_deg_s - deg).abs() < 1e-4);
            assert_eq!(thrust, 100);
        }
        other => panic!("unexpected {other:?}"),
    }
}

#[test]
fn legacy_rpyt_is_port_3_fourteen_bytes() {
    let sp = Setpoint::LegacyRpyt {
        roll: 1.5,
        pitch: -2.0,
        yaw: 45.0,
        thrust: 40000,
    };
    let mut expected = vec![0x30];
    expected.extend(le(&[1.5, -2.0, 45.0]));
    expected.extend(40000u16.to_le_bytes());
    assert_eq!(sp.encode().to_bytes(), expected);
    assert_eq!(expected.len(), 15);
    assert_eq!(Packet::decode(&expected), Ok(Decoded::Setpoint(sp)));
}

#[test]
fn stop_and_notify_stop_match_the_firmware() {
    assert_eq!(Setpoint::Stop.encode().to_bytes(), vec![0x70, 0]);
    let notify = Setpoint::NotifyStop {
        remain_valid_ms: 0x0102_0304,
    };
    // Port 7 channel 1 (meta), command 0, u32 remainValidMillisecs.
    assert_eq!(notify.encode().to_bytes(), vec![0x71, 0, 4, 3, 2, 1]);
    assert_eq!(
        Packet::decode(&[0x71, 0, 4, 3, 2, 1]),
        Ok(Decoded::Setpoint(notify))
    );
    // stopDecoder ignores trailing bytes.
    assert_eq!(
        Packet::decode(&[0x70, 0, 9, 9]),
        Ok(Decoded::Setpoint(Setpoint::Stop))
    );
}

#[test]
fn ext_pose_is_localization_channel_1_type_8() {
    let pose = ExtPose {
        pos_in_world_m: [1.0, -2.0, 0.5],
        quat_xyzw: [0.0, 0.0, 0.70710677, 0.70710677],
    };
    let mut expected = vec![0x61, 8];
    expected.extend(le(&[1.0, -2.0, 0.5, 0.0, 0.0, 0.70710677, 0.70710677]));
    assert_eq!(pose.encode().to_bytes(), expected);
    assert_eq!(expected.len(), 30);
    assert_eq!(Packet::decode(&expected), Ok(Decoded::ExtPose(pose)));
}

#[test]
fn ext_position_is_localization_channel_0() {
    let pos = ExtPosition {
        pos_in_world_m: [0.25, 0.5, 1.0],
    };
    let mut expected = vec![0x60];
    expected.extend(le(&[0.25, 0.5, 1.0]));
    assert_eq!(pos.encode().to_bytes(), expected);
    assert_eq!(Packet::decode(&expected), Ok(Decoded::ExtPosition(pos)));
}

#[test]
fn param_write_and_toc_requests_follow_param_logic() {
    // Port 2 channel 2: u16 id, value.
    assert_eq!(
        param_write(0x0102, ParamValue::U8(7)).to_bytes(),
        vec![0x22, 0x02, 0x01, 7]
    );
    assert_eq!(
        param_write(3, ParamValue::F32(1.0)).to_bytes(),
        vec![0x22, 3, 0, 0x00, 0x00, 0x80, 0x3F]
    );
    assert_eq!(
        Packet::decode(&[0x22, 3, 0, 7]),
        Ok(Decoded::ParamWrite {
            id: 3,
            value: vec![7]
        })
    );
    // Port 2 channel 0: CMD_GET_INFO_V2 = 3, CMD_GET_ITEM_V2 = 2 + u16 id.
    let info = ParamToc::GetInfo.encode().expect("fits").to_bytes();
    assert_eq!(info, vec![0x20, 3]);
    let item = ParamToc::GetItem { id: 0x0201 }
        .encode()
        .expect("fits")
        .to_bytes();
    assert_eq!(item, vec![0x20, 2, 0x01, 0x02]);
    assert_eq!(
        Packet::decode(&item),
        Ok(Decoded::ParamToc(ParamToc::GetItem { id: 0x0201 }))
    );
    // Reply: cmd, id, type, "group\0name\0".
    let mut reply = vec![0x20, 2, 5, 0, 0x08];
    reply.extend(b"flightmode\0stabModeRoll\0");
    assert_eq!(
        Packet::decode(&reply),
        Ok(Decoded::ParamToc(ParamToc::Item {
            id: 5,
            type_byte: 0x08,
            group: "flightmode".into(),
            name: "stabModeRoll".into(),
        }))
    );
    let round = ParamToc::Item {
        id: 5,
        type_byte: 0x08,
        group: "flightmode".into(),
        name: "stabModeRoll".into(),
    }
    .encode()
    .expect("fits")
    .to_bytes();
    assert_eq!(round, reply);
}

#[test]
fn null_packet_is_0xff_and_reserved_bits_are_ignored() {
    assert_eq!(Packet::null().to_bytes(), vec![0xFF]);
    assert_eq!(Packet::decode(&[0xFF]), Ok(Decoded::Null));
    // `CRTP_IS_NULL_PACKET` masks the reserved bits: 0xF3 is null too.
    assert_eq!(Packet::decode(&[0xF3]), Ok(Decoded::Null));
    // cflib sets the reserved bits (0x0C) on ordinary packets: same port and channel.
    let with_reserved = {
        let mut b = Setpoint::Stop.encode().to_bytes();
        b[0] |= 0x0C;
        b
    };
    assert_eq!(
        Packet::decode(&with_reserved),
        Ok(Decoded::Setpoint(Setpoint::Stop))
    );
}

#[test]
fn malformed_packets_are_errors() {
    assert_eq!(Packet::decode(&[]), Err(CrtpError::Empty));
    assert!(matches!(
        Packet::decode(&[0x70, 11, 0, 0]),
        Err(CrtpError::BadLength { .. })
    ));
    assert!(matches!(
        Packet::decode(&[0x70, 42]),
        Err(CrtpError::UnknownType { value: 42, .. })
    ));
    assert!(matches!(
        Packet::decode(&[0x30; 32]),
        Err(CrtpError::TooLong(31))
    ));
    let mut nan = Setpoint::RateThrust {
        roll_rate_deg_s: 0.0,
        pitch_rate_deg_s: 0.0,
        yaw_rate_deg_s: 0.0,
        thrust: 0,
    }
    .encode()
    .to_bytes();
    nan[2..6].copy_from_slice(&f32::NAN.to_le_bytes());
    assert!(matches!(Packet::decode(&nan), Err(CrtpError::NonFinite(_))));
    assert!(Packet::new(16, 0, vec![]).is_err());
    assert!(Packet::new(0, 4, vec![]).is_err());
    assert!(Packet::new(0, 0, vec![0; 31]).is_err());
}

#[test]
fn unknown_ports_pass_through_as_other() {
    match Packet::decode(&[0x51, 1, 2, 3]) {
        Ok(Decoded::Other(p)) => {
            assert_eq!(
                (p.port(), p.channel(), p.payload()),
                (5, 1, &[1u8, 2, 3][..])
            );
        }
        other => panic!("unexpected {other:?}"),
    }
}

#[test]
fn packed_poses_are_localization_type_9_with_two_eleven_byte_items_a_packet() {
    let pose = |x: f32, y: f32, z: f32| ExtPose {
        pos_in_world_m: [x, y, z],
        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    let items = [
        PackedPoseItem::new(0x01, &pose(1.234, -0.5, 1.0)).expect("in range"),
        PackedPoseItem::new(0x02, &pose(-32.767, 32.767, 0.0)).expect("in range"),
        PackedPoseItem::new(0xE7, &pose(0.0, 0.0004, -0.0006)).expect("in range"),
    ];
    let packets: Vec<Vec<u8>> = ext_pose_packed(&items)
        .iter()
        .map(Packet::to_bytes)
        .collect();
    assert_eq!(packets.len(), 2);
    // Header port 6 << 4 | channel 1, type 9; per item u8 id, i16 x, y, z (mm), u32 quat.
    // The identity's largest element is w (index 3), the others 0: 3 << 30.
    let mut first = vec![0x61, 9];
    first.push(0x01);
    for mm in [1234i16, -500, 1000] {
        first.extend(mm.to_le_bytes());
    }
    first.extend(0xC000_0000u32.to_le_bytes());
    first.push(0x02);
    for mm in [-32767i16, 32767, 0] {
        first.extend(mm.to_le_bytes());
    }
    first.extend(0xC000_0000u32.to_le_bytes());
    assert_eq!(packets[0], first);
    assert_eq!(packets[0].len(), 1 + 1 + 2 * 11);
    let mut second = vec![0x61, 9, 0xE7];
    for mm in [0i16, 0, -1] {
        second.extend(mm.to_le_bytes());
    }
    second.extend(0xC000_0000u32.to_le_bytes());
    assert_eq!(packets[1], second);
    match Packet::decode(&packets[0]) {
        Ok(Decoded::ExtPosePacked(decoded)) => assert_eq!(decoded, items[..2]),
        other => panic!("{other:?}"),
    }
}

#[test]
fn packed_poses_refuse_what_a_millimetre_i16_cannot_carry_and_decode_as_the_firmware_reads() {
    let far = ExtPose {
        pos_in_world_m: [32.768, 0.0, 0.0],
        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    assert!(matches!(
        PackedPoseItem::new(1, &far),
        Err(CrtpError::OutOfRange { .. })
    ));
    let nan = ExtPose {
        pos_in_world_m: [0.0, f32::NAN, 0.0],
        ..far
    };
    assert!(PackedPoseItem::new(1, &nan).is_err());
    // `extPosePackedHandler`: numItems = (size - 1) / 11, the rest ignored.
    let mut bytes = vec![0x61, 9];
    bytes.extend([7u8; 11]);
    bytes.extend([1u8; 10]);
    match Packet::decode(&bytes) {
        Ok(Decoded::ExtPosePacked(items)) => {
            assert_eq!(items.len(), 1);
            assert_eq!(items[0].id, 7);
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        Packet::decode(&[0x61, 9]),
        Ok(Decoded::ExtPosePacked(Vec::new()))
    );
}

#[test]
fn compressed_quaternions_match_the_firmware_bit_layout() {
    // q = (x, y, z, w) = (0.5, -0.5, 0.5, -0.5): the largest magnitude first found is x
    // (index 0), positive, so no negation; y, z, w follow with sign bits 1, 0, 1 and
    // magnitude round(511 · 0.5 / (1/√2) + 0.5 − 0.5) = 361.
    let mag = (511.0f32 * (0.5 / std::f32::consts::FRAC_1_SQRT_2) + 0.5) as u32;
    assert_eq!(mag, 361);
    let first = (1 << 9) | mag;
    let expected = (((first << 10) | mag) << 10) | (1 << 9) | mag;
    assert_eq!(quat_compress([0.5, -0.5, 0.5, -0.5]), expected);
    // A negative largest element flips every sign: −q is the same rotation.
    assert_eq!(
        quat_compress([-0.5, 0.5, -0.5, 0.5]),
        quat_compress([0.5, -0.5, 0.5, -0.5])
    );
}

proptest! {
    #[test]
    fn decode_never_panics_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..40)) {
        let _ = Packet::decode(&bytes);
    }

    #[test]
    fn decode_never_panics_on_known_headers(
        header in prop::sample::select(vec![0x20u8, 0x22, 0x30, 0x60, 0x61, 0x70, 0x71, 0xFF]),
        body in proptest::collection::vec(any::<u8>(), 0..31),
    ) {
        let mut bytes = vec![header];
        bytes.extend(body);
        let _ = Packet::decode(&bytes);
    }

    #[test]
    fn rate_thrust_round_trips(
        r in -2000f32..2000.0, p in -2000f32..2000.0, y in -2000f32..2000.0, t in any::<u16>(),
    ) {
        let sp = Setpoint::RateThrust { roll_rate_deg_s: r, pitch_rate_deg_s: p, yaw_rate_deg_s: y, thrust: t };
        prop_assert_eq!(Packet::decode(&sp.encode().to_bytes()), Ok(Decoded::Setpoint(sp)));
    }

    #[test]
    fn ext_pose_round_trips(pos in proptest::array::uniform3(-100f32..100.0), q in proptest::array::uniform4(-1f32..1.0)) {
        let pose = ExtPose { pos_in_world_m: pos, quat_xyzw: q };
        prop_assert_eq!(Packet::decode(&pose.encode().to_bytes()), Ok(Decoded::ExtPose(pose)));
    }

    #[test]
    fn header_keeps_port_and_channel(port in 0u8..16, channel in 0u8..4, payload in proptest::collection::vec(any::<u8>(), 0..31)) {
        let p = Packet::new(port, channel, payload.clone()).expect("in range");
        let back = Packet::from_bytes(&p.to_bytes()).expect("valid");
        prop_assert_eq!(back.port(), port);
        prop_assert_eq!(back.channel(), channel);
        prop_assert_eq!(back.payload(), &payload[..]);
    }

    #[test]
    fn compressed_quaternions_come_back_within_the_nine_bit_step(
        raw in proptest::array::uniform4(-1f32..1.0),
    ) {
        let norm = raw.iter().map(|v| v * v).sum::<f32>().sqrt();
        prop_assume!(norm > 0.1);
        let q = raw.map(|v| v / norm);
        let back = quat_decompress(quat_compress(q));
        // Same rotation: q and −q alike; |⟨q, back⟩| = cos(half the angle between them).
        let dot: f32 = q.iter().zip(&back).map(|(a, b)| a * b).sum();
        let angle_deg = 2.0 * dot.abs().min(1.0).acos().to_degrees();
        prop_assert!(angle_deg < 0.6, "{q:?} came back as {back:?}: {angle_deg}°");
        let back_norm: f32 = back.iter().map(|v| v * v).sum::<f32>().sqrt();
        prop_assert!((back_norm - 1.0).abs() < 1e-3);
    }

    #[test]
    fn packed_positions_come_back_to_the_millimetre(
        id in any::<u8>(), pos in proptest::array::uniform3(-32.7f32..32.7),
    ) {
        let pose = ExtPose { pos_in_world_m: pos, quat_xyzw: [0.0, 0.0, 0.0, 1.0] };
        let item = PackedPoseItem::new(id, &pose).expect("in range");
        let back = item.pose();
        for (a, b) in pos.iter().zip(&back.pos_in_world_m) {
            prop_assert!((a - b).abs() <= 0.0005 + 1e-6);
        }
        prop_assert_eq!(item.id, id);
    }
}

#[test]
fn safety_requests_take_the_supervisor_port_from_protocol_12_and_the_older_paths_before() {
    use groundstation::link::crtp::{parse_arm_reply, Packet, SafetyPaths};
    // Header byte: port << 4 | channel (the reserved bits 0x0C, which cflib sets, the
    // firmware ignores).
    let on = |paths: SafetyPaths| {
        [
            paths.arming_request(true).to_bytes(),
            paths.emergency_stop().to_bytes(),
            paths.emergency_stop_watchdog().to_bytes(),
        ]
    };
    // 2026.04 and later (protocol 12, `crtp_supervisor.h`): port 9, channel 1.
    assert_eq!(SafetyPaths::for_protocol(12), SafetyPaths::Supervisor);
    assert_eq!(SafetyPaths::for_protocol(13), SafetyPaths::Supervisor);
    assert_eq!(
        on(SafetyPaths::Supervisor),
        [vec![0x91, 0x01, 0x01], vec![0x91, 0x03], vec![0x91, 0x04]]
    );
    // Before it (2025.12 speaks 10, CrazySim's fork 7): arming on the platform port
    // (13, channel 0, `platformservice.c`), the stop and its watchdog as localization
    // generic types 3 and 4 (port 6, channel 1, `crtp_localization_service.h`).
    for version in [7, 10, 11] {
        assert_eq!(SafetyPaths::for_protocol(version), SafetyPaths::Legacy);
    }
    assert_eq!(
        on(SafetyPaths::Legacy),
        [vec![0xD0, 0x01, 0x01], vec![0x61, 0x03], vec![0x61, 0x04]]
    );
    assert_eq!(
        SafetyPaths::Legacy.arming_request(false).to_bytes(),
        vec![0xD0, 0x01, 0x00]
    );
    // Nothing known yet: the supervisor port.
    assert_eq!(SafetyPaths::of(None), SafetyPaths::Supervisor);
    assert!(SafetyPaths::is_watchdog_notification(&[0x61, 0x04]));
    assert!(SafetyPaths::is_watchdog_notification(&[0x91, 0x04]));
    assert!(
        SafetyPaths::is_watchdog_notification(&[0x9D, 0x04]),
        "reserved bits set"
    );
    assert!(!SafetyPaths::is_watchdog_notification(&[0x61, 0x03]));
    // The arming answers of each generation: 2a18fc2's supervisor and platform ports
    // `[cmd, success, is_armed]`; protocol 7's platform port `[0x01, success]`.
    let reply = |bytes: &[u8]| parse_arm_reply(&Packet::from_bytes(bytes).expect("packet"));
    assert_eq!(reply(&[0x9D, 0x81, 0x00, 0x01]), Some(true));
    assert_eq!(reply(&[0x9D, 0x81, 0x01, 0x00]), Some(false));
    assert_eq!(reply(&[0xDC, 0x01, 0x00, 0x01]), Some(true));
    assert_eq!(reply(&[0xDC, 0x01, 0x01]), Some(true));
    assert_eq!(reply(&[0xDC, 0x01, 0x00]), Some(false));
    assert_eq!(
        reply(&[0xDD, 0x01, 0x01]),
        None,
        "a version answer is no arming answer"
    );
}

#[test]
fn position_and_zdistance_setpoints_are_generic_types_7_and_9_with_four_floats() {
    // `crtp_commander_generic.c`: `struct positionPacket_s {float x, y, z, yaw}` and
    // `struct zDistancePacket_s {float roll, pitch, yawrate, zDistance}`, packed, LE.
    let position = Setpoint::Position {
        position_m: [1.0, -2.0, 0.5],
        yaw_deg: 90.0,
    };
    let mut expected = vec![0x70, 7];
    expected.extend(le(&[1.0, -2.0, 0.5, 90.0]));
    assert_eq!(position.encode().to_bytes(), expected);
    let height = Setpoint::AttitudeHeight {
        roll_deg: 3.0,
        pitch_deg: -4.0,
        yaw_rate_deg_s: 0.0,
        z_m: 0.75,
    };
    let mut expected = vec![0x70, 9];
    expected.extend(le(&[3.0, -4.0, 0.0, 0.75]));
    assert_eq!(height.encode().to_bytes(), expected);
    for sp in [position, height] {
        assert_eq!(
            Packet::decode(&sp.encode().to_bytes()),
            Ok(Decoded::Setpoint(sp))
        );
    }
    // A NaN height is refused, as every setpoint's non-finite field.
    let mut nan = vec![0x70, 9];
    nan.extend(le(&[0.0, 0.0, 0.0, f32::NAN]));
    assert!(Packet::decode(&nan).is_err());
}
