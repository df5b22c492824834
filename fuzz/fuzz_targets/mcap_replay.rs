//! The MCAP reader behind `groundstation replay` (`record::read_flight_bytes`) on
//! arbitrary bytes: a (possibly partial) flight log, or one error; a log it accepts
//! can be summarized and tabulated.
#![no_main]

use groundstation::record::read_flight_bytes;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(log) = read_flight_bytes(bytes, Path::new("fuzz.mcap")) {
        let _ = log.summary.to_string();
        let _ = log.ticks();
    }
});
