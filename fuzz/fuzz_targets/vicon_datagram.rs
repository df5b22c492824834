//! The Vicon UDP datagram parser (`mocap::vicon::parse_datagram`) on arbitrary bytes:
//! it must answer `Ok` or `Err`, never panic, and a datagram it accepts re-encodes to one
//! that parses back to the same frame and poses (names may lose their 24th byte).
#![no_main]

use groundstation::mocap::vicon::{encode_datagram, parse_datagram};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let Ok(datagram) = parse_datagram(bytes) else {
        return;
    };
    let again = encode_datagram(datagram.frame_number, &datagram.objects);
    let reparsed = parse_datagram(&again).expect("an encoded datagram parses");
    assert_eq!(reparsed.frame_number, datagram.frame_number);
    assert_eq!(reparsed.objects.len(), datagram.objects.len());
    for (a, b) in reparsed.objects.iter().zip(&datagram.objects) {
        assert_eq!(a.translation_mm, b.translation_mm);
        assert_eq!(a.rotation_rad, b.rotation_rad);
        assert!(b.name.starts_with(&a.name));
    }
});
