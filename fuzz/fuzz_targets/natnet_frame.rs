//! The NatNet frame-of-data parser (`mocap::natnet::parse_frame`) on arbitrary bytes,
//! read as every supported layout (3.0, 4.0, 4.1): it must answer `Ok` or `Err`, never
//! panic, and a frame it accepts re-encodes to one that parses back to the same frame
//! number, rigid bodies and marker-set sizes. The model-definition parser
//! (`parse_model_definitions`) gets the same bytes: never a panic, and the rigid bodies
//! it reads re-encode to definitions that parse back to them.
#![no_main]

use groundstation::mocap::natnet::{
    encode_frame, encode_model_definitions, parse_frame, parse_model_definitions, NatNetVersion,
};
use libfuzzer_sys::fuzz_target;

const VERSIONS: [NatNetVersion; 3] = [
    NatNetVersion { major: 3, minor: 0 },
    NatNetVersion { major: 4, minor: 0 },
    NatNetVersion { major: 4, minor: 1 },
];

fuzz_target!(|bytes: &[u8]| {
    for version in VERSIONS {
        if let Ok(bodies) = parse_model_definitions(bytes, version) {
            // Names are read up to their NUL, so they hold none and re-encode as read.
            if let Ok(again) = encode_model_definitions(version, &bodies) {
                let reparsed =
                    parse_model_definitions(&again, version).expect("encoded definitions parse");
                let key = |b: &groundstation::mocap::natnet::NatNetRigidBodyDescription| {
                    (b.name.clone(), b.id, b.parent_id, b.offset_m.map(f32::to_bits))
                };
                assert_eq!(
                    reparsed.iter().map(key).collect::<Vec<_>>(),
                    bodies.iter().map(key).collect::<Vec<_>>()
                );
            }
        }
        let Ok(frame) = parse_frame(bytes, version) else {
            continue;
        };
        // The parser skips sections the encoder does not write, so the re-encoded
        // frame may be shorter; it may not fit only if the input was near the limit.
        let Ok(again) = encode_frame(
            version,
            frame.frame_number,
            &frame.marker_sets,
            &frame.rigid_bodies,
            frame.timestamp_s,
        ) else {
            continue;
        };
        let reparsed = parse_frame(&again, version).expect("an encoded frame parses");
        assert_eq!(reparsed.frame_number, frame.frame_number);
        // Poses are finite (the parser refuses others); the mean error may be any bits.
        assert_eq!(reparsed.rigid_bodies.len(), frame.rigid_bodies.len());
        for (a, b) in reparsed.rigid_bodies.iter().zip(&frame.rigid_bodies) {
            assert_eq!(
                (a.id, a.position_m, a.quat_xyzw, a.tracking_valid),
                (b.id, b.position_m, b.quat_xyzw, b.tracking_valid)
            );
            assert_eq!(a.mean_error_m.to_bits(), b.mean_error_m.to_bits());
        }
        assert_eq!(reparsed.marker_sets.len(), frame.marker_sets.len());
        for (a, b) in reparsed.marker_sets.iter().zip(&frame.marker_sets) {
            assert_eq!(a.markers.len(), b.markers.len());
        }
    }
});
