//! The CRTP decoder the SITL uses (`link::crtp::Packet::decode`), first on its own and
//! then through the simulated firmware: the input is cut into packets (one length byte,
//! then that many bytes), each is decoded, sent up the SITL's radio and followed by one
//! 2 ms step of firmware and physics. Nothing may panic, whatever the packets say.
#![no_main]

use groundstation::link::crtp::Packet;
use groundstation::sim::{SimConfig, Sitl};
use libfuzzer_sys::fuzz_target;

/// SITL time between two packets, s (one firmware control period at 500 Hz).
const STEP_S: f64 = 0.002;
/// Packets per input at most, so one input stays a short simulated flight.
const MAX_PACKETS: usize = 64;

fuzz_target!(|bytes: &[u8]| {
    let mut sitl = Sitl::new(SimConfig::ideal());
    let mut rest = bytes;
    let mut t = 0.0;
    for _ in 0..MAX_PACKETS {
        let Some((&len, tail)) = rest.split_first() else {
            break;
        };
        let len = usize::from(len).min(tail.len());
        let (packet, tail) = tail.split_at(len);
        rest = tail;
        if let Ok(split) = Packet::from_bytes(packet) {
            // A packet that splits re-assembles to the same payload under the same address.
            let again = Packet::from_bytes(&split.to_bytes()).expect("re-splits");
            assert_eq!(again, split);
        }
        let _ = Packet::decode(packet);
        sitl.send_crtp(packet);
        t += STEP_S;
        sitl.advance_to(t);
        for reply in sitl.poll_crtp() {
            let _ = Packet::decode(&reply);
        }
    }
});
