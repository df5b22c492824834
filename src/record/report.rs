//! Flight reports: the figures a person judges a flight by, and its pictures.
//!
//! Takes a flight file (complete or recovered) and an output folder; hands on a
//! [`ReportSummary`] (duration, goal error, minimum clearance, tracking RMS, loop
//! jitter, recorder drops, failsafes) computed from the records alone, the same way the
//! daemon's end-of-flight summary computes them, and writes PNGs: the top-down path
//! (over the planned field, drawn by [`crate::plot`], when the run's scene and field
//! files are still there; over the scene outline stored in the file otherwise), the
//! tracking error and clearance over time, and the collective thrust over time.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use super::replay::{read_drone, read_flight, read_mission, FlightLog, ReplaySummary, TickRow};
use super::{RecordError, SceneOutline};
use crate::control::{EventCause, FlightPhase};
use crate::field::Field;
use crate::plot::{render_field_png, PlotOptions};
use crate::record::{JitterSummary, Record};
use crate::scene::{ClearanceMap, Point2, Scene};

/// Heights below which the vehicle counts as on the ground for clearance, m (as the
/// daemon's summary).
const GROUND_HEIGHT_M: f64 = 0.05;
/// Pixel size of the time-series charts.
const CHART_PX: (u32, u32) = (1000, 500);
/// Pixel width of the top-down picture.
const TOP_DOWN_PX: u32 = 900;

/// The figures of a recorded flight.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportSummary {
    /// What the file held.
    pub replay: ReplaySummary,
    /// From take-off to touch-down (or to the last record), s.
    pub duration_s: f64,
    /// Horizontal distance to the goal centre when the hover at the goal ended (or at
    /// the last record), m; `None` without a goal in the metadata.
    pub goal_error_m: Option<f64>,
    /// Smallest clearance to the true walls while airborne, m.
    pub min_clearance_m: Option<f64>,
    /// Where the clearance comes from (`scene file, truth`, `recorded clearance`, …).
    pub clearance_source: String,
    /// RMS distance between reference and position while following, m.
    pub tracking_rms_m: Option<f64>,
    /// Control-loop lateness (paced flights with tick records).
    pub jitter: Option<JitterSummary>,
    /// Records the recorder dropped; `None` when the file was cut off before it said.
    pub drops: Option<u64>,
    /// Failsafes, `t=… s: reason`, in order.
    pub failsafes: Vec<String>,
    /// Every phase event, as text.
    pub events: Vec<String>,
    /// PNG files written.
    pub plots: Vec<PathBuf>,
}

impl std::fmt::Display for ReportSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let m = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{x:.3} m"));
        write!(f, "{}", self.replay)?;
        writeln!(f, "flight summary")?;
        writeln!(f, "  duration        {:.2} s", self.duration_s)?;
        writeln!(f, "  goal error      {}", m(self.goal_error_m))?;
        writeln!(
            f,
            "  min clearance   {} ({})",
            m(self.min_clearance_m),
            self.clearance_source
        )?;
        writeln!(f, "  tracking RMS    {}", m(self.tracking_rms_m))?;
        match self.jitter {
            Some(j) => writeln!(
                f,
                "  loop jitter     p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs over {} ticks",
                j.p50_us, j.p99_us, j.max_us, j.ticks
            )?,
            None => writeln!(f, "  loop jitter     n/a (lock-step run)")?,
        }
        match self.drops {
            Some(d) => writeln!(f, "  recorder drops  {d}")?,
            None => writeln!(f, "  recorder drops  unknown (file not finalized)")?,
        }
        if self.failsafes.is_empty() {
            writeln!(f, "  failsafes       none")?;
        }
        for r in &self.failsafes {
            writeln!(f, "  failsafe        {r}")?;
        }
        for p in &self.plots {
            writeln!(f, "  wrote           {}", p.display())?;
        }
        Ok(())
    }
}

/// Reads `path`, prints nothing, writes the plots into `out_dir` (created) and returns
/// the figures (the `groundstation report` command). A mission record is refused,
/// naming its drones ([`report_mission`] reports it).
pub fn report(path: &Path, out_dir: &Path) -> Result<ReportSummary, RecordError> {
    let log = read_flight(path)?;
    report_log(&log, &log.ticks(), &file_stem(path), out_dir)
}

/// What `groundstation report` made of a mission record: every drone's figures, and the
/// picture of every drone's path in the room.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionReport {
    /// Each drone's name and figures (its plots named `<record>-<drone>-*.png`).
    pub drones: Vec<(String, ReportSummary)>,
    /// Every drone's flown path and goal over the room: `<record>-mission.png`.
    pub picture: PathBuf,
}

impl std::fmt::Display for MissionReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        for (name, summary) in &self.drones {
            writeln!(f, "== drone {name}")?;
            write!(f, "{summary}")?;
        }
        writeln!(
            f,
            "mission: {} drones; every path in {}",
            self.drones.len(),
            self.picture.display()
        )
    }
}

/// Reports every drone of the mission record `path` (or the one flight of a one-drone
/// file) into `out_dir`, with one picture of them all.
pub fn report_mission(path: &Path, out_dir: &Path) -> Result<MissionReport, RecordError> {
    let flights = read_mission(path)?;
    let stem = file_stem(path);
    let mut drones = Vec::new();
    let mut paths = Vec::new();
    for (name, log) in &flights {
        let rows = log.ticks();
        let summary = report_log(log, &rows, &format!("{stem}-{name}"), out_dir)?;
        let flown: Vec<Point2> = rows
            .iter()
            .filter_map(|r| r.position_m().map(|p| [p[0], p[1]]))
            .collect();
        let goal = log
            .summary
            .metadata
            .as_ref()
            .and_then(|m| m.scene.as_ref())
            .map(|o| o.goal);
        paths.push((name.clone(), flown, goal));
        drones.push((name.clone(), summary));
    }
    let outline = flights
        .first()
        .and_then(|(_, l)| l.summary.metadata.as_ref())
        .and_then(|m| m.scene.clone());
    let picture = out_dir.join(format!("{stem}-mission.png"));
    mission_picture(&picture, outline.as_ref(), &paths)?;
    Ok(MissionReport { drones, picture })
}

/// Drone `name`'s figures from the mission record `path` (plots `<record>-<name>-*.png`).
pub fn report_drone(path: &Path, name: &str, out_dir: &Path) -> Result<ReportSummary, RecordError> {
    let log = read_drone(path, Some(name))?;
    report_log(
        &log,
        &log.ticks(),
        &format!("{}-{name}", file_stem(path)),
        out_dir,
    )
}

fn file_stem(path: &Path) -> String {
    path.file_stem()
        .map_or("flight".into(), |s| s.to_string_lossy().into_owned())
}

/// The figures of one flight's `log` (its ticks `rows`), its plots `<stem>-*.png` in
/// `out_dir`.
fn report_log(
    log: &FlightLog,
    rows: &[TickRow],
    stem: &str,
    out_dir: &Path,
) -> Result<ReportSummary, RecordError> {
    let meta = log.summary.metadata.clone();
    let outline = meta.as_ref().and_then(|m| m.scene.clone());
    let scene = meta
        .as_ref()
        .and_then(|m| load_scene(m.scene_file.as_deref(), m.scene_sha256.as_deref()));
    let figures = figures(log, rows, outline.as_ref(), scene.as_ref());
    std::fs::create_dir_all(out_dir).map_err(|e| RecordError::io(out_dir, e))?;
    let mut plots = Vec::new();
    let top = out_dir.join(format!("{stem}-topdown.png"));
    let field_file = meta.as_ref().and_then(|m| m.field_file.clone());
    top_down(
        &top,
        rows,
        outline.as_ref(),
        scene.as_ref(),
        field_file.as_deref(),
    )?;
    plots.push(top);
    let tracking = out_dir.join(format!("{stem}-tracking.png"));
    let err_series: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| Some((r.t_s, distance3(r.reference?.position_m, r.position_m()?))))
        .collect();
    let clearance_series: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| Some((r.t_s, r.field?.1?)))
        .collect();
    line_chart(
        &tracking,
        "tracking error and clearance",
        "m",
        &[
            ("|reference − position|", RED, &err_series),
            ("clearance (recorded)", BLUE, &clearance_series),
        ],
    )?;
    plots.push(tracking);
    let thrust = out_dir.join(format!("{stem}-thrust.png"));
    let thrust_series: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| Some((r.t_s, r.control?.thrust_n)))
        .collect();
    line_chart(
        &thrust,
        "collective thrust",
        "N",
        &[("thrust", BLACK, &thrust_series)],
    )?;
    plots.push(thrust);
    Ok(ReportSummary {
        drops: log.summary.recorder.as_ref().map(|r| r.drops),
        replay: log.summary.clone(),
        plots,
        ..figures
    })
}

/// The run's scene, if it is still there with the same hash: its file, or, for a scene
/// the binary carries (source `NAME (shipped)`), the shipped one.
pub(crate) fn load_scene(file: Option<&str>, sha256: Option<&str>) -> Option<Scene> {
    let file = file?;
    let scene = match crate::scene::shipped_name(file) {
        Some(name) => Scene::shipped(name)?.ok()?,
        None => Scene::load(Path::new(file)).ok()?,
    };
    (sha256.is_none_or(|h| h == scene.sha256)).then_some(scene)
}

fn distance3(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// The figures, without the plots and the drop count.
fn figures(
    log: &FlightLog,
    rows: &[TickRow],
    outline: Option<&SceneOutline>,
    scene: Option<&Scene>,
) -> ReportSummary {
    let events: Vec<_> = log
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Event { event } => Some(event.clone()),
            _ => None,
        })
        .collect();
    let at = |phase: FlightPhase| events.iter().find(|e| e.to == phase).map(|e| e.t_s);
    let (takeoff, done) = (at(FlightPhase::TakingOff), at(FlightPhase::Done));
    let last_t = rows.last().map_or(0.0, |r| r.t_s);
    let duration_s = takeoff.map_or(0.0, |t0| done.unwrap_or(last_t) - t0);
    // The record's own goal first: a mission drone's outline holds its goal, the scene
    // file the scene's.
    let goal = outline.map(|o| o.goal).or(scene.map(|s| s.goal));
    // As the daemon: the position of the tick before the hover at the goal ended, or
    // the last one.
    let position_before = |t: f64| {
        rows.iter()
            .take_while(|r| r.t_s < t)
            .filter_map(TickRow::position_m)
            .last()
    };
    let goal_end = events
        .iter()
        .find(|e| e.from == FlightPhase::HoveringAtGoal)
        .map(|e| e.t_s);
    let goal_error_m = goal.and_then(|g| {
        let p = position_before(goal_end.unwrap_or(f64::INFINITY))?;
        Some((p[0] - g.position[0]).hypot(p[1] - g.position[1]))
    });
    let airborne: Vec<&TickRow> = rows
        .iter()
        .filter(|r| takeoff.is_some_and(|t0| r.t_s >= t0) && done.is_none_or(|t1| r.t_s < t1))
        .collect();
    let (min_clearance_m, clearance_source) = match scene {
        Some(s) => {
            let c = airborne
                .iter()
                .filter_map(|r| r.position_m())
                .filter(|p| p[2] > GROUND_HEIGHT_M)
                .map(|p| s.clearance_m([p[0], p[1]]))
                .fold(None, |m: Option<f64>, c| Some(m.map_or(c, |m| m.min(c))));
            let from = if rows.iter().any(|r| r.truth.is_some()) {
                "truth"
            } else {
                "estimate"
            };
            (c, format!("scene file, {from}"))
        }
        None => {
            let c = airborne
                .iter()
                .filter_map(|r| r.field?.1)
                .fold(None, |m: Option<f64>, c| Some(m.map_or(c, |m| m.min(c))));
            (c, "recorded clearance at the estimate".to_string())
        }
    };
    let tracking: Vec<f64> = rows
        .iter()
        .filter(|r| r.phase == Some(FlightPhase::Following))
        .filter_map(|r| Some(distance3(r.reference?.position_m, r.position_m()?).powi(2)))
        .collect();
    let tracking_rms_m = (!tracking.is_empty())
        .then(|| (tracking.iter().sum::<f64>() / tracking.len() as f64).sqrt());
    let mut lateness: Vec<f64> = rows.iter().filter_map(|r| r.jitter_s).collect();
    let jitter = (!lateness.is_empty()).then(|| {
        lateness.sort_by(f64::total_cmp);
        let q = |p: f64| lateness[((lateness.len() - 1) as f64 * p).round() as usize] * 1e6;
        JitterSummary {
            ticks: lateness.len() as u64,
            p50_us: q(0.5),
            p99_us: q(0.99),
            max_us: q(1.0),
            compute_p50_us: 0.0,
            compute_p99_us: 0.0,
            compute_cpu_p50_us: None,
            compute_cpu_p99_us: None,
            realtime_priority: None,
        }
    });
    let failsafes = events
        .iter()
        .filter_map(|e| match &e.cause {
            EventCause::Failsafe(r) => Some(format!("t={:.2} s: {r}", e.t_s)),
            _ => None,
        })
        .collect();
    ReportSummary {
        replay: log.summary.clone(),
        duration_s,
        goal_error_m,
        min_clearance_m,
        clearance_source,
        tracking_rms_m,
        jitter,
        drops: None,
        failsafes,
        events: events.iter().map(ToString::to_string).collect(),
        plots: Vec::new(),
    }
}

fn plot_err(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> RecordError + '_ {
    move |e| RecordError::Plot {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad, hi + pad)
}

/// One named, coloured line of (flight time s, value) points.
type Series<'a> = (&'a str, RGBColor, &'a Vec<(f64, f64)>);

/// A line chart of `series` against flight time.
fn line_chart(
    path: &Path,
    title: &str,
    unit: &str,
    series: &[Series<'_>],
) -> Result<(), RecordError> {
    let err = plot_err(path);
    let text = crate::plot::font_available();
    let root = BitMapBackend::new(path, CHART_PX).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (x0, x1) = range(series.iter().flat_map(|s| s.2.iter().map(|p| p.0)));
    let (y0, y1) = range(series.iter().flat_map(|s| s.2.iter().map(|p| p.1)));
    let mut builder = ChartBuilder::on(&root);
    builder.margin(15);
    if text {
        builder
            .caption(title, ("sans-serif", 24))
            .x_label_area_size(40)
            .y_label_area_size(60);
    }
    let mut chart = builder
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    if text {
        chart
            .configure_mesh()
            .x_desc("flight time, s")
            .y_desc(unit)
            .draw()
            .map_err(|e| err(&e))?;
    }
    for (name, color, points) in series {
        let drawn = chart
            .draw_series(LineSeries::new(
                points.iter().copied(),
                color.stroke_width(2),
            ))
            .map_err(|e| err(&e))?;
        if text {
            let c = *color;
            drawn
                .label(*name)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))
}

/// The flown path (red) and the reference (blue) seen from above.
fn top_down(
    path: &Path,
    rows: &[TickRow],
    outline: Option<&SceneOutline>,
    scene: Option<&Scene>,
    field_file: Option<&str>,
) -> Result<(), RecordError> {
    let flown: Vec<Point2> = rows
        .iter()
        .filter_map(|r| r.position_m().map(|p| [p[0], p[1]]))
        .collect();
    let reference: Vec<Point2> = rows
        .iter()
        .filter_map(|r| r.reference.map(|p| [p.position_m[0], p.position_m[1]]))
        .collect();
    if let (Some(scene), Some(field)) = (
        scene,
        field_file.and_then(|f| Field::load(Path::new(f)).ok()),
    ) {
        let opts = PlotOptions {
            paths: vec![reference, flown],
            ..PlotOptions::default()
        };
        return render_field_png(&field, scene, path, &opts).map_err(|e| RecordError::Plot {
            path: path.to_path_buf(),
            reason: e.to_string(),
        });
    }
    outline_picture(path, &flown, &reference, outline)
}

/// A mission's picture: the room's outline, then each drone's flown path (a dot at its
/// start) and goal disk in its own colour.
fn mission_picture(
    path: &Path,
    outline: Option<&SceneOutline>,
    drones: &[(String, Vec<Point2>, Option<crate::scene::Goal>)],
) -> Result<(), RecordError> {
    let points: Vec<Point2> = outline
        .map(|o| o.free_boundary_m.iter().flatten().copied().collect())
        .unwrap_or_default();
    let extent = points
        .iter()
        .chain(drones.iter().flat_map(|(_, p, _)| p.iter()));
    room_chart(path, extent, |chart| {
        if let Some(o) = outline {
            draw_walls(chart, o, path)?;
        }
        draw_drones(chart, drones, path)
    })
}

/// Each drone's goal, path and start in its colour, the start labelled with its name
/// when a font is found.
fn draw_drones(
    chart: &mut RoomChart<'_, '_>,
    drones: &[(String, Vec<Point2>, Option<crate::scene::Goal>)],
    path: &Path,
) -> Result<(), RecordError> {
    let err = plot_err(path);
    let labels = crate::plot::font_available();
    for (i, (name, flown, goal)) in drones.iter().enumerate() {
        let colour = crate::plot::PALETTE[i % crate::plot::PALETTE.len()];
        if let Some(g) = goal {
            chart
                .draw_series(LineSeries::new(goal_circle(*g), colour.stroke_width(2)))
                .map_err(|e| err(&e))?;
        }
        chart
            .draw_series(LineSeries::new(
                flown.iter().map(|p| (p[0], p[1])),
                colour.stroke_width(2),
            ))
            .map_err(|e| err(&e))?;
        if let Some(p) = flown.first() {
            let start = EmptyElement::at((p[0], p[1])) + Circle::new((0, 0), 4, colour.filled());
            if labels {
                chart.draw_series([start
                    + Text::new(
                        name.clone(),
                        (6, -14),
                        ("sans-serif", 14).into_font().color(&colour),
                    )])
            } else {
                chart.draw_series([start])
            }
            .map_err(|e| err(&e))?;
        }
    }
    Ok(())
}

/// The top-down chart of a room picture.
type RoomChart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// A top-down picture at `path` spanning the points of `extent`, `TOP_DOWN_PX` wide and
/// as tall as their aspect asks; `draw` draws on it.
fn room_chart<'p>(
    path: &Path,
    extent: impl Iterator<Item = &'p Point2> + Clone,
    draw: impl FnOnce(&mut RoomChart<'_, '_>) -> Result<(), RecordError>,
) -> Result<(), RecordError> {
    let err = plot_err(path);
    let (x0, x1) = range(extent.clone().map(|p| p[0]));
    let (y0, y1) = range(extent.map(|p| p[1]));
    let height = ((f64::from(TOP_DOWN_PX) * (y1 - y0) / (x1 - x0)).round() as u32)
        .clamp(200, 2 * TOP_DOWN_PX);
    let root = BitMapBackend::new(path, (TOP_DOWN_PX, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let text = crate::plot::font_available();
    let mut builder = ChartBuilder::on(&root);
    builder.margin(10);
    if text {
        builder.x_label_area_size(36).y_label_area_size(48);
    }
    let mut chart = builder
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    if text {
        // Axes in metres; no grid, so the room reads as it is.
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .draw()
            .map_err(|e| err(&e))?;
    }
    draw(&mut chart)?;
    root.present().map_err(|e| err(&e))
}

/// The room's walls (thick) and the planner's inflated boundary (thin) on `chart`.
fn draw_walls(
    chart: &mut RoomChart<'_, '_>,
    o: &SceneOutline,
    path: &Path,
) -> Result<(), RecordError> {
    let err = plot_err(path);
    let closed = |r: &Vec<Point2>| {
        r.iter()
            .chain(r.first())
            .map(|p| (p[0], p[1]))
            .collect::<Vec<_>>()
    };
    for r in &o.config_boundary_m {
        chart
            .draw_series(LineSeries::new(
                closed(r),
                RGBColor(230, 150, 60).stroke_width(1),
            ))
            .map_err(|e| err(&e))?;
    }
    for r in &o.free_boundary_m {
        chart
            .draw_series(LineSeries::new(closed(r), BLACK.stroke_width(3)))
            .map_err(|e| err(&e))?;
    }
    Ok(())
}

/// The goal disk's rim, closed.
fn goal_circle(g: crate::scene::Goal) -> Vec<(f64, f64)> {
    (0..=48)
        .map(|k| {
            let a = std::f64::consts::TAU * f64::from(k) / 48.0;
            (
                g.position[0] + g.radius_m * a.cos(),
                g.position[1] + g.radius_m * a.sin(),
            )
        })
        .collect()
}

/// Without the field: the stored outline, the goal and the two paths.
fn outline_picture(
    path: &Path,
    flown: &[Point2],
    reference: &[Point2],
    outline: Option<&SceneOutline>,
) -> Result<(), RecordError> {
    let rings: Vec<&Vec<Point2>> = outline
        .map(|o| o.free_boundary_m.iter().collect())
        .unwrap_or_default();
    let extent = rings
        .iter()
        .flat_map(|r| r.iter())
        .chain(flown)
        .chain(reference);
    room_chart(path, extent, |chart| {
        draw_flight(chart, flown, reference, outline, path)
    })
}

/// One flight's room, goal, planned path, reference and flown path.
fn draw_flight(
    chart: &mut RoomChart<'_, '_>,
    flown: &[Point2],
    reference: &[Point2],
    outline: Option<&SceneOutline>,
    path: &Path,
) -> Result<(), RecordError> {
    let err = plot_err(path);
    if let Some(o) = outline {
        draw_walls(chart, o, path)?;
        chart
            .draw_series(LineSeries::new(goal_circle(o.goal), GREEN.stroke_width(2)))
            .map_err(|e| err(&e))?;
        if !o.planned_path_m.is_empty() {
            let planned: Vec<_> = o.planned_path_m.iter().map(|p| (p[0], p[1])).collect();
            chart
                .draw_series(LineSeries::new(planned, CYAN.stroke_width(1)))
                .map_err(|e| err(&e))?;
        }
    }
    let pts = |v: &[Point2]| v.iter().map(|p| (p[0], p[1])).collect::<Vec<_>>();
    chart
        .draw_series(LineSeries::new(pts(reference), BLUE.stroke_width(2)))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(LineSeries::new(pts(flown), RED.stroke_width(2)))
        .map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_of_a_shipped_scene_finds_it_again_while_the_hash_matches() {
        let case1 = Scene::shipped("case1").expect("ships").expect("valid");
        let found = load_scene(Some(&case1.source), Some(&case1.sha256)).expect("found");
        assert_eq!(found.sha256, case1.sha256);
        assert!(load_scene(Some(&case1.source), Some("0000")).is_none());
        assert!(load_scene(Some("no-such-room (shipped)"), None).is_none());
        assert!(load_scene(Some("/no/such/file.toml"), None).is_none());
    }
}
