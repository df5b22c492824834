//! Pictures: renders a planned field over its scene as a PNG a person can read.
//!
//! Takes a [`Field`] and the [`Scene`] it was planned for; draws, top down, the
//! navigation function V as a colour map with contours, the mesh faintly, policy
//! streamlines, the true obstacles and walls (dark), the inflation margin
//! (light), the start and the goal. Text (title, scale) needs a TrueType font;
//! the DejaVu fonts Debian installs are used when present, and the picture is
//! drawn without text otherwise.

use std::path::Path;

use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;
use rayon::prelude::*;
use thiserror::Error;

use crate::field::{follow_policy, Field, NavigationField, StreamlineOptions};
use crate::scene::{ClearanceMap, Point2, Scene};

/// Errors from drawing a picture.
#[derive(Debug, Error)]
pub enum PlotError {
    /// Drawing failed.
    #[error("drawing {path}: {reason}")]
    Draw {
        /// Output file.
        path: String,
        /// What failed.
        reason: String,
    },
}

/// What to draw and how large.
#[derive(Debug, Clone)]
pub struct PlotOptions {
    /// Picture width in pixels (height follows the arena's aspect). Default 1000.
    pub width_px: u32,
    /// Number of V contour levels. Default 24.
    pub contour_levels: usize,
    /// Streamline seeds per arena side. Default 9.
    pub streamline_seeds: usize,
    /// Extra polylines drawn on top (e.g. a flown path), world metres.
    pub paths: Vec<Vec<Point2>>,
}

impl Default for PlotOptions {
    fn default() -> Self {
        Self {
            width_px: 1000,
            contour_levels: 24,
            streamline_seeds: 9,
            paths: Vec::new(),
        }
    }
}

/// Where a sans-serif TrueType font is looked for (Debian/Ubuntu, Arch, other Linux,
/// Fedora, macOS): plotters' `ab_glyph` backend does not look fonts up itself.
/// Line colours for pictures with several lines (one per model, one per drone), in turn
/// (matplotlib's "tab" colours).
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
    RGBColor(227, 119, 194),
];

const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Registers a system TrueType font once (as `sans-serif`); false when none is found.
pub(crate) fn font_available() -> bool {
    static FONT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FONT.get_or_init(|| {
        for path in FONT_CANDIDATES {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// Maps world metres to pixels.
#[derive(Debug, Clone, Copy)]
struct View {
    min: Point2,
    scale: f64,
    height_px: u32,
    margin_px: u32,
    top_px: u32,
}

impl View {
    fn px(&self, p: Point2) -> (i32, i32) {
        let x = self.margin_px as f64 + (p[0] - self.min[0]) * self.scale;
        let y = self.top_px as f64 + self.height_px as f64 - (p[1] - self.min[1]) * self.scale;
        (x.round() as i32, y.round() as i32)
    }

    fn world(&self, x: u32, y: u32) -> Point2 {
        [
            self.min[0] + (x as f64 + 0.5 - self.margin_px as f64) / self.scale,
            self.min[1]
                + (self.top_px as f64 + self.height_px as f64 - y as f64 - 0.5) / self.scale,
        ]
    }
}

/// Draws `field` over `scene` into a PNG at `path`.
pub fn render_field_png(
    field: &Field,
    scene: &Scene,
    path: &Path,
    opts: &PlotOptions,
) -> Result<(), PlotError> {
    let err = |e: &dyn std::fmt::Display| PlotError::Draw {
        path: path.display().to_string(),
        reason: e.to_string(),
    };
    let (min, max) = bounds(&scene.arena);
    let margin_px = 30u32;
    let top_px = 50u32;
    let plot_w = opts.width_px.max(200) - 2 * margin_px;
    let scale = plot_w as f64 / (max[0] - min[0]);
    let plot_h = ((max[1] - min[1]) * scale).ceil() as u32;
    let (w, h) = (plot_w + 2 * margin_px, plot_h + top_px + margin_px);
    let view = View {
        min,
        scale,
        height_px: plot_h,
        margin_px,
        top_px,
    };

    // Raster layer: V colour map, contours, obstacles and margins, per pixel.
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let vmax = field
        .value()
        .iter()
        .copied()
        .fold(0.0f64, f64::max)
        .max(1e-12);
    let levels = opts.contour_levels.max(1) as f64;
    let mut level = vec![i64::MIN; (w * h) as usize];
    // One row of pixels per task: the rows are independent.
    let rows = buf
        .par_chunks_exact_mut((w * 3) as usize)
        .zip(level.par_chunks_exact_mut(w as usize))
        .enumerate()
        .skip(top_px as usize)
        .take(plot_h as usize);
    rows.for_each(|(y, (row, row_level))| {
        for x in margin_px..margin_px + plot_w {
            let p = view.world(x, y as u32);
            let rgb = match field.value_at(p) {
                Some(value) => {
                    let s = (value / vmax).clamp(0.0, 1.0);
                    row_level[x as usize] = (s * levels).floor() as i64;
                    let c = ViridisRGB.get_color(s);
                    [c.0, c.1, c.2]
                }
                None if scene.clearance_m(p) < 0.0 => [70, 70, 70],
                None => [205, 205, 205],
            };
            let i = (x * 3) as usize;
            row[i..i + 3].copy_from_slice(&rgb);
        }
    });
    for y in top_px..top_px + plot_h - 1 {
        for x in margin_px..margin_px + plot_w - 1 {
            let l = level[(y * w + x) as usize];
            let r = level[(y * w + x + 1) as usize];
            let d = level[((y + 1) * w + x) as usize];
            if l != i64::MIN && ((r != i64::MIN && r != l) || (d != i64::MIN && d != l)) {
                let i = ((y * w + x) * 3) as usize;
                for c in &mut buf[i..i + 3] {
                    *c = (*c as f64 * 0.45) as u8;
                }
            }
        }
    }

    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        draw_vectors(&root, field, scene, &view, opts).map_err(|e| err(&e))?;
        if font_available() {
            let eps = field.provenance().temperature_m;
            let law = if eps == 1.0 {
                "V = -ln z".to_string()
            } else {
                format!("V = -{eps} ln z")
            };
            let title = format!(
                "{}: {law} ({}, {}), {} nodes; max V {:.2} m",
                scene.name,
                field.provenance().model_id,
                field.provenance().variant,
                field.mesh().node_count(),
                vmax
            );
            root.draw(&Text::new(
                title,
                (margin_px as i32, 14),
                ("sans-serif", 18).into_font(),
            ))
            .map_err(|e| err(&e))?;
            let legend =
                "colour: V (low = dark); lines: policy streamlines; green: start; red: goal";
            root.draw(&Text::new(
                legend,
                (margin_px as i32, 34),
                ("sans-serif", 13).into_font(),
            ))
            .map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    image::save_buffer(path, &buf, w, h, image::ColorType::Rgb8).map_err(|e| err(&e))
}

fn draw_vectors<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    field: &Field,
    scene: &Scene,
    view: &View,
    opts: &PlotOptions,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let mesh = field.mesh();
    let faint = RGBAColor(255, 255, 255, 0.12);
    for e in &mesh.edges {
        let a = view.px(mesh.nodes[e[0] as usize]);
        let b = view.px(mesh.nodes[e[1] as usize]);
        root.draw(&PathElement::new(vec![a, b], faint))?;
    }
    for line in streamlines(field, scene, opts.streamline_seeds) {
        let pts: Vec<(i32, i32)> = line.iter().map(|&p| view.px(p)).collect();
        root.draw(&PathElement::new(
            pts,
            RGBAColor(255, 255, 255, 0.85).stroke_width(1),
        ))?;
    }
    for ring in scene_rings(scene) {
        let pts: Vec<(i32, i32)> = ring.iter().map(|&p| view.px(p)).collect();
        root.draw(&PathElement::new(pts, BLACK.stroke_width(2)))?;
    }
    for path in &opts.paths {
        let pts: Vec<(i32, i32)> = path.iter().map(|&p| view.px(p)).collect();
        root.draw(&PathElement::new(
            pts,
            RGBColor(255, 140, 0).stroke_width(3),
        ))?;
    }
    let goal = scene.goal;
    let r_px = (goal.radius_m * view.scale).round().max(3.0) as i32;
    root.draw(&Circle::new(
        view.px(goal.position),
        r_px,
        RED.stroke_width(3),
    ))?;
    if let Some(start) = scene.flight.start {
        root.draw(&Circle::new(view.px(start), 6, GREEN.filled()))?;
    }
    Ok(())
}

/// Rings (closed polylines) of the true free space: arena walls and obstacles.
fn scene_rings(scene: &Scene) -> Vec<Vec<Point2>> {
    let mut rings = Vec::new();
    for poly in &scene.free_space().0 {
        for ring in std::iter::once(poly.exterior()).chain(poly.interiors()) {
            rings.push(ring.coords().map(|c| [c.x, c.y]).collect());
        }
    }
    rings
}

/// Integrates the normalised policy from a grid of seeds until the goal, a stall or
/// the edge of the field.
pub fn streamlines(field: &dyn NavigationField, scene: &Scene, seeds: usize) -> Vec<Vec<Point2>> {
    let (min, max) = bounds(&scene.arena);
    let step = 0.004 * (max[0] - min[0]).max(max[1] - min[1]);
    let n = seeds.max(1);
    let mut lines = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let seed = [
                min[0] + (i as f64 + 0.5) / n as f64 * (max[0] - min[0]),
                min[1] + (j as f64 + 0.5) / n as f64 * (max[1] - min[1]),
            ];
            let line = follow_policy(
                field,
                seed,
                &StreamlineOptions {
                    step_m: step,
                    goal: scene.goal.position,
                    goal_radius_m: scene.goal.radius_m,
                    max_length_m: 4000.0 * step,
                },
            );
            if line.points.len() > 2 {
                lines.push(line.points);
            }
        }
    }
    lines
}

/// Axis-aligned bounds of a point set.
pub fn bounds(points: &[Point2]) -> (Point2, Point2) {
    let mut min = [f64::INFINITY; 2];
    let mut max = [f64::NEG_INFINITY; 2];
    for p in points {
        for k in 0..2 {
            min[k] = min[k].min(p[k]);
            max[k] = max[k].max(p[k]);
        }
    }
    (min, max)
}
