//! The scene loader (`Scene::from_toml_str`: TOML text → validated scene) on arbitrary
//! text: it answers a scene or one error, never panics or hangs.
#![no_main]

use groundstation::scene::Scene;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let Ok(text) = std::str::from_utf8(bytes) else {
        return;
    };
    if let Ok(scene) = Scene::from_toml_str(text, "fuzz.toml") {
        // What loads is valid by construction.
        scene.validate().expect("a loaded scene validates");
    }
});
