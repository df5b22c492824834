//! Flight-record throughput: how many records a second the MCAP recorder writes (a
//! 100 Hz flight makes ≈1 000 a second), and how fast a file reads back.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};

use groundstation::control::{ControlOutput, FlightPhase, RefPoint, StateEstimate};
use groundstation::daemon::{Record, TruthSample};
use groundstation::field::FieldQuery;
use groundstation::link::LinkStats;
use groundstation::mocap::MocapPose;
use groundstation::record::{read_flight, Recorder, RunMetadata};

/// Ticks per benchmark iteration (10 s of a 100 Hz flight).
const TICKS: u64 = 1000;

/// The records of one tick of a typical SITL flight.
fn tick(k: u64) -> Vec<Record> {
    let t_s = k as f64 * 0.01;
    let p = [t_s.sin(), t_s.cos(), 1.0];
    let q = [0.0, 0.0, 0.0, 1.0];
    let pose = MocapPose {
        t_valid_s: t_s - 0.005,
        frame_number: k as u32,
        position_m: p,
        quat_xyzw: q,
        t_received_s: Some(t_s),
    };
    let estimate = StateEstimate {
        t_s,
        position_m: p,
        velocity_m_s: [0.1, 0.2, 0.0],
        quat_xyzw: q,
    };
    let output = ControlOutput {
        thrust_n: 0.29,
        body_rates_rad_s: [0.01, -0.02, 0.0],
        attitude_rpy_rad: [0.0, 0.01, 0.0],
        accel_cmd_m_s2: [0.1, 0.0, 9.81],
        saturated: false,
    };
    vec![
        Record::MocapRaw { t_s, pose },
        Record::MocapUsed { t_s, pose },
        Record::Estimate { t_s, estimate },
        Record::Field {
            t_s,
            position_m: [p[0], p[1]],
            sample: FieldQuery::Inside {
                value: 1.2,
                grad_value: [0.3, 0.4],
                policy: [-0.3, -0.4],
            },
            clearance_m: Some(0.8),
        },
        Record::Reference {
            t_s,
            reference: RefPoint::hover(p),
        },
        Record::Control {
            t_s,
            output: Some(output),
            dead_reckoning: false,
            setpoint_bytes: vec![0x70; 16],
        },
        Record::Truth {
            t_s,
            truth: TruthSample {
                position_m: p,
                velocity_m_s: [0.1, 0.2, 0.0],
                quat_xyzw: q,
                crashed: false,
            },
        },
        Record::Battery {
            t_s,
            voltage_v: 3.9,
        },
        Record::Link {
            t_s,
            stats: LinkStats {
                sent: k,
                received: k,
                ..LinkStats::default()
            },
        },
        Record::Tick {
            t_s,
            phase: FlightPhase::Following,
            jitter_s: Some(2e-5),
            compute_s: 1e-4,
            compute_cpu_s: None,
        },
    ]
}

fn records(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("tempdir");
    let ticks: Vec<Vec<Record>> = (0..TICKS).map(tick).collect();
    let per_iter = ticks.iter().map(Vec::len).sum::<usize>() as u64;
    let mut group = c.benchmark_group("record");
    group.throughput(Throughput::Elements(per_iter));
    group.sample_size(10);
    let path = dir.path().join("bench.mcap");
    group.bench_function("write_10s_flight", |b| {
        b.iter(|| {
            let handle = Recorder::start(&path, RunMetadata::new("bench")).expect("starts");
            for r in ticks.iter().flatten() {
                handle.push(r.clone());
            }
            let stats = handle.finish().expect("finishes");
            assert_eq!(stats.drops, 0);
        });
    });
    group.bench_function("read_10s_flight", |b| {
        b.iter(|| read_flight(&path).expect("reads").records.len());
    });
    group.finish();
}

criterion_group!(benches, records);
criterion_main!(benches);
