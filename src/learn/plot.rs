//! The training loss curve as a PNG (plotters, bitmap backend).
//!
//! Takes the per-step batch losses; hands on a log-scale plot of them and of their
//! 50-step running mean. Text needs a TrueType font, which plotters' `ab_glyph` backend
//! does not look up itself: the first of [`FONT_PATHS`] that exists is registered; with
//! none, the curve is drawn without labels.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use super::LearnError;

/// Where a sans-serif TrueType font is looked for (Debian/Ubuntu, Fedora, macOS).
const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Window of the running mean, steps.
const RUNNING_MEAN_STEPS: usize = 50;

/// Registers a font once; true when one is available.
fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        FONT_PATHS.iter().any(|p| {
            std::fs::read(p).ok().is_some_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    })
}

/// Draws `losses` (one per step) to `path`.
pub(crate) fn loss_curve(path: &Path, losses: &[f64]) -> Result<(), LearnError> {
    let fail = |e: String| LearnError::Io {
        path: path.display().to_string(),
        source: std::io::Error::other(e),
    };
    let positive: Vec<(f64, f64)> = losses
        .iter()
        .enumerate()
        .filter(|(_, l)| l.is_finite() && **l > 0.0)
        .map(|(i, &l)| ((i + 1) as f64, l))
        .collect();
    if positive.is_empty() {
        return Err(fail("no positive finite loss to plot".into()));
    }
    let running: Vec<(f64, f64)> = (0..positive.len())
        .map(|i| {
            let lo = i.saturating_sub(RUNNING_MEAN_STEPS - 1);
            let w = &positive[lo..=i];
            (
                positive[i].0,
                w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64,
            )
        })
        .collect();
    let (lo, hi) = positive.iter().fold((f64::INFINITY, 0.0f64), |(a, b), p| {
        (a.min(p.1), b.max(p.1))
    });
    let root = BitMapBackend::new(path, (800, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
    let labels = font_ready();
    let mut builder = ChartBuilder::on(&root);
    builder.margin(15);
    if labels {
        builder
            .caption("training loss (squared relative L2)", ("sans-serif", 20))
            .x_label_area_size(35)
            .y_label_area_size(60);
    }
    let steps = positive.last().map_or(1.0, |p| p.0);
    let mut chart = builder
        .build_cartesian_2d(1.0..steps.max(2.0), (lo * 0.8..hi * 1.25).log_scale())
        .map_err(|e| fail(e.to_string()))?;
    if labels {
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc("loss")
            .draw()
            .map_err(|e| fail(e.to_string()))?;
    }
    chart
        .draw_series(LineSeries::new(positive, RGBColor(170, 190, 230)))
        .map_err(|e| fail(e.to_string()))?;
    chart
        .draw_series(LineSeries::new(running, BLUE.stroke_width(2)))
        .map_err(|e| fail(e.to_string()))?;
    root.present().map_err(|e| fail(e.to_string()))
}
