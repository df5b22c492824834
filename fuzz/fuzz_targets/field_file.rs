//! The field-file loader (`Field::from_bytes`) on arbitrary bytes: a field, or one
//! error; a field it accepts can be queried anywhere without a panic.
#![no_main]

use groundstation::field::{Field, NavigationField};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let Ok(field) = Field::from_bytes(bytes, "fuzz.field") else {
        return;
    };
    let goal = field.goal().position;
    for p in [goal, [0.0, 0.0], [1e300, -1e300], [f64::NAN, 0.0]] {
        let _ = field.query(p);
    }
});
