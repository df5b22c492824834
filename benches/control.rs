//! Control tick compute: one mocap pose in, the exact setpoint bytes out (estimator,
//! reference, controller, state machine, encoder), mid-flight in an empty-room field.
//! Target: ≤ 50 µs p99. Loop jitter of a paced run is reported by `fly` itself
//! (`FlightSummary::jitter`).

use criterion::{criterion_group, criterion_main, Criterion};
use groundstation::control::{ControlConfig, Mission, Pilot, ReferenceMode, TickInput};
use groundstation::field::{FieldQuery, NavigationField};
use groundstation::mocap::MocapPose;
use groundstation::scene::{ClearanceMap, Goal, Point2};

struct Cone;

impl NavigationField for Cone {
    fn query(&self, p: Point2) -> FieldQuery {
        let (dx, dy) = (1.0 - p[0], 1.0 - p[1]);
        let n = dx.hypot(dy).max(1e-12);
        FieldQuery::Inside {
            value: n,
            grad_value: [-dx / n, -dy / n],
            policy: [dx / n, dy / n],
        }
    }
}

impl ClearanceMap for Cone {
    fn clearance_m(&self, p: Point2) -> f64 {
        (1.5 - p[0].abs()).min(1.5 - p[1].abs())
    }
}

fn tick(c: &mut Criterion) {
    for mode in [ReferenceMode::Trajectory, ReferenceMode::Reactive] {
        let mission = Mission {
            goal: Goal {
                position: [1.0, 1.0],
                radius_m: 0.1,
            },
            height_m: 1.0,
            max_speed_m_s: 0.5,
            robot_radius_m: 0.05,
            mode,
        };
        let mut pilot = Pilot::new(ControlConfig::default(), mission).expect("valid");
        let pose = |t: f64, z: f64| MocapPose {
            t_valid_s: t,
            frame_number: 0,
            position_m: [-1.0, -1.0, z],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            t_received_s: None,
        };
        // Bring the pilot to Following (take-off references a perfect hover).
        let mut t = 0.0;
        let tick_at = |pilot: &mut Pilot, t: f64, z: f64| {
            let p = [pose(t, z)];
            let input = TickInput {
                now_s: t,
                poses: &p,
                battery_v: None,
                link_silent_s: None,
                operator: groundstation::control::OperatorRequest::Fly,
                velocity_filter: None,
            };
            pilot.tick(&input, &Cone, &Cone);
        };
        while pilot.phase() != groundstation::control::FlightPhase::Following && t < 20.0 {
            let z = pilot.estimate_at(t).map_or(0.0, |e| e.position_m[2]);
            tick_at(&mut pilot, t, z.max(0.0));
            t += 0.01;
        }
        // Each sample ticks a fresh copy of the pilot 0.5 s into Following.
        for _ in 0..50 {
            tick_at(&mut pilot, t, 1.0);
            t += 0.01;
        }
        let t_follow = t;
        c.bench_function(
            &format!("control tick ({mode}): pose in, setpoint bytes out"),
            |b| {
                b.iter_batched(
                    || pilot.clone(),
                    |mut pilot| {
                        let p = [pose(t_follow, 1.0)];
                        let input = TickInput {
                            now_s: t_follow,
                            poses: &p,
                            battery_v: None,
                            link_silent_s: None,
                            operator: groundstation::control::OperatorRequest::Fly,
                            velocity_filter: None,
                        };
                        let out = pilot.tick(&input, &Cone, &Cone);
                        std::hint::black_box(out.setpoint.map(|s| s.encode().to_bytes()))
                    },
                    criterion::BatchSize::SmallInput,
                );
            },
        );
    }
}

criterion_group!(benches, tick);
criterion_main!(benches);
