//! Control tick compute: one mocap pose in, the exact setpoint bytes out (estimator,
//! reference, controller, state machine, encoder), mid-flight in an empty-room field.
//! Target: ≤ 50 µs p99. Loop jitter of a paced run is reported by `fly` itself
//! (`FlightSummary::jitter`).
//!
//! The second group ticks as the paced daemon does, once per 10 ms period with the
//! thread asleep in between, on case1's planned field: cold, and warmed the way the
//! daemon's deadline thread warms itself (a copy of the pilot ticked at the coming
//! deadline and its setpoint encoded, just before the tick).

use criterion::{criterion_group, criterion_main, Criterion};
use std::time::{Duration, Instant};

use groundstation::control::{
    ControlConfig, FlightPhase, Mission, Pilot, ReferenceMode, TickInput,
};
use groundstation::field::{FieldQuery, NavigationField};
use groundstation::mocap::MocapPose;
use groundstation::plan::{plan, PlanOptions};
use groundstation::scene::{ClearanceMap, Goal, Point2, Scene};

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
            pilot.tick(&TickInput::flying(t, &p), &Cone, &Cone);
        };
        while pilot.phase() != FlightPhase::Following && t < 20.0 {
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
                        let out = pilot.tick(&TickInput::flying(t_follow, &p), &Cone, &Cone);
                        std::hint::black_box(out.setpoint.map(|s| s.encode().to_bytes()))
                    },
                    criterion::BatchSize::SmallInput,
                );
            },
        );
    }
}

/// A pose at `p` with a tenth of a millimetre of deterministic jitter (identical poses in
/// a row would read as a frozen tracker).
fn jittered_pose(t: f64, frame: u32, p: [f64; 3]) -> MocapPose {
    MocapPose {
        t_valid_s: t,
        frame_number: frame,
        position_m: [p[0] + 1e-4 * (1000.0 * t).sin(), p[1], p[2]],
        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        t_received_s: None,
    }
}

/// A case1 flight whose vehicle follows its reference exactly: the pilot, the next
/// pose's position and the clock, advanced one 10 ms period per [`Self::step`].
#[derive(Clone)]
struct PerfectFlight {
    pilot: Pilot,
    at: [f64; 3],
    t: f64,
    frame: u32,
}

impl PerfectFlight {
    fn step(&mut self, field: &dyn NavigationField, room: &dyn ClearanceMap) {
        let poses = [jittered_pose(self.t, self.frame, self.at)];
        let out = self
            .pilot
            .tick(&TickInput::flying(self.t, &poses), field, room);
        std::hint::black_box(out.setpoint.map(|s| s.encode().to_bytes()));
        if let Some(e) = self.pilot.estimate_at(self.t + 0.01) {
            self.at = [
                e.position_m[0],
                e.position_m[1],
                e.position_m[2].clamp(0.0, 1.0),
            ];
        }
        if let Some(r) = out.reference.as_ref() {
            self.at = [r.position_m[0], r.position_m[1], r.position_m[2].min(1.0)];
        }
        self.t += 0.01;
        self.frame += 1;
    }
}

fn cold_tick(c: &mut Criterion) {
    let scene =
        Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/case1.toml"))
            .expect("case1");
    let field = plan(&scene, &PlanOptions::default()).expect("plans");
    let mission = Mission {
        goal: scene.goal,
        height_m: 1.0,
        max_speed_m_s: 0.5,
        robot_radius_m: scene.flight.robot_radius_m,
        mode: ReferenceMode::Trajectory,
    };
    let start = scene.flight.start.expect("case1 has a start");
    let mut flight = PerfectFlight {
        pilot: Pilot::new(ControlConfig::default(), mission).expect("valid"),
        at: [start[0], start[1], 0.0],
        t: 0.0,
        frame: 0,
    };
    while flight.pilot.phase() != FlightPhase::Following && flight.t < 20.0 {
        flight.step(&field, &scene);
    }
    // A second into following, on the way.
    for _ in 0..100 {
        flight.step(&field, &scene);
    }
    assert_eq!(flight.pilot.phase(), FlightPhase::Following);
    let mut group = c.benchmark_group("control tick after 10 ms asleep (case1 planned field)");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(12));
    for warmed in [false, true] {
        let name = if warmed { "warmed" } else { "cold" };
        group.bench_function(name, |b| {
            b.iter_custom(|iters| {
                let mut f = flight.clone();
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    std::thread::sleep(Duration::from_millis(10));
                    if warmed {
                        f.clone().step(&field, &scene);
                    }
                    let started = Instant::now();
                    f.step(&field, &scene);
                    total += started.elapsed();
                    if f.pilot.phase() != FlightPhase::Following {
                        f = flight.clone();
                    }
                }
                total
            });
        });
    }
    group.finish();
}

criterion_group!(benches, tick, cold_tick);
criterion_main!(benches);
