//! Compiles the on-board failsafe app's decision logic (`firmware-config/app_failsafe`),
//! the same C file the Crazyflie runs, so that the SITL exercises it (src/sim/app.rs).

fn main() {
    let dir = "firmware-config/app_failsafe/src";
    println!("cargo:rerun-if-changed={dir}/failsafe_logic.c");
    println!("cargo:rerun-if-changed={dir}/failsafe_logic.h");
    cc::Build::new()
        .file(format!("{dir}/failsafe_logic.c"))
        .include(dir)
        .std("c99")
        .flag_if_supported("-Wall")
        .flag_if_supported("-Wextra")
        .flag_if_supported("-Wconversion")
        .warnings_into_errors(true)
        .compile("gs_failsafe_logic");
}
