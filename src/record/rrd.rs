//! rerun recordings of flights (the `rerun` feature).
//!
//! Takes a decoded [`FlightLog`] (and, when the run's scene and field files are still
//! there, the field itself); hands on an `.rrd` file holding, on a `flight_time`
//! timeline: the arena walls and obstacles (true and inflated), the mesh coloured by V
//! and policy streamlines, the planned and reference paths, the drone's pose (a
//! body-frame transform carrying a small quadrotor shape), the flown trail, and time
//! series of thrust, body rates, tracking error, clearance, battery and link quality,
//! with the flight events as a text log and a blueprint laying the views out.
//! [`verify_rrd`] reads a recording back with rerun's own decoder and lists what each
//! entity holds.
//!
//! One logger, [`RrdLogger`], does the work for both ways a recording is made: it logs
//! the static scene once when created and then takes the flight's [`Record`]s one at a
//! time, so `replay --rrd` (records read from an MCAP file) and `fly --rerun` (records as
//! they are flown, see [`super::LiveRerun`]) write the same entities on the same timeline.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::time::Duration;

use plotters::style::colors::colormaps::ColorMap;
use plotters::style::colors::colormaps::ViridisRGB;
use rerun::blueprint::components::{PanelState, PlayState};
use rerun::blueprint::{
    Blueprint, BlueprintPanel, Horizontal, SelectionPanel, Spatial3DView, TextLogView, TimePanel,
    TimeSeriesView, Vertical,
};
use rerun::{
    Color, LineStrips3D, Mesh3D, RecordingStream, RecordingStreamBuilder, Scalars, TextLog,
    Transform3D,
};

use super::replay::{FlightLog, TickAssembler, TickRow};
use super::report::load_scene;
use super::LoggedCounts;
use super::{RecordError, SceneOutline};
use crate::control::EventCause;
use crate::field::Field;
use crate::field::FieldQuery;
use crate::record::Record;
use crate::scene::Scene;

/// rerun application id of our recordings.
pub const APPLICATION_ID: &str = "groundstation";
/// The flight-clock timeline.
pub const TIMELINE: &str = "flight_time";
/// Arm length of a Crazyflie 2.x, centre to motor, m (firmware `platform_defaults_cf2.h`,
/// via facts.md).
const ARM_M: f64 = 0.046;
/// The quadrotor shape is drawn this many times its true size, to be seen in a room.
const SHAPE_SCALE: f64 = 2.0;
/// Period of the growing-trail updates, s.
const TRAIL_PERIOD_S: f64 = 0.5;
/// Every how many ticks a trail point is kept.
const TRAIL_DECIMATION: usize = 5;
/// Streamline seeds per arena side.
const STREAMLINE_SEEDS: usize = 9;

/// What [`write_rrd`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct RrdSummary {
    /// The recording.
    pub path: PathBuf,
    /// Ticks logged on the timeline.
    pub ticks: usize,
    /// Drone poses (body transforms) logged.
    pub poses: usize,
    /// Whether the field (mesh, streamlines) was there to draw.
    pub with_field: bool,
}

/// What [`verify_rrd`] read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RrdCheck {
    /// Messages decoded.
    pub messages: usize,
    /// Data messages (Arrow chunks) among them.
    pub data_messages: usize,
    /// Rows in all the data chunks (one per entity and log call, before batching).
    pub data_rows: usize,
    /// Stores announced (the recording and its blueprint).
    pub stores: usize,
    /// What the recording (not its blueprint) holds, per entity path (`/world/drone`).
    pub entities: BTreeMap<String, RrdEntity>,
}

/// What one entity of a recording holds.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RrdEntity {
    /// Archetypes logged (`rerun.archetypes.Transform3D`).
    pub archetypes: BTreeSet<String>,
    /// Components logged (`Mesh3D:vertex_colors`).
    pub components: BTreeSet<String>,
    /// Component types logged (`rerun.components.Translation3D`).
    pub component_types: BTreeSet<String>,
    /// Timelines its temporal rows are on.
    pub timelines: BTreeSet<String>,
    /// Static rows.
    pub static_rows: usize,
    /// Rows on a timeline.
    pub temporal_rows: usize,
}

/// What a recording draws before the first record: the room (from the run's metadata)
/// and, when it is at hand, the field with its scene.
#[derive(Debug, Clone, Copy, Default)]
pub struct StaticScene<'a> {
    /// Walls, obstacles (true and inflated), goal, planned path.
    pub outline: Option<&'a SceneOutline>,
    /// The field flown and its scene (mesh coloured by V, streamlines).
    pub field: Option<(&'a Field, &'a Scene)>,
}

fn rerr(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> RecordError + '_ {
    move |e| RecordError::Rerun {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

fn f3(p: [f64; 3]) -> [f32; 3] {
    p.map(|v| v as f32)
}

fn rings_3d(rings: &[Vec<[f64; 2]>], z_m: f64) -> Vec<Vec<[f32; 3]>> {
    rings
        .iter()
        .map(|r| {
            r.iter()
                .chain(r.first())
                .map(|p| f3([p[0], p[1], z_m]))
                .collect()
        })
        .collect()
}

/// The layout the viewer opens on: the 3D room left, time series and events right, the
/// side panels folded away, and the time cursor following the newest data (the live
/// drone while flying; the end of the flight, whole trail drawn, for a file).
fn blueprint() -> Blueprint {
    Blueprint::new(Horizontal::new([
        Spatial3DView::new("room").with_origin("/world").into(),
        Vertical::new([
            TimeSeriesView::new("thrust")
                .with_origin("/plots/thrust_n")
                .into(),
            TimeSeriesView::new("body rates")
                .with_origin("/plots/body_rates_rad_s")
                .into(),
            TimeSeriesView::new("tracking error and clearance")
                .with_origin("/plots/distance_m")
                .into(),
            TimeSeriesView::new("link and battery")
                .with_origin("/plots/link")
                .into(),
            TextLogView::new("events").with_origin("/events").into(),
        ])
        .into(),
    ]))
    .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
    .with_time_panel(
        TimePanel::new()
            .with_state(PanelState::Collapsed)
            .with_timeline(TIMELINE)
            .with_play_state(PlayState::Following),
    )
}

/// The world's z-up frame.
fn log_frame(rec: &RecordingStream, path: &Path) -> Result<(), RecordError> {
    rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
        .map_err(|e| rerr(path)(&e))
}

/// The quadrotor shape carried by a drone's pose.
fn log_shape(rec: &RecordingStream, names: &EntityNames, path: &Path) -> Result<(), RecordError> {
    rec.log_static(format!("{}/shape", names.drone), &quad_shape())
        .map_err(|e| rerr(path)(&e))
}

/// The room of one flight: walls, inflated boundary, goal and planned path.
fn log_room(rec: &RecordingStream, outline: &SceneOutline, path: &Path) -> Result<(), RecordError> {
    log_walls(rec, outline, path)?;
    log_goal_and_plan(rec, outline, &EntityNames::single(), path)
}

/// The walls (floor and flight height) and the planner's inflated boundary.
fn log_walls(
    rec: &RecordingStream,
    outline: &SceneOutline,
    path: &Path,
) -> Result<(), RecordError> {
    let err = rerr(path);
    let h = outline.height_m;
    let mut walls = rings_3d(&outline.free_boundary_m, 0.0);
    walls.extend(rings_3d(&outline.free_boundary_m, h));
    rec.log_static(
        "world/room/walls",
        &LineStrips3D::new(walls)
            .with_colors([Color::from_rgb(40, 40, 40)])
            .with_radii([0.006f32]),
    )
    .map_err(|e| err(&e))?;
    rec.log_static(
        "world/room/inflated",
        &LineStrips3D::new(rings_3d(&outline.config_boundary_m, h))
            .with_colors([Color::from_rgb(230, 150, 60)])
            .with_radii([0.003f32]),
    )
    .map_err(|e| err(&e))?;
    Ok(())
}

/// The goal disk and the planned path of `outline`, under `names`' room and paths.
fn log_goal_and_plan(
    rec: &RecordingStream,
    outline: &SceneOutline,
    names: &EntityNames,
    path: &Path,
) -> Result<(), RecordError> {
    let err = rerr(path);
    let h = outline.height_m;
    let g = outline.goal;
    let circle: Vec<[f32; 3]> = (0..=48)
        .map(|k| {
            let a = std::f64::consts::TAU * f64::from(k) / 48.0;
            f3([
                g.position[0] + g.radius_m * a.cos(),
                g.position[1] + g.radius_m * a.sin(),
                h,
            ])
        })
        .collect();
    rec.log_static(
        names.goal.as_str(),
        &LineStrips3D::new([circle]).with_colors([Color::from_rgb(30, 170, 60)]),
    )
    .map_err(|e| err(&e))?;
    if !outline.planned_path_m.is_empty() {
        let planned: Vec<[f32; 3]> = outline
            .planned_path_m
            .iter()
            .map(|p| f3([p[0], p[1], h]))
            .collect();
        rec.log_static(
            names.planned.as_str(),
            &LineStrips3D::new([planned]).with_colors([Color::from_rgb(120, 200, 240)]),
        )
        .map_err(|e| err(&e))?;
    }
    Ok(())
}

/// The field's mesh on the floor coloured by V, and its streamlines at flight height.
fn log_field(
    rec: &RecordingStream,
    field: &Field,
    scene: &crate::scene::Scene,
    entity: &str,
    path: &Path,
) -> Result<(), RecordError> {
    let err = rerr(path);
    let mesh = field.mesh();
    let values = field.value();
    let vmax = values.iter().copied().fold(0.0f64, f64::max).max(1e-12);
    let positions: Vec<[f32; 3]> = mesh.nodes.iter().map(|p| f3([p[0], p[1], 0.0])).collect();
    let colors: Vec<Color> = values
        .iter()
        .map(|v| {
            let c = ViridisRGB.get_color((v / vmax).clamp(0.0, 1.0));
            Color::from_rgb(c.0, c.1, c.2)
        })
        .collect();
    let triangles: Vec<[u32; 3]> = mesh.triangles.clone();
    rec.log_static(
        format!("{entity}/mesh"),
        &Mesh3D::new(positions)
            .with_triangle_indices(triangles)
            .with_vertex_colors(colors),
    )
    .map_err(|e| err(&e))?;
    let h = scene.flight.height_m;
    let lines: Vec<Vec<[f32; 3]>> = crate::plot::streamlines(field, scene, STREAMLINE_SEEDS)
        .iter()
        .map(|l| l.iter().map(|p| f3([p[0], p[1], h])).collect())
        .collect();
    rec.log_static(
        format!("{entity}/streamlines"),
        &LineStrips3D::new(lines)
            .with_colors([Color::from_unmultiplied_rgba(250, 250, 250, 110)])
            .with_radii([0.0015f32]),
    )
    .map_err(|e| err(&e))
}

/// A quadrotor in X layout in its body frame: two crossed arms and four rotor discs.
fn quad_shape() -> LineStrips3D {
    let arm = ARM_M * SHAPE_SCALE;
    let d = arm / std::f64::consts::SQRT_2;
    let tips = [[d, d], [-d, -d], [d, -d], [-d, d]];
    let mut strips: Vec<Vec<[f32; 3]>> = vec![
        vec![
            f3([tips[0][0], tips[0][1], 0.0]),
            f3([tips[1][0], tips[1][1], 0.0]),
        ],
        vec![
            f3([tips[2][0], tips[2][1], 0.0]),
            f3([tips[3][0], tips[3][1], 0.0]),
        ],
    ];
    let r = arm / 2.0;
    for t in tips {
        strips.push(
            (0..=16)
                .map(|k| {
                    let a = std::f64::consts::TAU * f64::from(k) / 16.0;
                    f3([t[0] + r * a.cos(), t[1] + r * a.sin(), 0.0])
                })
                .collect(),
        );
    }
    // A nose marker along body x.
    strips.push(vec![f3([0.0, 0.0, 0.0]), f3([arm, 0.0, 0.0])]);
    LineStrips3D::new(strips)
        .with_colors([Color::from_rgb(200, 30, 30)])
        .with_radii([0.004f32])
}

fn log_scalar(
    rec: &RecordingStream,
    entity: &str,
    value: f64,
    path: &Path,
) -> Result<(), RecordError> {
    rec.log(entity, &Scalars::single(value))
        .map_err(|e| rerr(path)(&e))
}

/// The drone's pose in a tick: the SITL truth where there is one, else the estimate.
fn pose_of(row: &TickRow) -> Option<([f64; 3], [f64; 4])> {
    row.truth
        .map(|t| (t.position_m, t.quat_xyzw))
        .or(row.estimate.map(|e| (e.position_m, e.quat_xyzw)))
}

/// The entity paths of one drone's part of a recording: the one drone's own
/// (`world/drone`, `plots/thrust_n`, …), or a mission drone's under its name
/// (`world/drones/cf1`, `plots/thrust_n/cf1`, …) so each time-series view shows every
/// drone's line.
#[derive(Debug, Clone, PartialEq)]
struct EntityNames {
    drone: String,
    flown: String,
    reference: String,
    planned: String,
    goal: String,
    /// Appended to each plot's entity path (`""` or `/cf1`).
    plot_suffix: String,
    /// Put before each event's text (`""` or `cf1: `).
    event_prefix: String,
}

impl EntityNames {
    fn single() -> Self {
        Self {
            drone: "world/drone".into(),
            flown: "world/paths/flown".into(),
            reference: "world/paths/reference".into(),
            planned: "world/paths/planned".into(),
            goal: "world/room/goal".into(),
            plot_suffix: String::new(),
            event_prefix: String::new(),
        }
    }

    fn of_drone(name: &str) -> Self {
        Self {
            drone: format!("world/drones/{name}"),
            flown: format!("world/paths/{name}/flown"),
            reference: format!("world/paths/{name}/reference"),
            planned: format!("world/paths/{name}/planned"),
            goal: format!("world/goals/{name}"),
            plot_suffix: format!("/{name}"),
            event_prefix: format!("{name}: "),
        }
    }

    fn plot(&self, entity: &str) -> String {
        format!("{entity}{}", self.plot_suffix)
    }
}

/// Logs one tick's pose and time series at its time; says whether a pose was logged.
fn log_tick(
    rec: &RecordingStream,
    row: &TickRow,
    names: &EntityNames,
    path: &Path,
) -> Result<bool, RecordError> {
    let err = rerr(path);
    rec.set_duration_secs(TIMELINE, row.t_s);
    let pose = pose_of(row);
    if let Some((p, q)) = pose {
        let transform = Transform3D::from_translation_rotation(
            f3(p),
            rerun::Quaternion::from_xyzw(q.map(|v| v as f32)),
        );
        rec.log(names.drone.as_str(), &transform)
            .map_err(|e| err(&e))?;
    }
    if let Some(c) = row.control {
        log_scalar(rec, &names.plot("plots/thrust_n"), c.thrust_n, path)?;
        for (axis, v) in ["x", "y", "z"].iter().zip(c.body_rates_rad_s) {
            let entity = format!("plots/body_rates_rad_s{}/{axis}", names.plot_suffix);
            log_scalar(rec, &entity, v, path)?;
        }
    }
    if let (Some(r), Some(p)) = (row.reference, row.position_m()) {
        let e: f64 = (0..3)
            .map(|i| (r.position_m[i] - p[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        log_scalar(rec, &names.plot("plots/distance_m/tracking_error"), e, path)?;
    }
    if let Some((sample, clearance)) = row.field {
        if let Some(c) = clearance {
            log_scalar(rec, &names.plot("plots/distance_m/clearance"), c, path)?;
        }
        if let FieldQuery::Inside { value, .. } = sample {
            log_scalar(rec, &names.plot("plots/field_value"), value, path)?;
        }
    }
    if let Some(q) = row.link.and_then(|l| l.link_quality) {
        log_scalar(rec, &names.plot("plots/link/quality"), q, path)?;
    }
    if let Some(v) = row.battery_v {
        log_scalar(rec, &names.plot("plots/link/battery_v"), v, path)?;
    }
    Ok(pose.is_some())
}

/// A growing path: every [`TRAIL_DECIMATION`]-th point kept, the whole strip (with the
/// newest point) logged every [`TRAIL_PERIOD_S`] and once more at the end.
#[derive(Debug)]
struct GrowingPath {
    entity: String,
    color: Color,
    radius_m: f32,
    kept: Vec<[f32; 3]>,
    seen: usize,
    last: Option<[f32; 3]>,
    next_log_s: f64,
}

impl GrowingPath {
    fn new(entity: String, color: Color, radius_m: f32) -> Self {
        Self {
            entity,
            color,
            radius_m,
            kept: Vec::new(),
            seen: 0,
            last: None,
            next_log_s: f64::NEG_INFINITY,
        }
    }

    fn strip(&self) -> LineStrips3D {
        let mut strip = self.kept.clone();
        strip.extend(self.last.filter(|p| self.kept.last() != Some(p)));
        LineStrips3D::new([strip])
            .with_colors([self.color])
            .with_radii([self.radius_m])
    }

    /// Adds `p` seen at `t_s` (the stream's time is already set there).
    fn push(
        &mut self,
        rec: &RecordingStream,
        t_s: f64,
        p: [f64; 3],
        path: &Path,
    ) -> Result<(), RecordError> {
        let p = f3(p);
        if self.seen.is_multiple_of(TRAIL_DECIMATION) {
            self.kept.push(p);
        }
        self.seen += 1;
        self.last = Some(p);
        if t_s >= self.next_log_s {
            self.next_log_s = t_s + TRAIL_PERIOD_S;
            rec.log(self.entity.as_str(), &self.strip())
                .map_err(|e| rerr(path)(&e))?;
        }
        Ok(())
    }

    /// Logs the whole path (at the stream's current time).
    fn finish(&self, rec: &RecordingStream, path: &Path) -> Result<(), RecordError> {
        if self.last.is_none() {
            return Ok(());
        }
        rec.log(self.entity.as_str(), &self.strip())
            .map_err(|e| rerr(path)(&e))
    }
}

/// One drone's part of a recording: its entity paths, the tick it is gathering and its
/// growing paths.
#[derive(Debug)]
struct Track {
    names: EntityNames,
    ticks: TickAssembler,
    trail: GrowingPath,
    reference: GrowingPath,
    last_t_s: f64,
}

impl Track {
    fn new(names: EntityNames) -> Self {
        Self {
            trail: GrowingPath::new(names.flown.clone(), Color::from_rgb(220, 40, 40), 0.004),
            reference: GrowingPath::new(
                names.reference.clone(),
                Color::from_rgb(60, 110, 230),
                0.003,
            ),
            names,
            ticks: TickAssembler::default(),
            last_t_s: 0.0,
        }
    }
}

/// Logs a flight into a rerun recording stream, record by record (see the module
/// documentation): the shared core of `replay --rrd` and `fly --rerun`. A mission's
/// logger ([`RrdLogger::new_mission`]) keeps one track per drone.
pub struct RrdLogger {
    rec: RecordingStream,
    label: PathBuf,
    tracks: Vec<Track>,
    counts: LoggedCounts,
}

impl RrdLogger {
    /// A recording stream builder with our application id and blueprint; the caller
    /// picks the sink (`save`, `connect_grpc_opts`).
    pub fn builder() -> RecordingStreamBuilder {
        RecordingStreamBuilder::new(APPLICATION_ID).with_blueprint(blueprint())
    }

    /// Takes `rec` (its sink named by `label` in errors) and logs the static scene.
    pub fn new(
        rec: RecordingStream,
        label: impl Into<PathBuf>,
        scene: StaticScene<'_>,
    ) -> Result<Self, RecordError> {
        let label = label.into();
        log_frame(&rec, &label)?;
        if let Some(outline) = scene.outline {
            log_room(&rec, outline, &label)?;
        }
        if let Some((field, field_scene)) = scene.field {
            log_field(&rec, field, field_scene, "world/field", &label)?;
        }
        let track = Track::new(EntityNames::single());
        log_shape(&rec, &track.names, &label)?;
        Ok(Self {
            rec,
            label,
            tracks: vec![track],
            counts: LoggedCounts::default(),
        })
    }

    /// A logger for a mission's drones: the room of `outline` once, then per drone (in
    /// the order given, with its outline's goal and planned path) a track under its
    /// name. Feed it with [`RrdLogger::log_drone`].
    pub fn new_mission(
        rec: RecordingStream,
        label: impl Into<PathBuf>,
        outline: Option<&SceneOutline>,
        drones: &[(&str, Option<&SceneOutline>)],
    ) -> Result<Self, RecordError> {
        let label = label.into();
        log_frame(&rec, &label)?;
        if let Some(outline) = outline {
            log_walls(&rec, outline, &label)?;
        }
        let mut tracks = Vec::new();
        for (name, own) in drones {
            let track = Track::new(EntityNames::of_drone(name));
            log_shape(&rec, &track.names, &label)?;
            if let Some(o) = own {
                log_goal_and_plan(&rec, o, &track.names, &label)?;
            }
            tracks.push(track);
        }
        Ok(Self {
            rec,
            label,
            tracks,
            counts: LoggedCounts::default(),
        })
    }

    fn log_row(&mut self, drone: usize, row: &TickRow) -> Result<(), RecordError> {
        let path = &self.label;
        let track = &mut self.tracks[drone];
        if log_tick(&self.rec, row, &track.names, path)? {
            self.counts.poses += 1;
        }
        self.counts.ticks += 1;
        track.last_t_s = row.t_s;
        if let Some(p) = row.position_m() {
            track.trail.push(&self.rec, row.t_s, p, path)?;
        }
        if let Some(r) = row.reference {
            track
                .reference
                .push(&self.rec, row.t_s, r.position_m, path)?;
        }
        Ok(())
    }

    /// Takes in one record of the flight. A tick is logged once its last record is in
    /// (when the next stamp starts, or at [`RrdLogger::finish`]); events at once.
    pub fn log(&mut self, record: &Record) -> Result<(), RecordError> {
        self.log_drone(0, record)
    }

    /// [`RrdLogger::log`] for the mission's drone `drone` (its index in
    /// [`RrdLogger::new_mission`]'s list).
    pub fn log_drone(&mut self, drone: usize, record: &Record) -> Result<(), RecordError> {
        if drone >= self.tracks.len() {
            return Err(rerr(&self.label)(&format!(
                "drone {drone} of a recording of {}",
                self.tracks.len()
            )));
        }
        self.counts.records += 1;
        if let Some(row) = self.tracks[drone].ticks.push(record) {
            self.log_row(drone, &row)?;
        }
        if let Record::Event { event } = record {
            self.rec.set_duration_secs(TIMELINE, event.t_s);
            let level = if matches!(event.cause, EventCause::Failsafe(_)) {
                "WARN"
            } else {
                "INFO"
            };
            let text = format!("{}{event}", self.tracks[drone].names.event_prefix);
            self.rec
                .log("events", &TextLog::new(text).with_level(level))
                .map_err(|e| rerr(&self.label)(&e))?;
        }
        Ok(())
    }

    /// Logs the last tick and the whole paths, and flushes the sink (waiting at most
    /// `flush_timeout`, or until done when `None`).
    pub fn finish(mut self, flush_timeout: Option<Duration>) -> Result<LoggedCounts, RecordError> {
        for drone in 0..self.tracks.len() {
            if let Some(row) = std::mem::take(&mut self.tracks[drone].ticks).finish() {
                self.log_row(drone, &row)?;
            }
            let track = &self.tracks[drone];
            self.rec.set_duration_secs(TIMELINE, track.last_t_s);
            track.trail.finish(&self.rec, &self.label)?;
            track.reference.finish(&self.rec, &self.label)?;
        }
        let err = rerr(&self.label);
        match flush_timeout {
            Some(t) => self.rec.flush_with_timeout(t).map_err(|e| err(&e))?,
            None => self.rec.flush_blocking().map_err(|e| err(&e))?,
        }
        Ok(self.counts)
    }
}

/// Writes `log` as a rerun recording at `out`.
pub fn write_rrd(log: &FlightLog, out: &Path) -> Result<RrdSummary, RecordError> {
    let meta = log.summary.metadata.as_ref();
    let rec = RrdLogger::builder().save(out).map_err(|e| rerr(out)(&e))?;
    let scene = meta.and_then(|m| load_scene(m.scene_file.as_deref(), m.scene_sha256.as_deref()));
    let field = meta
        .and_then(|m| m.field_file.as_deref())
        .and_then(|f| Field::load(Path::new(f)).ok());
    let field_scene = field.as_ref().zip(scene.as_ref());
    let mut logger = RrdLogger::new(
        rec,
        out,
        StaticScene {
            outline: meta.and_then(|m| m.scene.as_ref()),
            field: field_scene,
        },
    )?;
    for r in &log.records {
        logger.log(r)?;
    }
    let counts = logger.finish(None)?;
    Ok(RrdSummary {
        path: out.to_path_buf(),
        ticks: counts.ticks,
        poses: counts.poses,
        with_field: field_scene.is_some(),
    })
}

/// Reads `path` with rerun's own `.rrd` decoder and lists what it holds.
pub fn verify_rrd(path: &Path) -> Result<RrdCheck, RecordError> {
    let err = rerr(path);
    let file = std::fs::File::open(path).map_err(|e| RecordError::io(path, e))?;
    let decoder = re_log_encoding::DecoderApp::decode_eager(std::io::BufReader::new(file))
        .map_err(|e| err(&e))?;
    let mut check = RrdCheck {
        messages: 0,
        data_messages: 0,
        data_rows: 0,
        stores: 0,
        entities: BTreeMap::new(),
    };
    for msg in decoder {
        let msg = msg.map_err(|e| err(&e))?;
        check.messages += 1;
        match msg {
            rerun::log::LogMsg::ArrowMsg(store, arrow) => {
                check.data_messages += 1;
                check.data_rows += arrow.batch.num_rows();
                if store.kind() == rerun::StoreKind::Recording {
                    let chunk = rerun::log::Chunk::from_arrow_msg(&arrow).map_err(|e| err(&e))?;
                    take_inventory(&mut check.entities, &chunk);
                }
            }
            rerun::log::LogMsg::SetStoreInfo(..) => check.stores += 1,
            _ => {}
        }
    }
    Ok(check)
}

fn take_inventory(entities: &mut BTreeMap<String, RrdEntity>, chunk: &rerun::log::Chunk) {
    let entity = entities.entry(chunk.entity_path().to_string()).or_default();
    for d in chunk.component_descriptors() {
        if let Some(a) = d.archetype {
            entity.archetypes.insert(a.to_string());
        }
        entity.components.insert(d.component.to_string());
        if let Some(t) = d.component_type {
            entity.component_types.insert(t.to_string());
        }
    }
    if chunk.is_static() {
        entity.static_rows += chunk.num_rows();
    } else {
        entity.temporal_rows += chunk.num_rows();
        entity
            .timelines
            .extend(chunk.timelines().keys().map(ToString::to_string));
    }
}

/// Opens `path` in a rerun viewer (the `rerun` executable of the `rerun-sdk` Python
/// package, same version as this SDK) without waiting for it.
pub fn spawn_viewer(path: &Path) -> Result<(), RecordError> {
    std::process::Command::new("rerun")
        .arg(path)
        .spawn()
        .map(|_| ())
        .map_err(|e| RecordError::Rerun {
            path: path.to_path_buf(),
            reason: format!("starting the viewer `rerun`: {e}"),
        })
}

/// Reads the flight file `mcap` (drone `drone` of a mission record) and writes it as a
/// rerun recording at `rrd` (the `groundstation replay --rrd` command).
pub fn convert(mcap: &Path, rrd: &Path, drone: Option<&str>) -> Result<RrdSummary, RecordError> {
    match super::read_drone(mcap, drone) {
        Ok(log) => write_rrd(&log, rrd),
        Err(RecordError::Mission { .. }) if drone.is_none() => {
            write_mission_rrd(&super::read_mission(mcap)?, rrd)
        }
        Err(e) => Err(e),
    }
}

/// The room outline a flight's metadata carries.
fn outline_of(log: &FlightLog) -> Option<&SceneOutline> {
    log.summary.metadata.as_ref().and_then(|m| m.scene.as_ref())
}

/// Writes a mission's flights (as [`super::read_mission`] gives them) as one rerun
/// recording at `out`: the room once, each drone's pose, trail, reference, goal and
/// planned path under its name, its time series beside the others'.
pub fn write_mission_rrd(
    flights: &[(String, FlightLog)],
    out: &Path,
) -> Result<RrdSummary, RecordError> {
    let rec = RrdLogger::builder().save(out).map_err(|e| rerr(out)(&e))?;
    let drones: Vec<(&str, Option<&SceneOutline>)> = flights
        .iter()
        .map(|(name, log)| (name.as_str(), outline_of(log)))
        .collect();
    let room = flights.first().and_then(|(_, log)| outline_of(log));
    // Each drone's own field (planned for its goal), where its file is still there.
    let mut with_field = false;
    for (name, log) in flights {
        let meta = log.summary.metadata.as_ref();
        let scene =
            meta.and_then(|m| load_scene(m.scene_file.as_deref(), m.scene_sha256.as_deref()));
        let field = meta
            .and_then(|m| m.field_file.as_deref())
            .and_then(|f| Field::load(Path::new(f)).ok());
        if let (Some(field), Some(scene)) = (field, scene) {
            log_field(&rec, &field, &scene, &format!("world/fields/{name}"), out)?;
            with_field = true;
        }
    }
    let mut logger = RrdLogger::new_mission(rec, out, room, &drones)?;
    for (i, (_, log)) in flights.iter().enumerate() {
        for r in &log.records {
            logger.log_drone(i, r)?;
        }
    }
    let counts = logger.finish(None)?;
    Ok(RrdSummary {
        path: out.to_path_buf(),
        ticks: counts.ticks,
        poses: counts.poses,
        with_field,
    })
}
