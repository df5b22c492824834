//! Grids: occupancy grids (Moving AI `.map` files, PNG images) turned into scenes.
//!
//! Takes a grid file or its text; hands on an [`OccupancyGrid`] and, from it, the free space
//! around a goal as polygons ([`GridPolygons`]) or a whole scene file in the TOML format of
//! `scene-format.md` ([`scene_toml_from_grid`]).
//!
//! The conversion keeps only the 4-connected free component that holds the goal (other
//! pockets become blocked, so free space is connected). Where two free cells meet only at a
//! corner (a "saddle", which would make a ring touch itself), one of them is blocked. The
//! boundary between free and blocked cells is then traced exactly along cell edges into
//! rings, collinear points are dropped, and each ring is simplified by Ramer–Douglas–Peucker
//! with a tolerance of at most half a cell; a simplification that would make the polygon
//! invalid is retried with half the tolerance, down to none. Cells are squares of side
//! `cell_m`; row 0 is the top of the map, so the scene's y grows upward (y = (H − row) ·
//! cell_m at a cell's top edge) and x = column · cell_m.
//!
//! The scene's arena is the outer boundary of that free component, and its holes are
//! `polygon` obstacles. (The crop rectangle cannot be the arena in general: the blocked
//! region between it and the free component can enclose the component, and a scene
//! obstacle is a simple polygon without holes.)

use crate::scene::loader::{
    ArenaTable, FlightTable, GoalTable, MeshTable, ObstacleTable, SceneFile,
};
use std::collections::{HashMap, VecDeque};
use std::path::Path;

use geo::{Area, Contains, LineString, Polygon, Simplify, Validation};
use thiserror::Error;

use crate::scene::Point2;

/// Errors from reading a grid or converting it.
#[derive(Debug, Error)]
pub enum GridError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// A `.map` text is malformed; `line` counts from 1.
    #[error("{origin}: line {line}: {reason}")]
    Parse {
        origin: String,
        line: usize,
        reason: String,
    },
    /// A PNG could not be decoded.
    #[error("{origin}: PNG: {reason}")]
    Png { origin: String, reason: String },
    /// Width or height is zero, or the cell vector does not match them.
    #[error("grid of {width} × {height} cells with {cells} values is malformed")]
    Shape {
        width: usize,
        height: usize,
        cells: usize,
    },
    /// A crop window leaves the grid.
    #[error("crop {x},{y},{w},{h} leaves the {width} × {height} grid or is empty")]
    Crop {
        x: usize,
        y: usize,
        w: usize,
        h: usize,
        width: usize,
        height: usize,
    },
    /// A goal or start lies outside the grid or in a blocked cell.
    #[error("{which} ({x}, {y}) m is {reason}")]
    BadPoint {
        which: &'static str,
        x: f64,
        y: f64,
        reason: &'static str,
    },
    /// A conversion parameter is out of range.
    #[error("{key} = {value} is invalid: {reason}")]
    Config {
        key: &'static str,
        value: String,
        reason: &'static str,
    },
    /// The scene could not be written as TOML.
    #[error("writing TOML: {0}")]
    Toml(#[from] toml::ser::Error),
}

/// A grid of square cells, each free or blocked, stored row-major with row 0 at the top.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OccupancyGrid {
    /// Cells per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `blocked[row * width + column]`.
    pub blocked: Vec<bool>,
}

impl OccupancyGrid {
    /// A grid from its cells, checking the shape.
    pub fn new(width: usize, height: usize, blocked: Vec<bool>) -> Result<Self, GridError> {
        if width == 0 || height == 0 || blocked.len() != width * height {
            return Err(GridError::Shape {
                width,
                height,
                cells: blocked.len(),
            });
        }
        Ok(Self {
            width,
            height,
            blocked,
        })
    }

    /// Reads a grid file: `.png` as an image, anything else as a Moving AI map.
    pub fn load(path: &Path) -> Result<Self, GridError> {
        let origin = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| GridError::Io {
            path: origin.clone(),
            source,
        })?;
        let is_png = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("png"));
        if is_png {
            Self::from_png_bytes(&bytes, &origin)
        } else {
            let text = String::from_utf8_lossy(&bytes);
            Self::from_moving_ai_str(&text, &origin)
        }
    }

    /// Parses the Moving AI `.map` format (`type`, `height`, `width`, `map`, then the rows;
    /// `.` and `G` free, `@ O T S W` blocked; CRLF tolerated). `origin` names the source in
    /// errors.
    pub fn from_moving_ai_str(text: &str, origin: &str) -> Result<Self, GridError> {
        let err = |line: usize, reason: String| GridError::Parse {
            origin: origin.to_string(),
            line,
            reason,
        };
        let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim_end()));
        let (mut width, mut height) = (None, None);
        loop {
            let Some((n, line)) = lines.next() else {
                return Err(err(text.lines().count(), "no `map` line".into()));
            };
            let mut words = line.split_whitespace();
            match (words.next(), words.next()) {
                (Some("map"), None) => break,
                (Some("type"), Some(_)) => {}
                (Some(key @ ("height" | "width")), Some(v)) => {
                    let value: usize =
                        v.parse().ok().filter(|&v| v > 0).ok_or_else(|| {
                            err(n, format!("{key} `{v}` is not a positive integer"))
                        })?;
                    if key == "height" {
                        height = Some(value);
                    } else {
                        width = Some(value);
                    }
                }
                (None, _) => {}
                _ => return Err(err(n, format!("unexpected header line `{line}`"))),
            }
        }
        let header_end = text
            .lines()
            .position(|l| l.trim_end() == "map")
            .unwrap_or(0)
            + 1;
        let width = width.ok_or_else(|| err(header_end, "header has no `width`".into()))?;
        let height = height.ok_or_else(|| err(header_end, "header has no `height`".into()))?;
        // A header may claim any size; the rows that follow are what counts (a hostile
        // `width`×`height` overflowed here: tests/cli_bad_input.rs).
        let cells = width
            .checked_mul(height)
            .ok_or_else(|| err(header_end, format!("{width} × {height} cells is too many")))?;
        let mut blocked = Vec::with_capacity(cells.min(text.len()));
        for row in 0..height {
            let Some((n, line)) = lines.next() else {
                return Err(err(
                    header_end + row,
                    format!("expected {height} rows, found {row}"),
                ));
            };
            if line.chars().count() != width {
                return Err(err(
                    n,
                    format!("row has {} cells, expected {width}", line.chars().count()),
                ));
            }
            for (col, ch) in line.chars().enumerate() {
                blocked.push(match ch {
                    '.' | 'G' => false,
                    '@' | 'O' | 'T' | 'S' | 'W' => true,
                    other => {
                        return Err(err(
                            n,
                            format!("unknown cell `{other}` at column {}", col + 1),
                        ))
                    }
                });
            }
        }
        if let Some((n, line)) = lines.find(|(_, l)| !l.is_empty()) {
            return Err(err(n, format!("text after the {height} rows: `{line}`")));
        }
        Self::new(width, height, blocked)
    }

    /// Decodes a PNG: a pixel is blocked when its luminance, composited over white, is below
    /// half (dark is blocked). Pixel row 0 is the top row, as in a map file.
    pub fn from_png_bytes(bytes: &[u8], origin: &str) -> Result<Self, GridError> {
        let png_err = |e: png::DecodingError| GridError::Png {
            origin: origin.to_string(),
            reason: e.to_string(),
        };
        let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        decoder.set_transformations(png::Transformations::normalize_to_color8());
        let mut reader = decoder.read_info().map_err(png_err)?;
        let mut buf = vec![0u8; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).map_err(png_err)?;
        let channels = info.color_type.samples();
        let (width, height) = (info.width as usize, info.height as usize);
        let mut blocked = Vec::with_capacity(width * height);
        for row in buf.chunks(info.line_size).take(height) {
            for px in row.chunks(channels).take(width) {
                let (lum, alpha) = match *px {
                    [g] => (f64::from(g), 255.0),
                    [g, a] => (f64::from(g), f64::from(a)),
                    [r, g, b] => (luminance(r, g, b), 255.0),
                    [r, g, b, a] => (luminance(r, g, b), f64::from(a)),
                    _ => (255.0, 255.0),
                };
                let a = alpha / 255.0;
                blocked.push(lum * a + 255.0 * (1.0 - a) < 128.0);
            }
        }
        Self::new(width, height, blocked)
    }

    /// The `w` × `h` window whose top-left cell is column `x`, row `y`.
    pub fn crop(&self, x: usize, y: usize, w: usize, h: usize) -> Result<Self, GridError> {
        if w == 0 || h == 0 || x + w > self.width || y + h > self.height {
            return Err(GridError::Crop {
                x,
                y,
                w,
                h,
                width: self.width,
                height: self.height,
            });
        }
        let blocked = (y..y + h)
            .flat_map(|r| self.blocked[r * self.width + x..r * self.width + x + w].iter())
            .copied()
            .collect();
        Self::new(w, h, blocked)
    }

    /// Whether cell (`column`, `row`) is blocked; cells outside the grid count as blocked.
    pub fn is_blocked(&self, column: i64, row: i64) -> bool {
        if column < 0 || row < 0 || column as usize >= self.width || row as usize >= self.height {
            return true;
        }
        self.blocked[row as usize * self.width + column as usize]
    }

    /// Number of free cells.
    pub fn free_cells(&self) -> usize {
        self.blocked.iter().filter(|b| !**b).count()
    }

    /// The largest 4-connected component of free cells: one of its cells as
    /// `(column, row)` and its size in cells; `None` when every cell is blocked.
    pub fn largest_free_component(&self) -> Option<((usize, usize), usize)> {
        let free: Vec<bool> = self.blocked.iter().map(|b| !b).collect();
        let mut seen = vec![false; free.len()];
        let mut best: Option<((usize, usize), usize)> = None;
        for start in 0..free.len() {
            if !free[start] || seen[start] {
                continue;
            }
            let component = flood(self.width, self.height, &free, start);
            let mut size = 0;
            for (s, &inside) in seen.iter_mut().zip(&component) {
                if inside {
                    *s = true;
                    size += 1;
                }
            }
            if best.is_none_or(|(_, b)| size > b) {
                best = Some(((start % self.width, start / self.width), size));
            }
        }
        best
    }
}

fn luminance(r: u8, g: u8, b: u8) -> f64 {
    // ITU-R BT.601 luma weights.
    0.299 * f64::from(r) + 0.587 * f64::from(g) + 0.114 * f64::from(b)
}

/// Parameters of the grid-to-polygon conversion.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GridSceneOptions {
    /// Ramer–Douglas–Peucker tolerance in cells, in [0, 0.5]; 0 keeps the exact staircase.
    /// Default 0.5.
    pub simplify_tolerance_cells: f64,
    /// Goal disk radius written to the scene, metres; default none (the format's 0.1).
    pub goal_radius_m: Option<f64>,
    /// Scene description; default none.
    pub description: Option<String>,
}

impl Default for GridSceneOptions {
    fn default() -> Self {
        Self {
            simplify_tolerance_cells: 0.5,
            goal_radius_m: None,
            description: None,
        }
    }
}

impl GridSceneOptions {
    /// Checks every field's range, naming the bad key.
    pub fn validate(&self) -> Result<(), GridError> {
        let t = self.simplify_tolerance_cells;
        if !(0.0..=0.5).contains(&t) {
            return Err(GridError::Config {
                key: "simplify_tolerance_cells",
                value: t.to_string(),
                reason: "must lie in [0, 0.5]",
            });
        }
        if let Some(r) = self.goal_radius_m {
            if !(r.is_finite() && r > 0.0) {
                return Err(GridError::Config {
                    key: "goal_radius_m",
                    value: r.to_string(),
                    reason: "must be finite and > 0",
                });
            }
        }
        Ok(())
    }
}

/// The free space of a grid around its goal, metres in the scene frame: one outer ring and
/// its holes, each counter-clockwise, without the closing repeat.
#[derive(Debug, Clone, PartialEq)]
pub struct GridPolygons {
    /// The outer boundary of the goal's free component.
    pub arena: Vec<Point2>,
    /// Blocked islands inside it.
    pub obstacles: Vec<Vec<Point2>>,
}

impl GridPolygons {
    /// The free space as one `geo` polygon.
    pub fn to_polygon(&self) -> Polygon<f64> {
        let ring =
            |pts: &[Point2]| LineString::from(pts.iter().map(|p| (p[0], p[1])).collect::<Vec<_>>());
        Polygon::new(
            ring(&self.arena),
            self.obstacles.iter().map(|o| ring(o)).collect(),
        )
    }
}

/// The free component of `grid` that holds `goal` (metres, scene frame), as polygons.
pub fn grid_polygons(
    grid: &OccupancyGrid,
    cell_m: f64,
    goal: Point2,
    options: &GridSceneOptions,
) -> Result<GridPolygons, GridError> {
    check_cell(cell_m)?;
    options.validate()?;
    let goal_cell = cell_of(grid, cell_m, goal, "goal")?;
    let free = goal_component(grid, goal_cell);
    let rings = trace_rings(grid.width, grid.height, &free);
    let mut tolerance = options.simplify_tolerance_cells;
    let polygon = loop {
        let candidate = assemble(&rings, tolerance);
        if candidate.is_valid() || tolerance == 0.0 {
            break candidate;
        }
        tolerance = if tolerance > 0.01 {
            tolerance / 2.0
        } else {
            0.0
        };
    };
    let to_m = |ring: &LineString<f64>| -> Vec<Point2> {
        let mut pts: Vec<Point2> = ring
            .coords()
            .map(|c| [c.x * cell_m, c.y * cell_m])
            .collect();
        pts.pop();
        pts
    };
    let out = GridPolygons {
        arena: to_m(polygon.exterior()),
        obstacles: polygon.interiors().iter().map(to_m).collect(),
    };
    let goal_cells = geo::Point::new(goal[0] / cell_m, goal[1] / cell_m);
    if !polygon.contains(&goal_cells) {
        return Err(GridError::BadPoint {
            which: "goal",
            x: goal[0],
            y: goal[1],
            reason: "outside the simplified free space (too close to a wall)",
        });
    }
    Ok(out)
}

/// A scene file (TOML, `scene-format.md`) for the free component of `grid` around `goal`,
/// with the default [`GridSceneOptions`]. Goal and start are metres in the scene frame.
pub fn scene_toml_from_grid(
    grid: &OccupancyGrid,
    cell_m: f64,
    goal: Point2,
    start: Option<Point2>,
    name: &str,
) -> Result<String, GridError> {
    scene_toml_from_grid_with(
        grid,
        cell_m,
        goal,
        start,
        name,
        &GridSceneOptions::default(),
    )
}

/// [`scene_toml_from_grid`] with explicit options.
pub fn scene_toml_from_grid_with(
    grid: &OccupancyGrid,
    cell_m: f64,
    goal: Point2,
    start: Option<Point2>,
    name: &str,
    options: &GridSceneOptions,
) -> Result<String, GridError> {
    let name_ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-');
    if !name_ok {
        return Err(GridError::Config {
            key: "name",
            value: name.to_string(),
            reason: "must match [a-z0-9_-]+",
        });
    }
    let polygons = grid_polygons(grid, cell_m, goal, options)?;
    if let Some(s) = start {
        let (col, row) = cell_of(grid, cell_m, s, "start")?;
        let goal_cell = cell_of(grid, cell_m, goal, "goal")?;
        if !goal_component(grid, goal_cell)[row * grid.width + col] {
            return Err(GridError::BadPoint {
                which: "start",
                x: s[0],
                y: s[1],
                reason: "not connected to the goal through free cells",
            });
        }
    }
    let round = |p: &Point2| p.map(|v| (v * 1e9).round() / 1e9);
    let file = SceneFile {
        name: name.to_string(),
        description: options.description.clone(),
        arena: ArenaTable {
            polygon: polygons.arena.iter().map(round).collect(),
        },
        obstacles: polygons
            .obstacles
            .iter()
            .map(|o| ObstacleTable::Polygon {
                points: o.iter().map(round).collect(),
            })
            .collect(),
        goal: GoalTable {
            position: goal,
            radius: options.goal_radius_m,
        },
        flight: FlightTable {
            start,
            ..FlightTable::default()
        },
        mesh: MeshTable::default(),
    };
    Ok(toml::to_string(&file)?)
}

fn check_cell(cell_m: f64) -> Result<(), GridError> {
    if cell_m.is_finite() && cell_m > 0.0 {
        Ok(())
    } else {
        Err(GridError::Config {
            key: "cell_m",
            value: cell_m.to_string(),
            reason: "must be finite and > 0",
        })
    }
}

/// The (column, row) of the free cell holding `p` (metres, scene frame).
fn cell_of(
    grid: &OccupancyGrid,
    cell_m: f64,
    p: Point2,
    which: &'static str,
) -> Result<(usize, usize), GridError> {
    let bad = |reason| GridError::BadPoint {
        which,
        x: p[0],
        y: p[1],
        reason,
    };
    let col = (p[0] / cell_m).floor();
    let up = (p[1] / cell_m).floor();
    if !(col >= 0.0 && up >= 0.0 && col < grid.width as f64 && up < grid.height as f64) {
        return Err(bad("outside the grid"));
    }
    let (col, row) = (col as usize, grid.height - 1 - up as usize);
    if grid.blocked[row * grid.width + col] {
        return Err(bad("in a blocked cell"));
    }
    Ok((col, row))
}

/// Free cells of the 4-connected component holding `start`, with saddles resolved by
/// blocking cells (never `start`), repeated until none is left.
fn goal_component(grid: &OccupancyGrid, start: (usize, usize)) -> Vec<bool> {
    let (w, h) = (grid.width, grid.height);
    let mut free: Vec<bool> = grid.blocked.iter().map(|b| !b).collect();
    let start_index = start.1 * w + start.0;
    loop {
        free = flood(w, h, &free, start_index);
        let at = |free: &[bool], c: usize, r: usize| free[r * w + c];
        let mut changed = false;
        for r in 1..h {
            for c in 1..w {
                let (tl, tr, bl, br) = ((c - 1, r - 1), (c, r - 1), (c - 1, r), (c, r));
                let pair = if at(&free, tl.0, tl.1)
                    && at(&free, br.0, br.1)
                    && !at(&free, tr.0, tr.1)
                    && !at(&free, bl.0, bl.1)
                {
                    [tl, br]
                } else if at(&free, tr.0, tr.1)
                    && at(&free, bl.0, bl.1)
                    && !at(&free, tl.0, tl.1)
                    && !at(&free, br.0, br.1)
                {
                    [tr, bl]
                } else {
                    continue;
                };
                // Block the cell with fewer free neighbours (a spur), never the start.
                let degree = |(c, r): (usize, usize)| {
                    [(0, 1), (2, 1), (1, 0), (1, 2)]
                        .iter()
                        .filter(|(dc, dr)| {
                            let (cc, rr) = ((c + dc).wrapping_sub(1), (r + dr).wrapping_sub(1));
                            cc < w && rr < h && free[rr * w + cc]
                        })
                        .count()
                };
                let victim = if pair[0].1 * w + pair[0].0 == start_index
                    || (pair[1].1 * w + pair[1].0 != start_index
                        && degree(pair[1]) < degree(pair[0]))
                {
                    pair[1]
                } else {
                    pair[0]
                };
                free[victim.1 * w + victim.0] = false;
                changed = true;
            }
        }
        if !changed {
            return free;
        }
    }
}

/// The 4-connected component of `free` holding `start`.
fn flood(w: usize, h: usize, free: &[bool], start: usize) -> Vec<bool> {
    let mut out = vec![false; free.len()];
    let mut queue = VecDeque::from([start]);
    out[start] = free[start];
    while let Some(i) = queue.pop_front() {
        let (c, r) = (i % w, i / w);
        let mut visit = |j: usize| {
            if free[j] && !out[j] {
                out[j] = true;
                queue.push_back(j);
            }
        };
        if c > 0 {
            visit(i - 1);
        }
        if c + 1 < w {
            visit(i + 1);
        }
        if r > 0 {
            visit(i - w);
        }
        if r + 1 < h {
            visit(i + w);
        }
    }
    out
}

/// Boundary rings of the free cells along unit cell edges, lattice coordinates (x = column,
/// y = rows from the bottom), free space on the left.
fn trace_rings(w: usize, h: usize, free: &[bool]) -> Vec<Vec<[i64; 2]>> {
    let is_free = |c: i64, r: i64| {
        c >= 0
            && r >= 0
            && (c as usize) < w
            && (r as usize) < h
            && free[r as usize * w + c as usize]
    };
    let mut next: HashMap<[i64; 2], [i64; 2]> = HashMap::new();
    let hh = h as i64;
    for r in 0..hh {
        for c in 0..w as i64 {
            if !is_free(c, r) {
                continue;
            }
            let (yb, yt) = (hh - r - 1, hh - r);
            if !is_free(c, r + 1) {
                next.insert([c, yb], [c + 1, yb]);
            }
            if !is_free(c + 1, r) {
                next.insert([c + 1, yb], [c + 1, yt]);
            }
            if !is_free(c, r - 1) {
                next.insert([c + 1, yt], [c, yt]);
            }
            if !is_free(c - 1, r) {
                next.insert([c, yt], [c, yb]);
            }
        }
    }
    let mut starts: Vec<[i64; 2]> = next.keys().copied().collect();
    starts.sort_unstable();
    let mut rings = Vec::new();
    for s in starts {
        if !next.contains_key(&s) {
            continue;
        }
        let mut ring = Vec::new();
        let mut at = s;
        while let Some(to) = next.remove(&at) {
            ring.push(at);
            at = to;
        }
        rings.push(ring);
    }
    rings
}

fn drop_collinear(ring: Vec<[i64; 2]>) -> Vec<[i64; 2]> {
    let n = ring.len();
    (0..n)
        .filter(|&i| {
            let (a, b, c) = (ring[(i + n - 1) % n], ring[i], ring[(i + 1) % n]);
            (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) != 0
        })
        .map(|i| ring[i])
        .collect()
}

/// Distance from a unit staircase corner to the chord through its two edge midpoints,
/// cells: how far cutting corners moves the boundary.
const CORNER_CUT_CELLS: f64 = std::f64::consts::SQRT_2 / 4.0;

/// One polygon from traced unit-edge rings (the counter-clockwise one outside, the others
/// holes), each ring moved by at most `tolerance` cells where that keeps it simple: below
/// [`CORNER_CUT_CELLS`] by RDP on the exact corners; from there on through the midpoints of
/// the unit cell edges (which turns a 45° staircase into a straight line), then RDP with
/// what is left of the tolerance.
fn assemble(rings: &[Vec<[i64; 2]>], tolerance: f64) -> Polygon<f64> {
    let mut exterior = LineString::new(vec![]);
    let mut holes = Vec::new();
    for ring in rings {
        let exact_points: Vec<(f64, f64)> = drop_collinear(ring.clone())
            .iter()
            .map(|p| (p[0] as f64, p[1] as f64))
            .collect();
        let exact = Polygon::new(LineString::from(exact_points), vec![]);
        let simplified = if tolerance >= CORNER_CUT_CELLS {
            // Doubled midpoints are integers, so the collinearity test stays exact.
            let n = ring.len();
            let doubled: Vec<[i64; 2]> = (0..n)
                .map(|i| {
                    [
                        ring[i][0] + ring[(i + 1) % n][0],
                        ring[i][1] + ring[(i + 1) % n][1],
                    ]
                })
                .collect();
            let mid: Vec<(f64, f64)> = drop_collinear(doubled)
                .iter()
                .map(|p| (p[0] as f64 / 2.0, p[1] as f64 / 2.0))
                .collect();
            Polygon::new(LineString::from(mid), vec![]).simplify(tolerance - CORNER_CUT_CELLS)
        } else {
            exact.simplify(tolerance)
        };
        let chosen = if simplified.is_valid() && simplified.unsigned_area() > 0.0 {
            simplified
        } else {
            exact
        };
        let ccw = chosen.signed_area() > 0.0;
        let (mut ring_out, _) = chosen.into_inner();
        if ccw && exterior.0.is_empty() {
            exterior = ring_out;
        } else {
            if !ccw {
                ring_out.0.reverse();
            }
            holes.push(ring_out);
        }
    }
    Polygon::new(exterior, holes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn largest_free_component_finds_the_biggest_pocket() {
        // Two pockets split by a wall column: 2 cells on the left, 6 on the right.
        let text = "type octile\nheight 2\nwidth 5\nmap\n.@...\n.@...\n";
        let grid = OccupancyGrid::from_moving_ai_str(text, "t.map").expect("grid");
        let (cell, size) = grid.largest_free_component().expect("free cells");
        assert_eq!(size, 6);
        assert!(cell.0 >= 2, "{cell:?}");
        let blocked = OccupancyGrid::new(2, 1, vec![true, true]).expect("grid");
        assert_eq!(blocked.largest_free_component(), None);
    }

    #[test]
    fn rejects_a_row_of_the_wrong_length_naming_the_line() {
        let text = "type octile\r\nheight 2\r\nwidth 3\r\nmap\r\n...\r\n..\r\n";
        let e = OccupancyGrid::from_moving_ai_str(text, "t.map").expect_err("short row");
        assert_eq!(e.to_string(), "t.map: line 6: row has 2 cells, expected 3");
    }

    #[test]
    fn rejects_unknown_cells() {
        let text = "type octile\nheight 1\nwidth 2\nmap\n.x\n";
        let e = OccupancyGrid::from_moving_ai_str(text, "t.map").expect_err("bad cell");
        assert!(
            e.to_string()
                .contains("line 5: unknown cell `x` at column 2"),
            "{e}"
        );
    }

    #[test]
    fn png_dark_pixels_are_blocked_and_transparent_ones_free() {
        // 3 × 2 RGBA: black, white, dark grey / transparent black, mid grey, dark red.
        let pixels: [u8; 24] = [
            0, 0, 0, 255, 255, 255, 255, 255, 60, 60, 60, 255, //
            0, 0, 0, 0, 140, 140, 140, 255, 120, 0, 0, 255,
        ];
        let mut bytes = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut bytes, 3, 2);
            encoder.set_color(png::ColorType::Rgba);
            encoder.set_depth(png::BitDepth::Eight);
            let mut writer = encoder.write_header().expect("header");
            writer.write_image_data(&pixels).expect("pixels");
        }
        let g = OccupancyGrid::from_png_bytes(&bytes, "t.png").expect("png");
        assert_eq!((g.width, g.height), (3, 2));
        assert_eq!(g.blocked, vec![true, false, true, false, false, true]);
    }

    #[test]
    fn crop_takes_the_window_from_the_top_left() {
        let text = "type octile\nheight 3\nwidth 3\nmap\n.@.\n...\n@..\n";
        let g = OccupancyGrid::from_moving_ai_str(text, "t").expect("grid");
        let c = g.crop(1, 1, 2, 2).expect("crop");
        assert_eq!(c.blocked, vec![false, false, false, false]);
        let c = g.crop(0, 0, 2, 1).expect("crop");
        assert_eq!(c.blocked, vec![false, true]);
        assert!(g.crop(2, 2, 2, 1).is_err());
    }

    #[test]
    fn a_diagonal_saddle_is_resolved_by_blocking_a_cell() {
        // Free cells meeting only at a corner, the rest connected around: a checkerboard
        // vertex in the middle.
        let text = "type octile\nheight 4\nwidth 4\nmap\n....\n.@..\n..@.\n....\n";
        let g = OccupancyGrid::from_moving_ai_str(text, "t").expect("grid");
        let free = goal_component(&g, (0, 0));
        assert_eq!(free.iter().filter(|f| **f).count(), g.free_cells() - 1);
        let rings = trace_rings(4, 4, &free);
        assert_eq!(rings.len(), 2);
    }
}
