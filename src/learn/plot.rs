//! Learning plots as PNGs (plotters, bitmap backend): the training loss curve and error panels.
//!
//! Takes the per-step batch losses; hands on a log-scale plot of them and of their
//! 50-step running mean, and panels of error curves. Text needs a TrueType font
//! ([`crate::plot::font_available`]); with none, the plots are drawn without labels.

use std::path::Path;

use plotters::prelude::*;

use super::LearnError;

/// Window of the running mean, steps.
const RUNNING_MEAN_STEPS: usize = 50;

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
    let labels = crate::plot::font_available();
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

/// One panel of [`error_panels`]: a title, the x axis' label, and named lines.
pub(crate) struct Panel {
    /// Panel title.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// `(name, points)` per line; non-finite or non-positive y values are left out.
    pub lines: Vec<(String, Vec<(f64, f64)>)>,
}

/// Panels side by side, each with lines of an error on a log `y` axis (`y_label`), and
/// a legend naming the lines.
pub(crate) fn error_panels(path: &Path, y_label: &str, panels: &[Panel]) -> Result<(), LearnError> {
    let fail = |e: String| LearnError::Io {
        path: path.display().to_string(),
        source: std::io::Error::other(e),
    };
    let positive = |line: &[(f64, f64)]| -> Vec<(f64, f64)> {
        line.iter()
            .copied()
            .filter(|p| p.0.is_finite() && p.1.is_finite() && p.1 > 0.0)
            .collect()
    };
    let ys = panels
        .iter()
        .flat_map(|p| p.lines.iter().flat_map(|l| positive(&l.1)))
        .map(|p| p.1);
    let (lo, hi) = ys.fold((f64::INFINITY, 0.0f64), |(a, b), y| (a.min(y), b.max(y)));
    if !lo.is_finite() {
        return Err(fail("no positive finite value to plot".into()));
    }
    let root =
        BitMapBackend::new(path, (560 * panels.len().max(1) as u32, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
    let labels = crate::plot::font_available();
    for (area, panel) in root
        .split_evenly((1, panels.len().max(1)))
        .iter()
        .zip(panels)
    {
        let xs = panel.lines.iter().flat_map(|l| l.1.iter().map(|p| p.0));
        let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
        let x1 = if x1 > x0 { x1 } else { x0 + 1.0 };
        let mut builder = ChartBuilder::on(area);
        builder.margin(15);
        if labels {
            builder
                .caption(&panel.title, ("sans-serif", 20))
                .x_label_area_size(35)
                .y_label_area_size(60);
        }
        let mut chart = builder
            .build_cartesian_2d(x0..x1, (lo * 0.8..hi * 1.25).log_scale())
            .map_err(|e| fail(e.to_string()))?;
        if labels {
            chart
                .configure_mesh()
                .x_desc(panel.x_label.as_str())
                .y_desc(y_label)
                .draw()
                .map_err(|e| fail(e.to_string()))?;
        }
        for (i, (name, line)) in panel.lines.iter().enumerate() {
            let colour = crate::plot::PALETTE[i % crate::plot::PALETTE.len()];
            let series = chart
                .draw_series(LineSeries::new(positive(line), colour.stroke_width(2)))
                .map_err(|e| fail(e.to_string()))?;
            if labels {
                series.label(name.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                });
            }
        }
        if labels {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| fail(e.to_string()))?;
        }
    }
    root.present().map_err(|e| fail(e.to_string()))
}
