//! Reading a scene file: TOML text, then a walk over its keys (unknown keys, types and
//! non-finite numbers reported with their key path), then raw serde structs that
//! mirror the file's keys, then the geometric rules of `scene-format.md`.

use geo::{Contains, Intersects};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use toml::Value;

use super::geometry;
use super::{
    FlightParams, Goal, MeshParams, Obstacle, Point2, Scene, SceneError, DEFAULT_GOAL_RADIUS_M,
};

/// What a key holds.
#[derive(Clone, Copy)]
enum Kind {
    Text,
    Number,
    Point,
    Points,
    Table(&'static [Field]),
    Obstacles,
}

/// One key of a table's schema.
struct Field {
    key: &'static str,
    kind: Kind,
    required: bool,
}

const fn field(key: &'static str, kind: Kind, required: bool) -> Field {
    Field {
        key,
        kind,
        required,
    }
}

const ARENA: &[Field] = &[field("polygon", Kind::Points, true)];
const GOAL: &[Field] = &[
    field("position", Kind::Point, true),
    field("radius", Kind::Number, false),
];
const FLIGHT: &[Field] = &[
    field("start", Kind::Point, false),
    field("height", Kind::Number, false),
    field("max_speed", Kind::Number, false),
    field("robot_radius", Kind::Number, false),
    field("margin", Kind::Number, false),
];
const MESH: &[Field] = &[field("max_edge", Kind::Number, false)];
const TOP: &[Field] = &[
    field("name", Kind::Text, true),
    field("description", Kind::Text, false),
    field("arena", Kind::Table(ARENA), true),
    field("obstacles", Kind::Obstacles, false),
    field("goal", Kind::Table(GOAL), true),
    field("flight", Kind::Table(FLIGHT), false),
    field("mesh", Kind::Table(MESH), false),
];
const KIND: Field = field("kind", Kind::Text, true);
const CIRCLE: &[Field] = &[
    KIND,
    field("center", Kind::Point, true),
    field("radius", Kind::Number, true),
];
const RECTANGLE: &[Field] = &[
    KIND,
    field("center", Kind::Point, true),
    field("size", Kind::Point, true),
    field("angle_deg", Kind::Number, false),
];
const POLYGON: &[Field] = &[KIND, field("points", Kind::Points, true)];

/// Builds errors that name one file.
struct Reporter<'a> {
    file: &'a str,
}

impl Reporter<'_> {
    fn invalid(&self, key: impl Into<String>, reason: impl Into<String>) -> SceneError {
        SceneError::Invalid {
            file: self.file.to_string(),
            key: key.into(),
            reason: reason.into(),
        }
    }

    /// Checks `table` against `schema`, turning integers into floats where numbers go.
    fn check_table(
        &self,
        prefix: &str,
        table: &mut toml::Table,
        schema: &[Field],
    ) -> Result<(), SceneError> {
        for (key, value) in table.iter_mut() {
            let path = join(prefix, key);
            let Some(f) = schema.iter().find(|f| f.key == key) else {
                let known: Vec<&str> = schema.iter().map(|f| f.key).collect();
                return Err(self.invalid(
                    path,
                    format!("unknown key (expected one of: {})", known.join(", ")),
                ));
            };
            self.check_value(&path, value, f.kind)?;
        }
        if let Some(f) = schema
            .iter()
            .find(|f| f.required && !table.contains_key(f.key))
        {
            return Err(self.invalid(join(prefix, f.key), "missing required key"));
        }
        Ok(())
    }

    fn check_value(&self, path: &str, value: &mut Value, kind: Kind) -> Result<(), SceneError> {
        match kind {
            Kind::Text => match value {
                Value::String(_) => Ok(()),
                other => Err(self.wrong_type(path, "a string", other)),
            },
            Kind::Number => self.check_number(path, value),
            Kind::Point => self.check_point(path, value),
            Kind::Points => match value {
                Value::Array(points) => points
                    .iter_mut()
                    .enumerate()
                    .try_for_each(|(i, p)| self.check_point(&format!("{path}[{i}]"), p)),
                other => Err(self.wrong_type(path, "an array of [x, y] points", other)),
            },
            Kind::Table(schema) => match value {
                Value::Table(t) => self.check_table(path, t, schema),
                other => Err(self.wrong_type(path, "a table", other)),
            },
            Kind::Obstacles => match value {
                Value::Array(items) => items
                    .iter_mut()
                    .enumerate()
                    .try_for_each(|(i, item)| self.check_obstacle(&format!("{path}[{i}]"), item)),
                other => Err(self.wrong_type(path, "an array of tables", other)),
            },
        }
    }

    fn check_obstacle(&self, path: &str, value: &mut Value) -> Result<(), SceneError> {
        let Value::Table(t) = value else {
            return Err(self.wrong_type(path, "a table", value));
        };
        let schema = match t.get("kind") {
            None => return Err(self.invalid(join(path, "kind"), "missing required key")),
            Some(Value::String(k)) if k == "circle" => CIRCLE,
            Some(Value::String(k)) if k == "rectangle" => RECTANGLE,
            Some(Value::String(k)) if k == "polygon" => POLYGON,
            Some(other) => {
                return Err(self.invalid(
                    join(path, "kind"),
                    format!("unknown obstacle kind {other} (expected \"circle\", \"rectangle\" or \"polygon\")"),
                ))
            }
        };
        self.check_table(path, t, schema)
    }

    fn check_number(&self, path: &str, value: &mut Value) -> Result<(), SceneError> {
        match value {
            Value::Integer(i) => {
                *value = Value::Float(*i as f64);
                Ok(())
            }
            Value::Float(x) if x.is_finite() => Ok(()),
            Value::Float(x) => Err(self.invalid(path, format!("must be a finite number, got {x}"))),
            other => Err(self.wrong_type(path, "a number", other)),
        }
    }

    fn check_point(&self, path: &str, value: &mut Value) -> Result<(), SceneError> {
        match value {
            Value::Array(xy) if xy.len() == 2 => xy
                .iter_mut()
                .enumerate()
                .try_for_each(|(i, x)| self.check_number(&format!("{path}[{i}]"), x)),
            other => Err(self.wrong_type(path, "a pair [x, y] of numbers", other)),
        }
    }

    fn wrong_type(&self, path: &str, expected: &str, got: &Value) -> SceneError {
        self.invalid(path, format!("expected {expected}, got {}", got.type_str()))
    }
}

fn join(prefix: &str, key: &str) -> String {
    if prefix.is_empty() {
        key.to_string()
    } else {
        format!("{prefix}.{key}")
    }
}

/// The scene file's schema, exactly: what `Scene::load` reads (every key known) and what
/// `grid` writes (`scene from-grid`), so the format is spelled once. Field order is the
/// order written.
#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SceneFile {
    pub(crate) name: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) description: Option<String>,
    pub(crate) arena: ArenaTable,
    pub(crate) goal: GoalTable,
    #[serde(default, skip_serializing_if = "FlightTable::is_empty")]
    pub(crate) flight: FlightTable,
    #[serde(default, skip_serializing_if = "MeshTable::is_empty")]
    pub(crate) mesh: MeshTable,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub(crate) obstacles: Vec<ObstacleTable>,
}

/// `[arena]`.
#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ArenaTable {
    pub(crate) polygon: Vec<Point2>,
}

/// One `[[obstacles]]` entry.
#[derive(Deserialize, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub(crate) enum ObstacleTable {
    Circle {
        center: Point2,
        radius: f64,
    },
    Rectangle {
        center: Point2,
        size: [f64; 2],
        #[serde(default)]
        angle_deg: f64,
    },
    Polygon {
        points: Vec<Point2>,
    },
}

/// `[goal]`.
#[derive(Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct GoalTable {
    pub(crate) position: Point2,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) radius: Option<f64>,
}

/// `[flight]`.
#[derive(Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct FlightTable {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) start: Option<Point2>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) height: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) max_speed: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) robot_radius: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) margin: Option<f64>,
}

impl FlightTable {
    fn is_empty(&self) -> bool {
        self.start.is_none()
            && self.height.is_none()
            && self.max_speed.is_none()
            && self.robot_radius.is_none()
            && self.margin.is_none()
    }
}

/// `[mesh]`.
#[derive(Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct MeshTable {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) max_edge: Option<f64>,
}

impl MeshTable {
    fn is_empty(&self) -> bool {
        self.max_edge.is_none()
    }
}

impl SceneFile {
    fn into_scene(self, source: &str, sha256: String) -> Scene {
        let defaults = FlightParams::default();
        Scene {
            name: self.name,
            description: self.description,
            arena: open_ring(self.arena.polygon),
            obstacles: self
                .obstacles
                .into_iter()
                .map(|o| match o {
                    ObstacleTable::Circle { center, radius } => Obstacle::Circle {
                        center,
                        radius_m: radius,
                    },
                    ObstacleTable::Rectangle {
                        center,
                        size,
                        angle_deg,
                    } => Obstacle::Rectangle {
                        center,
                        size_m: size,
                        angle_deg,
                    },
                    ObstacleTable::Polygon { points } => Obstacle::Polygon {
                        points: open_ring(points),
                    },
                })
                .collect(),
            goal: Goal {
                position: self.goal.position,
                radius_m: self.goal.radius.unwrap_or(DEFAULT_GOAL_RADIUS_M),
            },
            flight: FlightParams {
                start: self.flight.start,
                height_m: self.flight.height.unwrap_or(defaults.height_m),
                max_speed_m_s: self.flight.max_speed.unwrap_or(defaults.max_speed_m_s),
                robot_radius_m: self.flight.robot_radius.unwrap_or(defaults.robot_radius_m),
                margin_m: self.flight.margin.unwrap_or(defaults.margin_m),
            },
            mesh: MeshParams {
                max_edge_m: self.mesh.max_edge,
            },
            source: source.to_string(),
            sha256,
        }
    }
}

/// Drops a closing point equal to the first: rings may be written closed or open.
fn open_ring(mut points: Vec<Point2>) -> Vec<Point2> {
    if points.len() > 1 && points.first() == points.last() {
        points.pop();
    }
    points
}

/// TOML text → a scene whose keys are all known and well typed (not yet validated).
pub(super) fn parse(text: &str, source: &str) -> Result<Scene, SceneError> {
    let report = Reporter { file: source };
    let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
        let (line, column) = toml_error_position(text, &e);
        SceneError::Syntax {
            file: source.to_string(),
            line,
            column,
            reason: e.message().replace('\n', " "),
        }
    })?;
    report.check_table("", &mut table, TOP)?;
    let raw: SceneFile = Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| report.invalid("(scene)", e.message().replace('\n', " ")))?;
    let sha256 = Sha256::digest(text.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    Ok(raw.into_scene(source, sha256))
}

/// The 1-based line and column in `text` where the TOML error `e` points (its span's
/// start; line 1, column 1 when it has none), as every one-line file error names them.
pub fn toml_error_position(text: &str, e: &toml::de::Error) -> (usize, usize) {
    let offset = e.span().map_or(0, |s| s.start);
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

/// Every non-key rule of `scene-format.md`, in file order.
pub(super) fn validate(scene: &Scene) -> Result<(), SceneError> {
    let report = Reporter {
        file: &scene.source,
    };
    check_name(&report, &scene.name)?;
    check_finite(&report, scene)?;
    check_ring(&report, "arena.polygon", &scene.arena)?;
    let arena = geometry::polygon(&scene.arena);
    for (i, obstacle) in scene.obstacles.iter().enumerate() {
        check_obstacle(&report, &format!("obstacles[{i}]"), obstacle, &arena)?;
    }
    positive(&report, "goal.radius", scene.goal.radius_m)?;
    positive(&report, "flight.height", scene.flight.height_m)?;
    positive(&report, "flight.max_speed", scene.flight.max_speed_m_s)?;
    positive(&report, "flight.robot_radius", scene.flight.robot_radius_m)?;
    if scene.flight.margin_m < 0.0 {
        return Err(report.invalid(
            "flight.margin",
            format!("must not be negative, got {}", scene.flight.margin_m),
        ));
    }
    if let Some(h) = scene.mesh.max_edge_m {
        positive(&report, "mesh.max_edge", h)?;
    }
    check_placement(&report, scene, "goal.position", scene.goal.position)?;
    if let Some(start) = scene.flight.start {
        check_placement(&report, scene, "flight.start", start)?;
    }
    check_reachable(&report, scene)
}

fn check_name(report: &Reporter, name: &str) -> Result<(), SceneError> {
    let ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-');
    if ok {
        Ok(())
    } else {
        Err(report.invalid("name", format!("{name:?} does not match [a-z0-9_-]+")))
    }
}

/// Scenes built in code (or moved by `transformed`) get the same finiteness check
/// that the key walk gives files.
fn check_finite(report: &Reporter, scene: &Scene) -> Result<(), SceneError> {
    let mut numbers: Vec<(String, f64)> = Vec::new();
    fn push_points(numbers: &mut Vec<(String, f64)>, key: String, ps: &[Point2]) {
        for (i, p) in ps.iter().enumerate() {
            numbers.push((format!("{key}[{i}][0]"), p[0]));
            numbers.push((format!("{key}[{i}][1]"), p[1]));
        }
    }
    push_points(&mut numbers, "arena.polygon".into(), &scene.arena);
    push_points(&mut numbers, "goal.position".into(), &[scene.goal.position]);
    if let Some(s) = scene.flight.start {
        push_points(&mut numbers, "flight.start".into(), &[s]);
    }
    for (i, o) in scene.obstacles.iter().enumerate() {
        match o {
            Obstacle::Circle { center, radius_m } => {
                push_points(&mut numbers, format!("obstacles[{i}].center"), &[*center]);
                numbers.push((format!("obstacles[{i}].radius"), *radius_m));
            }
            Obstacle::Rectangle {
                center,
                size_m,
                angle_deg,
            } => {
                push_points(&mut numbers, format!("obstacles[{i}].center"), &[*center]);
                push_points(&mut numbers, format!("obstacles[{i}].size"), &[*size_m]);
                numbers.push((format!("obstacles[{i}].angle_deg"), *angle_deg));
            }
            Obstacle::Polygon { points: ps } => {
                push_points(&mut numbers, format!("obstacles[{i}].points"), ps)
            }
        }
    }
    numbers.extend([
        ("goal.radius".to_string(), scene.goal.radius_m),
        ("flight.height".to_string(), scene.flight.height_m),
        ("flight.max_speed".to_string(), scene.flight.max_speed_m_s),
        (
            "flight.robot_radius".to_string(),
            scene.flight.robot_radius_m,
        ),
        ("flight.margin".to_string(), scene.flight.margin_m),
        (
            "mesh.max_edge".to_string(),
            scene.mesh.max_edge_m.unwrap_or(1.0),
        ),
    ]);
    match numbers
        .into_iter()
        .find(|(_, x)| !x.is_finite() || x.abs() > MAX_ABS_NUMBER)
    {
        Some((key, x)) if x.is_finite() => Err(report.invalid(
            key,
            format!("{x} is beyond ±{MAX_ABS_NUMBER:e}, no room is that large"),
        )),
        Some((key, x)) => Err(report.invalid(key, format!("must be a finite number, got {x}"))),
        None => Ok(()),
    }
}

/// Largest magnitude of any number in a scene (metres or degrees). Geometry beyond it
/// makes the polygon offsetting (i_overlay) panic on out-of-range coordinates (found by
/// fuzzing the scene loader; tests/regressions_fuzz.rs), and no flight room needs it.
const MAX_ABS_NUMBER: f64 = 1e6;

fn positive(report: &Reporter, key: &str, x: f64) -> Result<(), SceneError> {
    if x > 0.0 {
        Ok(())
    } else {
        Err(report.invalid(key, format!("must be positive, got {x}")))
    }
}

/// At least three points forming a simple polygon of nonzero area.
fn check_ring(report: &Reporter, key: &str, points: &[Point2]) -> Result<(), SceneError> {
    if points.len() < 3 {
        return Err(report.invalid(
            key,
            format!("needs at least 3 points, got {}", points.len()),
        ));
    }
    if let Some(problem) = ring_problem(points) {
        return Err(report.invalid(key, format!("is not a simple polygon: {problem}")));
    }
    Ok(())
}

/// What keeps the closed ring through `points` from being a simple polygon of nonzero
/// area, if anything: a non-finite point, fewer than 3 distinct points, two edges that
/// are not neighbours touching, or two neighbours overlapping along a line. Checked
/// pairwise with geo's robust segment predicates, not with geo's `Validation`, whose
/// sweep line panics on some near-degenerate rings (found by fuzzing the scene loader;
/// tests/regressions_fuzz.rs replays the input).
fn ring_problem(points: &[Point2]) -> Option<String> {
    use geo::line_intersection::{line_intersection, LineIntersection};
    if points.iter().flatten().any(|v| !v.is_finite()) {
        return Some("a point is not finite".into());
    }
    let mut ring: Vec<geo::Coord<f64>> = points
        .iter()
        .map(|p| geo::Coord { x: p[0], y: p[1] })
        .collect();
    ring.dedup();
    if ring.len() > 1 && ring.first() == ring.last() {
        ring.pop();
    }
    let n = ring.len();
    if n < 3 {
        return Some(format!("only {n} distinct points"));
    }
    let edge = |i: usize| geo::Line::new(ring[i], ring[(i + 1) % n]);
    let bounds = |l: &geo::Line<f64>| {
        (
            l.start.x.min(l.end.x),
            l.start.x.max(l.end.x),
            l.start.y.min(l.end.y),
            l.start.y.max(l.end.y),
        )
    };
    for i in 0..n {
        let a = edge(i);
        let (ax0, ax1, ay0, ay1) = bounds(&a);
        for j in (i + 1)..n {
            let b = edge(j);
            let (bx0, bx1, by0, by1) = bounds(&b);
            if bx0 > ax1 || bx1 < ax0 || by0 > ay1 || by1 < ay0 {
                continue;
            }
            let neighbours = j == i + 1 || (i == 0 && j == n - 1);
            match line_intersection(a, b) {
                None => {}
                Some(LineIntersection::SinglePoint { .. }) if neighbours => {}
                Some(_) => return Some(format!("edges {i} and {j} touch")),
            }
        }
    }
    None
}

fn check_obstacle(
    report: &Reporter,
    key: &str,
    obstacle: &Obstacle,
    arena: &geo::Polygon<f64>,
) -> Result<(), SceneError> {
    match obstacle {
        Obstacle::Circle { radius_m, .. } => positive(report, &format!("{key}.radius"), *radius_m)?,
        Obstacle::Rectangle { size_m, .. } => {
            if !(size_m[0] > 0.0 && size_m[1] > 0.0) {
                return Err(report.invalid(
                    format!("{key}.size"),
                    format!(
                        "both sides must be positive, got [{}, {}]",
                        size_m[0], size_m[1]
                    ),
                ));
            }
        }
        Obstacle::Polygon { points } => check_ring(report, &format!("{key}.points"), points)?,
    }
    if !arena.intersects(&geometry::obstacle_polygon(obstacle)) {
        return Err(report.invalid(key, "lies wholly outside the arena"));
    }
    Ok(())
}

/// A goal or start must keep `robot_radius + margin` from every true wall.
fn check_placement(
    report: &Reporter,
    scene: &Scene,
    key: &str,
    p: Point2,
) -> Result<(), SceneError> {
    let inflation = scene.inflation_m();
    let wall = -geometry::polygon_signed_distance(p, &scene.arena);
    if wall < 0.0 {
        return Err(report.invalid(key, "lies outside the arena"));
    }
    if wall < inflation {
        return Err(report.invalid(
            key,
            format!(
                "lies {wall:.4} m from the arena wall, closer than robot_radius + margin = {inflation} m"
            ),
        ));
    }
    for (i, obstacle) in scene.obstacles.iter().enumerate() {
        let d = geometry::obstacle_signed_distance(obstacle, p);
        if d < 0.0 {
            return Err(report.invalid(key, format!("lies inside obstacles[{i}]")));
        }
        if d < inflation {
            return Err(report.invalid(
                key,
                format!(
                    "lies inside obstacles[{i}] inflated by robot_radius + margin = {inflation} m ({d:.4} m from it)"
                ),
            ));
        }
    }
    Ok(())
}

/// Goal and start must lie in one connected part of the configuration space.
fn check_reachable(report: &Reporter, scene: &Scene) -> Result<(), SceneError> {
    let space = scene.config_space();
    let part_of = |p: Point2| {
        let point = geo::Point::new(p[0], p[1]);
        space.0.iter().position(|poly| poly.contains(&point))
    };
    let Some(goal_part) = part_of(scene.goal.position) else {
        return Err(report.invalid(
            "goal.position",
            format!(
                "lies on the boundary of the inflated free space (within {} m of it)",
                geometry::CHORD_TOLERANCE_M
            ),
        ));
    };
    let Some(start) = scene.flight.start else {
        return Ok(());
    };
    match part_of(start) {
        Some(part) if part == goal_part => Ok(()),
        Some(_) => Err(report.invalid(
            "flight.start",
            format!(
                "cannot reach the goal: the free space inflated by {} m is split and the start lies in another part than goal.position",
                scene.inflation_m()
            ),
        )),
        None => Err(report.invalid(
            "flight.start",
            format!(
                "lies on the boundary of the inflated free space (within {} m of it)",
                geometry::CHORD_TOLERANCE_M
            ),
        )),
    }
}
