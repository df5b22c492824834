//! The integration tests, one binary: each topic is a module named after the behaviour
//! it checks (`flight_fault_matrix`, `solve_guarantees`, …), and the `*_support`
//! modules hold what several topics share. One binary links the crate and its
//! dependencies once instead of once per topic (`cargo test --test main NAME` runs
//! the tests whose path contains NAME, e.g. `cargo test --test main flight_soak`).

mod cli_support;
mod common;
mod flight_support;
mod record_support;
mod shipped_rooms;
mod sitl_support;
mod targets_support;

mod cli_bad_input;
mod cli_fly_flags;
#[cfg(feature = "learn")]
mod cli_learn;
mod cli_plan;
mod cli_scene;
mod cli_standalone;
mod crtp_bytes;
mod eigen_spectrum;
mod features_invariance;
mod fem_convergence;
mod field_equilibria;
mod flight_crash_safety;
mod flight_dead_reckoning;
mod flight_failsafes;
mod flight_fault_matrix;
mod flight_firmware;
mod flight_loopback;
mod flight_natnet;
mod flight_off_centre_goals;
mod flight_planned_rooms;
mod flight_radio_link;
mod flight_random_starts;
mod flight_ros2;
mod flight_soak;
mod flight_stations;
mod flight_swarm;
mod grid_scenes;
#[cfg(feature = "learn")]
mod learn_baselines;
#[cfg(feature = "learn")]
mod learn_datasets;
#[cfg(feature = "learn")]
mod learn_gradients;
#[cfg(feature = "learn")]
mod learn_model_files;
#[cfg(feature = "learn")]
mod learn_ship_flight;
#[cfg(feature = "learn")]
mod learn_single_shot;
#[cfg(feature = "learn")]
mod learn_streets;
#[cfg(feature = "learn")]
mod learn_training;
#[cfg(feature = "learn")]
mod learn_zero_shot_rooms;
#[cfg(feature = "radio")]
mod link_crazyflie_lib;
mod link_params_push;
mod link_radio_driver;
mod mesh_quality;
mod mocap_frame_clock;
mod mocap_source_filter;
mod plan_pipeline;
mod record_bad_input;
mod record_recovery;
mod record_rerun_live;
mod record_sitl;
mod regressions_fuzz;
mod scene_loading;
mod sim_differential;
mod sim_dynamics;
mod solve_guarantees;
mod swarm_loading;
mod targets_convergence;
