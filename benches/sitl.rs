//! Real-time factor of the SITL: a 10 s hover with 100 Hz setpoints, 120 Hz mocap with
//! the default faults and mocap polling, as the daemon drives it. Criterion reports the
//! time per 10 s flight; the real-time factor is 10 s divided by it (also printed once).

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use groundstation::link::crtp::Setpoint;
use groundstation::sim::{SimConfig, Sitl};

const FLIGHT_S: f64 = 10.0;

fn hover_flight() -> f64 {
    let cfg = SimConfig {
        initial_position_m: [0.0, 0.0, 1.0],
        ..SimConfig::default()
    };
    let hover = cfg.quad.hover_thrust_command().round() as u16;
    let mut sim = Sitl::new(cfg);
    let mut frames = 0usize;
    while sim.time_s() < FLIGHT_S {
        let t = sim.time_s();
        let packet = Setpoint::rate_thrust_from_body_rates([0.0; 3], hover).encode();
        sim.send_crtp(&packet.to_bytes());
        sim.advance_to(t + 0.01);
        frames += sim.poll_mocap().len();
        black_box(sim.poll_crtp());
    }
    black_box(frames);
    sim.truth().position_m.z
}

fn bench(c: &mut Criterion) {
    let start = Instant::now();
    black_box(hover_flight());
    let wall = start.elapsed().as_secs_f64();
    eprintln!(
        "sitl hover: {FLIGHT_S} s simulated in {:.4} s wall: real-time factor {:.0}x",
        wall,
        FLIGHT_S / wall
    );
    let mut group = c.benchmark_group("sitl");
    group.sample_size(10);
    // One element = one simulated second.
    group.throughput(Throughput::Elements(FLIGHT_S as u64));
    group.bench_function("hover_10s", |b| b.iter(hover_flight));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
