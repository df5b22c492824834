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
    // Left: the y axis's labels; right: the colour bar of V; bottom: the x axis's labels.
    let margin_px = 56u32;
    let right_px = 96u32;
    let bottom_px = 46u32;
    let top_px = 50u32;
    let plot_w = opts.width_px.max(300) - margin_px - right_px;
    let scale = plot_w as f64 / (max[0] - min[0]);
    let plot_h = ((max[1] - min[1]) * scale).ceil() as u32;
    let (w, h) = (plot_w + margin_px + right_px, plot_h + top_px + bottom_px);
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

    // The colour bar's gradient, V = 0 at the bottom to the largest V at the top.
    let bar_x = margin_px + plot_w + 24;
    for y in top_px..top_px + plot_h {
        let s = 1.0 - f64::from(y - top_px) / f64::from(plot_h.max(2) - 1);
        let c = ViridisRGB.get_color(s);
        for x in bar_x..bar_x + COLOUR_BAR_WIDTH_PX {
            let i = ((y * w + x) * 3) as usize;
            buf[i..i + 3].copy_from_slice(&[c.0, c.1, c.2]);
        }
    }

    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        draw_vectors(&root, field, scene, &view, opts).map_err(|e| err(&e))?;
        let frame = Frame {
            view,
            max,
            plot_w,
            bar_x,
            vmax,
        };
        draw_axes(&root, &frame, font_available()).map_err(|e| err(&e))?;
        if font_available() {
            draw_title(&root, field, scene, margin_px as i32, vmax).map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    image::save_buffer(path, &buf, w, h, image::ColorType::Rgb8).map_err(|e| err(&e))
}

/// The title (scene, law, model, mesh, largest V) and the legend line above the plot.
fn draw_title<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    field: &Field,
    scene: &Scene,
    left_px: i32,
    vmax: f64,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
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
        (left_px, 14),
        ("sans-serif", 18).into_font(),
    ))?;
    let legend = "colour: V, m (bar, right); lines: policy streamlines; green: start; red: goal; axes in metres";
    root.draw(&Text::new(
        legend,
        (left_px, 34),
        ("sans-serif", 13).into_font(),
    ))
}

/// Width of the colour bar of V, pixels.
const COLOUR_BAR_WIDTH_PX: u32 = 18;

/// Where the plot and its colour bar lie in the picture.
struct Frame {
    view: View,
    /// The arena's upper corner, m.
    max: Point2,
    plot_w: u32,
    /// Left edge of the colour bar, pixels.
    bar_x: u32,
    /// V at the top of the colour bar, m.
    vmax: f64,
}

/// A round tick spacing (1, 2 or 5 × a power of ten) giving about `target` ticks over
/// `span`.
fn tick_step(span: f64, target: f64) -> f64 {
    let raw = (span / target.max(1.0)).max(f64::MIN_POSITIVE);
    let decade = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * decade)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * decade)
}

/// The multiples of `step` within `[lo, hi]` (a hair of slack at both ends).
fn ticks(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A tick's label: as many decimals as the step needs.
fn tick_label(value: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    format!("{:.*}", decimals, value + 0.0)
}

/// The x and y axes in metres (a frame with ticks, labelled when a font is there) and the
/// colour bar's frame, ticks and labels.
fn draw_axes<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    frame: &Frame,
    text: bool,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let view = &frame.view;
    let (x0, y0) = view.px(view.min);
    let (x1, y1) = view.px(frame.max);
    root.draw(&Rectangle::new([(x0, y1), (x1, y0)], BLACK.stroke_width(1)))?;
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    let font = ("sans-serif", 13).into_font().color(&BLACK);
    let centred = font.pos(Pos::new(HPos::Center, VPos::Top));
    let right_aligned = font.pos(Pos::new(HPos::Right, VPos::Center));
    let left_aligned = font.pos(Pos::new(HPos::Left, VPos::Center));
    let span = (frame.max[0] - view.min[0]).max(frame.max[1] - view.min[1]);
    let step = tick_step(span, 8.0);
    for x in ticks(view.min[0], frame.max[0], step) {
        let (px, _) = view.px([x, view.min[1]]);
        root.draw(&PathElement::new(vec![(px, y0), (px, y0 + 5)], BLACK))?;
        if text {
            root.draw(&Text::new(
                tick_label(x, step),
                (px, y0 + 7),
                centred.clone(),
            ))?;
        }
    }
    for y in ticks(view.min[1], frame.max[1], step) {
        let (_, py) = view.px([view.min[0], y]);
        root.draw(&PathElement::new(vec![(x0 - 5, py), (x0, py)], BLACK))?;
        if text {
            root.draw(&Text::new(
                tick_label(y, step),
                (x0 - 8, py),
                right_aligned.clone(),
            ))?;
        }
    }
    let bar = (
        frame.bar_x as i32,
        frame.bar_x as i32 + COLOUR_BAR_WIDTH_PX as i32,
    );
    root.draw(&Rectangle::new(
        [(bar.0, y1), (bar.1, y0)],
        BLACK.stroke_width(1),
    ))?;
    let v_step = tick_step(frame.vmax, 5.0);
    for v in ticks(0.0, frame.vmax, v_step) {
        let py = y0 - ((v / frame.vmax) * f64::from(y0 - y1)).round() as i32;
        root.draw(&PathElement::new(vec![(bar.1, py), (bar.1 + 4, py)], BLACK))?;
        if text {
            root.draw(&Text::new(
                tick_label(v, v_step),
                (bar.1 + 6, py),
                left_aligned.clone(),
            ))?;
        }
    }
    if text {
        let mid_x = x0 + frame.plot_w as i32 / 2;
        root.draw(&Text::new("x (m)", (mid_x, y0 + 24), centred.clone()))?;
        root.draw(&Text::new("y (m)", (4, y1 - 16), font.clone()))?;
        root.draw(&Text::new("V (m)", (bar.0 - 4, y1 - 16), font))?;
    }
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_steps_are_round_and_give_about_the_asked_count() {
        assert_eq!(tick_step(4.0, 8.0), 0.5);
        assert_eq!(tick_step(3.0, 8.0), 0.5);
        assert_eq!(tick_step(10.0, 8.0), 2.0);
        assert_eq!(tick_step(0.9, 5.0), 0.2);
        for span in [0.013, 0.7, 3.3, 47.0, 900.0] {
            let step = tick_step(span, 8.0);
            let count = span / step;
            assert!(
                (3.0..=8.0).contains(&count),
                "{span}: step {step}, {count} ticks"
            );
        }
    }

    #[test]
    fn ticks_are_the_multiples_of_the_step_inside_the_range() {
        assert_eq!(ticks(-2.0, 2.0, 1.0), vec![-2.0, -1.0, 0.0, 1.0, 2.0]);
        assert_eq!(ticks(-1.9, 0.3, 0.5), vec![-1.5, -1.0, -0.5, 0.0]);
        assert_eq!(tick_label(-0.5, 0.5), "-0.5");
        assert_eq!(tick_label(2.0, 1.0), "2");
        assert_eq!(tick_label(-0.0, 0.5), "0.0");
    }
}
