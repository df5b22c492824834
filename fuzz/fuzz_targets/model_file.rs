//! The model-file loader (`NeuralModel::from_bytes`, safetensors with a JSON header) on
//! arbitrary bytes: a model, or one error; never a panic or an unbounded allocation.
#![no_main]

use groundstation::model::NeuralModel;
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|bytes: &[u8]| {
    let _ = NeuralModel::from_bytes(bytes, Path::new("fuzz.safetensors"));
});
