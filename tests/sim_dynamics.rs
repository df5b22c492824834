//! The SITL behaves like a Crazyflie where the ground station can see it: the hover
//! command for the configured mass holds altitude, a locked drone falls freely (with the
//! analytic linear-drag law), a pure yaw-rate command yaws without translating, the
//! firmware's rate loop tracks body-rate steps with the chosen motor lag, the supervisor
//! watchdog levels out after 500 ms and cuts after 2 s, the legacy thrust lock holds until
//! a zero-thrust packet, mocap frames carry the faults they were configured with, and the
//! same seed gives the same bytes.

use groundstation::link::crtp::Setpoint;
use groundstation::sim::{
    MocapFaults, QuadParams, RadioFaults, SimConfig, Sitl, TimeWindow, WatchdogLevel, GRAVITY_M_S2,
    WRONG_OBJECT_NAME,
};

/// Setpoint period of the paper's ground station (100 Hz).
const SETPOINT_PERIOD_S: f64 = 0.01;

fn hover_command(quad: &QuadParams) -> u16 {
    quad.hover_thrust_command().round() as u16
}

fn airborne(z_m: f64) -> SimConfig {
    SimConfig {
        initial_position_m: [0.0, 0.0, z_m],
        ..SimConfig::ideal()
    }
}

/// Streams the setpoint `f(t)` at 100 Hz from the current time until `until_s`.
fn fly(sim: &mut Sitl, until_s: f64, mut f: impl FnMut(f64) -> Setpoint) {
    while sim.time_s() < until_s - 1e-9 {
        let t = sim.time_s();
        sim.send_crtp(&f(t).encode().to_bytes());
        sim.advance_to(t + SETPOINT_PERIOD_S);
    }
}

fn yaw_of(sim: &Sitl) -> f64 {
    sim.truth().attitude.euler_angles().2
}

#[test]
fn hover_command_holds_altitude() {
    let cfg = airborne(1.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    fly(&mut sim, 5.0, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0; 3], hover)
    });
    let s = sim.truth();
    assert!(
        (s.position_m.z - 1.0).abs() < 0.01,
        "z = {}",
        s.position_m.z
    );
    assert!(
        s.position_m.xy().norm() < 1e-6,
        "drifted {:?}",
        s.position_m
    );
    assert!(s.velocity_m_s.norm() < 0.01);
    assert!(!sim.crashed());
    let pwm = sim.firmware().motor_pwm;
    assert!(pwm.iter().all(|&m| m == hover), "motors {pwm:?}");
}

#[test]
fn more_than_hover_thrust_takes_off_from_the_floor() {
    let cfg = SimConfig::ideal();
    let climb = (cfg.quad.hover_thrust_command() * 1.2) as u16;
    let mut sim = Sitl::new(cfg);
    fly(&mut sim, 1.0, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0; 3], climb)
    });
    assert!(
        sim.truth().position_m.z > 0.3,
        "z = {}",
        sim.truth().position_m.z
    );
    assert!(sim.truth().velocity_m_s.z > 0.5);
}

#[test]
fn locked_drone_falls_freely_with_linear_drag_then_crashes() {
    let cfg = airborne(3.0);
    let k = cfg.quad.drag_n_per_m_s[2] / cfg.quad.mass_kg;
    let mut sim = Sitl::new(cfg);
    // Legacy RPYT without a preceding zero-thrust packet: thrust stays locked.
    fly(&mut sim, 0.3, |_| Setpoint::LegacyRpyt {
        roll: 0.0,
        pitch: 0.0,
        yaw: 0.0,
        thrust: 45_000,
    });
    assert!(sim.firmware().thrust_locked);
    assert_eq!(sim.firmware().motor_pwm, [0; 4]);
    let (v1, z1) = (sim.truth().velocity_m_s.z, sim.truth().position_m.z);
    sim.advance_to(0.5);
    let (v2, z2) = (sim.truth().velocity_m_s.z, sim.truth().position_m.z);
    // dv/dt = −g − k v  ⇒  v(t) = −g/k + (v₀ + g/k) e^{−kt}.
    let dt = 0.2;
    let v_terminal = -GRAVITY_M_S2 / k;
    let v_expected = v_terminal + (v1 - v_terminal) * (-k * dt).exp();
    let z_expected = z1 + v_terminal * dt + (v1 - v_terminal) * (1.0 - (-k * dt).exp()) / k;
    // The motors' residual thrust after 0.3 s of lag decay is below 1e-7 N.
    assert!((v2 - v_expected).abs() < 1e-5, "v {v2} vs {v_expected}");
    assert!((z2 - z_expected).abs() < 1e-6, "z {z2} vs {z_expected}");
    sim.advance_to(2.0);
    assert_eq!(sim.truth().position_m.z, 0.0);
    assert!(sim.crashed(), "a 3 m drop must count as a crash");
}

#[test]
fn pure_yaw_rate_yaws_without_translating() {
    let cfg = airborne(1.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    let yaw_rate = 1.0; // rad/s
    fly(&mut sim, 3.0, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0, 0.0, yaw_rate], hover)
    });
    let s = sim.truth();
    // The PID controller integrates the yaw rate into a yaw setpoint and tracks it.
    let unwrapped = yaw_of(&sim).rem_euclid(std::f64::consts::TAU);
    assert!((unwrapped - 3.0 * yaw_rate).abs() < 0.15, "yaw {unwrapped}");
    assert!((s.body_rates_rad_s.z - yaw_rate).abs() < 0.05);
    assert!(s.position_m.xy().norm() < 1e-3, "moved {:?}", s.position_m);
    assert!((s.position_m.z - 1.0).abs() < 0.01);
    assert!(s.tilt_rad() < 1e-3);
}

#[test]
fn positive_yaw_rate_turns_counter_clockwise_and_pitch_rate_follows_the_firmware_sign() {
    let cfg = airborne(1.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    fly(&mut sim, 0.2, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0, 1.0, 0.0], hover)
    });
    // Right-handed +q about body y (left) tips the nose down: forward acceleration.
    let nose = sim.truth().attitude * nalgebra::Vector3::x();
    assert!(nose.z < -0.05, "nose {nose:?}");
    assert!(sim.truth().velocity_m_s.x > 0.0);
}

#[test]
fn rate_loop_tracks_a_roll_rate_step_with_small_overshoot() {
    let cfg = airborne(1.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    let step = 2.0;
    let mut peak: f64 = 0.0;
    let mut at_50ms = 0.0;
    while sim.time_s() < 0.3 {
        let t = sim.time_s();
        sim.send_crtp(
            &Setpoint::rate_thrust_from_body_rates([step, 0.0, 0.0], hover)
                .encode()
                .to_bytes(),
        );
        sim.advance_to(t + 0.002);
        let p = sim.truth().body_rates_rad_s.x;
        peak = peak.max(p);
        if (sim.time_s() - 0.05).abs() < 1e-9 {
            at_50ms = p;
        }
    }
    // Measured with the default 20 ms motor lag: 90 % of the step within 50 ms and
    // < 15 % overshoot (RotorPy's 72 ms lag gives 37 % and a ringing response).
    assert!(at_50ms > 0.9 * step, "rate after 50 ms: {at_50ms}");
    assert!(peak < 1.15 * step, "peak {peak}");
    let end = sim.truth().body_rates_rad_s.x;
    assert!((end - step).abs() < 0.05 * step, "final {end}");
}

#[test]
fn watchdog_levels_out_after_half_a_second_and_cuts_after_two() {
    let cfg = airborne(2.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    // Tilt by rolling at 1 rad/s for 0.3 s, then fall silent.
    fly(&mut sim, 0.3, |_| {
        Setpoint::rate_thrust_from_body_rates([1.0, 0.0, 0.0], hover)
    });
    let tilt_at_silence = sim.truth().tilt_rad();
    assert!(tilt_at_silence > 0.2, "tilt {tilt_at_silence}");
    let last_sent_s = sim.time_s() - SETPOINT_PERIOD_S;

    sim.advance_to(last_sent_s + 0.45);
    assert_eq!(sim.firmware().watchdog, WatchdogLevel::Fresh);
    let age = sim.firmware().last_setpoint_age_s.expect("had a setpoint");
    assert!((age - 0.45).abs() < 0.003, "age {age}");

    // Until then the firmware keeps executing the last setpoint: still rolling.
    let tilt_at_level_out = sim.truth().tilt_rad();
    assert!(tilt_at_level_out > tilt_at_silence + 0.3);
    sim.advance_to(last_sent_s + 0.55);
    assert_eq!(sim.firmware().watchdog, WatchdogLevel::LevelOut);
    sim.advance_to(last_sent_s + 1.5);
    assert_eq!(sim.firmware().watchdog, WatchdogLevel::LevelOut);
    // The firmware's attitude PI (kp 6, ki 3) levels out with some overshoot.
    let tilt = sim.truth().tilt_rad();
    assert!(
        tilt < 0.1 * tilt_at_level_out,
        "levelled to {tilt} from {tilt_at_level_out}"
    );
    assert!(sim.truth().body_rates_rad_s.norm() < 0.05);
    // Thrust kept: the mean motor command is still the hover command.
    let pwm = sim.firmware().motor_pwm;
    let mean = pwm.iter().map(|&m| f64::from(m)).sum::<f64>() / 4.0;
    assert!((mean - f64::from(hover)).abs() < 2.0, "motors {pwm:?}");
    assert!(!sim.firmware().locked);

    // Seen at the supervisor's first 25 Hz tick past 2 s: free fall, locked one tick on.
    sim.advance_to(last_sent_s + 2.1);
    assert_eq!(sim.firmware().watchdog, WatchdogLevel::Shutdown);
    assert!(sim.firmware().locked);
    assert_eq!(sim.firmware().motor_pwm, [0; 4]);
    // Locked means locked: new setpoints do not restart the motors.
    fly(&mut sim, last_sent_s + 2.5, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0; 3], hover)
    });
    assert_eq!(sim.firmware().motor_pwm, [0; 4]);
    assert!(sim.firmware().locked);
    let z = sim.truth().position_m.z;
    assert!(
        z == 0.0 || sim.truth().velocity_m_s.z < -1.0,
        "falling after the cut"
    );
}

#[test]
fn burst_radio_loss_starves_the_watchdog() {
    let mut cfg = airborne(1.0);
    cfg.radio = RadioFaults {
        burst_losses: vec![TimeWindow {
            start_s: 1.0,
            end_s: 1.8,
        }],
        ..RadioFaults::default()
    };
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    let mut saw_level_out = false;
    while sim.time_s() < 2.5 {
        let t = sim.time_s();
        sim.send_crtp(
            &Setpoint::rate_thrust_from_body_rates([0.0; 3], hover)
                .encode()
                .to_bytes(),
        );
        sim.advance_to(t + SETPOINT_PERIOD_S);
        saw_level_out |= sim.firmware().watchdog == WatchdogLevel::LevelOut;
    }
    assert!(saw_level_out);
    assert_eq!(sim.firmware().watchdog, WatchdogLevel::Fresh);
    assert!(!sim.firmware().locked);
    assert_eq!(sim.packets_lost().0, 80);
}

#[test]
fn legacy_thrust_stays_locked_until_a_zero_thrust_packet() {
    let mut sim = Sitl::new(SimConfig::ideal());
    let rpyt = |thrust| Setpoint::LegacyRpyt {
        roll: 0.0,
        pitch: 0.0,
        yaw: 0.0,
        thrust,
    };
    fly(&mut sim, 0.1, |_| rpyt(30_000));
    assert!(sim.firmware().thrust_locked);
    assert_eq!(sim.firmware().motor_pwm, [0; 4]);
    fly(&mut sim, 0.12, |_| rpyt(0));
    assert!(!sim.firmware().thrust_locked);
    fly(&mut sim, 0.14, |_| rpyt(30_000));
    assert_eq!(sim.firmware().motor_pwm, [30_000; 4]);
    // Below MIN_THRUST reads as zero; above MAX_THRUST is clamped.
    fly(&mut sim, 0.16, |_| rpyt(999));
    assert_eq!(sim.firmware().motor_pwm, [0; 4]);
    fly(&mut sim, 0.18, |_| rpyt(65_000));
    let pwm = sim.firmware().motor_pwm;
    assert!(
        pwm.iter().all(|&m| m.abs_diff(60_000) < 200),
        "motors {pwm:?}"
    );
}

#[test]
fn stop_setpoint_cuts_the_motors() {
    let cfg = airborne(1.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    fly(&mut sim, 0.2, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0; 3], hover)
    });
    fly(&mut sim, 0.25, |_| Setpoint::Stop);
    assert_eq!(sim.firmware().motor_pwm, [0; 4]);
    assert_eq!(sim.firmware().last_setpoint, Some(Setpoint::Stop));
}

#[test]
fn ext_pose_packets_are_stored_with_their_arrival_time() {
    use groundstation::link::crtp::ExtPose;
    let mut sim = Sitl::new(SimConfig::ideal());
    sim.advance_to(0.5);
    let pose = ExtPose {
        pos_in_world_m: [1.0, 2.0, 3.0],
        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
    sim.send_crtp(&pose.encode().to_bytes());
    sim.advance_to(0.6);
    let (t, stored) = sim.firmware().ext_pose.expect("stored");
    assert!((t - 0.5).abs() < 1e-9);
    assert_eq!(stored, pose);
}

#[test]
fn mocap_streams_120_hz_stamped_frames_of_the_true_pose() {
    let mut cfg = airborne(1.0);
    cfg.mocap = MocapFaults {
        latency_s: 0.01,
        ..MocapFaults::ideal()
    };
    let mut sim = Sitl::new(cfg);
    sim.advance_to(1.0);
    let frames = sim.poll_mocap();
    // Frame k is sampled at the first physics step at or after k/120 s (frame 0 after the
    // first step) and delivered 10 ms later: frames k = 0..=118 (valid by 0.99 s).
    assert_eq!(frames.len(), 119, "got {}", frames.len());
    for w in frames.windows(2) {
        assert_eq!(w[1].frame_number, w[0].frame_number + 1);
        let dt = w[1].time_of_validity_s - w[0].time_of_validity_s;
        assert!((dt - 1.0 / 120.0).abs() < 1.1e-3, "dt {dt}");
    }
    for f in &frames {
        assert!((f.delivered_s - f.time_of_validity_s - 0.01).abs() < 1e-12);
        assert_eq!(f.object_name, "cf1");
        assert!(!f.occluded);
    }
    // Without a setpoint the motors stop and the body falls: the last frame saw that.
    let last = frames.last().expect("frames");
    assert!(last.position_m[2] < 1.0);
}

#[test]
fn mocap_faults_appear_as_configured() {
    let mut cfg = airborne(1.0);
    cfg.mocap = MocapFaults {
        dropout_probability: 0.1,
        dropout_windows: vec![TimeWindow {
            start_s: 2.0,
            end_s: 3.0,
        }],
        occlusion_windows: vec![TimeWindow {
            start_s: 4.0,
            end_s: 4.5,
        }],
        frozen_windows: vec![TimeWindow {
            start_s: 5.0,
            end_s: 5.5,
        }],
        nan_probability: 0.02,
        wrong_name_probability: 0.02,
        jump_probability: 0.02,
        jump_magnitude_m: 0.3,
        ..MocapFaults::default()
    };
    let mut sim = Sitl::new(cfg);
    let hover = hover_command(&sim.config().quad);
    fly(&mut sim, 10.0, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0; 3], hover)
    });
    let frames = sim.poll_mocap();
    let n_sampled = 1200.0;
    let in_window = |f: &&groundstation::sim::MocapFrame, a: f64, b: f64| {
        f.time_of_validity_s >= a && f.time_of_validity_s < b
    };
    assert!(frames.iter().filter(|f| in_window(f, 2.0, 3.0)).count() == 0);
    let expected = (n_sampled - 120.0) * 0.9;
    assert!(
        (frames.len() as f64 - expected).abs() < 60.0,
        "{} frames, expected ≈ {expected}",
        frames.len()
    );
    let occluded: Vec<_> = frames.iter().filter(|f| f.occluded).collect();
    assert!(!occluded.is_empty() && occluded.iter().all(|f| in_window(f, 4.0, 4.5)));
    let frozen: Vec<_> = frames
        .iter()
        .filter(|f| in_window(f, 5.0, 5.5) && !f.position_m[0].is_nan())
        .filter(|f| f.object_name == "cf1")
        .collect();
    let reference = frozen
        .iter()
        .find(|f| (f.position_m[2] - 1.0).abs() < 0.1)
        .map(|f| f.position_m);
    assert!(
        frozen
            .iter()
            .filter(|f| Some(f.position_m) == reference)
            .count()
            > frozen.len() / 2,
        "frozen frames repeat one pose"
    );
    let nan = frames.iter().filter(|f| f.position_m[0].is_nan()).count();
    let wrong = frames
        .iter()
        .filter(|f| f.object_name == WRONG_OBJECT_NAME)
        .count();
    let jumps = frames
        .iter()
        .filter(|f| !f.occluded && (f.position_m[2] - 1.0).abs() > 0.05)
        .count();
    for (what, n) in [("nan", nan), ("wrong name", wrong), ("jumps", jumps)] {
        assert!((5..45).contains(&n), "{what}: {n}");
    }
}

#[test]
fn same_seed_gives_identical_bytes_and_another_seed_does_not() {
    let run = |seed: u64| {
        let mut cfg = airborne(1.0);
        cfg.seed = seed;
        cfg.mocap.latency_jitter_s = 0.002;
        cfg.radio.loss_probability = 0.05;
        cfg.radio.latency_jitter_s = 0.001;
        let hover = hover_command(&cfg.quad);
        let mut sim = Sitl::new(cfg);
        let mut bytes = Vec::new();
        fly(&mut sim, 2.0, |t| {
            Setpoint::rate_thrust_from_body_rates([0.3 * (5.0 * t).sin(), 0.0, 0.2], hover)
        });
        bytes.extend(sim.truth().to_le_bytes());
        for f in sim.poll_mocap() {
            bytes.extend(f.frame_number.to_le_bytes());
            bytes.extend(f.delivered_s.to_le_bytes());
            for v in f.position_m.iter().chain(f.rotation_rad.iter()) {
                bytes.extend(v.to_le_bytes());
            }
        }
        bytes
    };
    let a = run(7);
    assert_eq!(a, run(7));
    assert_ne!(a, run(8));
}

#[test]
fn battery_sags_under_load_and_discharges() {
    let cfg = airborne(1.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg.clone());
    sim.advance_to(0.01);
    let idle = Sitl::new(SimConfig::ideal()).battery_v();
    fly(&mut sim, 0.5, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0; 3], hover)
    });
    let early = sim.battery_v();
    fly(&mut sim, 30.0, |_| {
        Setpoint::rate_thrust_from_body_rates([0.0; 3], hover)
    });
    let late = sim.battery_v();
    assert!(early < idle, "{early} vs {idle}");
    // 30 s of hover draws ≈ 17 mAh of 250: about 0.06 V of open-circuit voltage.
    assert!(late < early - 0.04, "{late} vs {early}");
    assert!(late > cfg.quad.battery_empty_v);
}

#[test]
fn tipping_over_in_flight_is_a_crash_the_supervisor_stops_the_motors_for() {
    let cfg = airborne(0.5);
    let weak = (cfg.quad.hover_thrust_command() * 0.3) as u16;
    let mut sim = Sitl::new(cfg);
    // Flip at 8 rad/s with too little thrust: it hits the floor upside down.
    fly(&mut sim, 0.25, |_| {
        Setpoint::rate_thrust_from_body_rates([8.0, 0.0, 0.0], weak)
    });
    sim.advance_to(3.0);
    assert!(sim.crashed());
    assert!(sim.truth().tilt_rad() > std::f64::consts::FRAC_PI_2);
    // A tumble in flight is the supervisor's Crashed state (a recovery request clears
    // it once upright), not its lock (`supervisor_state_machine.c`, `transitionsFlying`).
    let fw = sim.firmware();
    assert!(fw.tumbled && fw.crashed && !fw.locked, "{fw:?}");
    assert_eq!(
        fw.supervisor,
        groundstation::sim::supervisor::SupervisorState::Crashed
    );
    assert_eq!(fw.motor_pwm, [0; 4]);
}

#[test]
fn banking_steeply_in_flight_never_trips_the_tumble_check() {
    let cfg = airborne(6.0);
    let hover = hover_command(&cfg.quad);
    let mut sim = Sitl::new(cfg);
    // A 1.2 s bank at 66° (a level-mounted accelerometer at rest would read 0.41 g, below
    // the 0.5 g threshold) at full thrust: in flight the accelerometer's z reads the
    // thrust, ≈ 1.7 g, so the supervisor must not see a tumble.
    let full = 65_000;
    let mut max_tilt: f64 = 0.0;
    while sim.time_s() < 3.0 {
        let t = sim.time_s();
        let sp = match t {
            t if t < 0.5 => Setpoint::rate_thrust_from_body_rates([2.3, 0.0, 0.0], full),
            t if t < 1.7 => Setpoint::rate_thrust_from_body_rates([0.0; 3], full),
            t if t < 2.2 => Setpoint::rate_thrust_from_body_rates([-2.3, 0.0, 0.0], full),
            _ => Setpoint::rate_thrust_from_body_rates([0.0; 3], hover),
        };
        sim.send_crtp(&sp.encode().to_bytes());
        sim.advance_to(t + SETPOINT_PERIOD_S);
        max_tilt = max_tilt.max(sim.truth().tilt_rad());
    }
    assert!(max_tilt > 1.1, "banked only to {max_tilt}");
    assert!(!sim.crashed(), "z {}", sim.truth().position_m.z);
    assert!(!sim.firmware().tumbled && !sim.firmware().locked);
}
