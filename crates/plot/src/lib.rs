//! PNG figures with no system dependencies: text is drawn with an embedded Noto Sans.

use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

/// What can go wrong drawing a figure.
#[derive(Debug, thiserror::Error)]
#[error("plot {}: {message}", path.display())]
pub struct PlotError {
    /// The figure file.
    pub path: PathBuf,
    /// What went wrong.
    pub message: String,
}

fn fail(path: &Path) -> impl Fn(&dyn std::fmt::Debug) -> PlotError + '_ {
    move |e| PlotError { path: path.to_path_buf(), message: format!("{e:?}") }
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Only fails on malformed font bytes, which the embedded font is not.
        let _ =
            plotters::style::register_font("sans-serif", FontStyle::Normal, ttf_noto_sans::REGULAR);
    });
}

const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// `(x_min, x_max, y_min, y_max)` of the points (infinite when there are none).
fn bounds<'a>(points: impl Iterator<Item = &'a (f64, f64)>) -> (f64, f64, f64, f64) {
    points.fold(
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY),
        |(x0, x1, y0, y1), (x, y)| (x0.min(*x), x1.max(*x), y0.min(*y), y1.max(*y)),
    )
}

fn padded(lo: f64, hi: f64) -> (f64, f64) {
    if hi > lo { (lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)) } else { (lo - 1.0, hi + 1.0) }
}

fn draw_legend<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()
}

/// Line chart of named series on a log-scaled y axis (losses span decades).
pub fn log_lines(
    path: &Path,
    title: &str,
    x_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<(), PlotError> {
    register_font();
    let err = fail(path);
    let points =
        series.iter().flat_map(|(_, s)| s.iter()).filter(|(_, y)| *y > 0.0 && y.is_finite());
    let (x0, x1, y0, y1) = bounds(points);
    if !x0.is_finite() {
        return Err(PlotError {
            path: path.to_path_buf(),
            message: "no positive values to plot".into(),
        });
    }
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (x0, x1) = padded(x0, x1);
    // At most 30 decades below the largest value: a diverged or degenerate run spanning
    // hundreds of decades would otherwise make an axis of thousands of ticks.
    let (y_low, y_high) = ((y0 * 0.8).max(y1 * 1e-30), (y1 * 1.25).min(f64::MAX));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, (y_low..y_high).log_scale())
        .map_err(|e| err(&e))?;
    // Log-axis ticks such as 0.1·3 print as 0.30000000000000004 by default.
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("value (log scale)")
        .y_label_formatter(&|v| format!("{v:.3e}"))
        .draw()
        .map_err(|e| err(&e))?;
    for (k, (name, s)) in series.iter().enumerate() {
        let color = PALETTE[k % PALETTE.len()];
        chart
            .draw_series(LineSeries::new(
                s.iter().copied().filter(|(_, y)| *y > 0.0 && y.is_finite()),
                color.stroke_width(2),
            ))
            .map_err(|e| err(&e))?
            .label(name.as_str())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    draw_legend(&mut chart).map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// Trajectories in the plane over the data points, with the terminal states marked.
pub fn trajectories_2d(
    path: &Path,
    title: &str,
    data: &[(f64, f64)],
    trajectories: &[Vec<(f64, f64)>],
    terminal: &[(f64, f64)],
) -> Result<(), PlotError> {
    register_font();
    let err = fail(path);
    let (x0, x1, y0, y1) = bounds(data.iter().chain(trajectories.iter().flatten()).chain(terminal));
    let ((x0, x1), (y0, y1)) = (padded(x0, x1), padded(y0, y1));
    let root = BitMapBackend::new(path, (800, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .set_label_area_size(LabelAreaPosition::Bottom, 40)
        .set_label_area_size(LabelAreaPosition::Left, 50)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    chart.configure_mesh().x_desc("z1").y_desc("z2").draw().map_err(|e| err(&e))?;
    let faint = RGBColor(120, 120, 200).mix(0.45);
    for traj in trajectories {
        chart.draw_series(LineSeries::new(traj.iter().copied(), faint)).map_err(|e| err(&e))?;
    }
    chart
        .draw_series(data.iter().map(|p| Circle::new(*p, 2, BLACK.filled())))
        .map_err(|e| err(&e))?
        .label("data")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, BLACK.filled()));
    chart
        .draw_series(terminal.iter().map(|p| Circle::new(*p, 3, PALETTE[1].filled())))
        .map_err(|e| err(&e))?
        .label("samples at the end")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, PALETTE[1].filled()));
    draw_legend(&mut chart).map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// Histogram of `log10(values)` (terminal errors span decades); zeros are counted at the floor.
pub fn log10_histogram(
    path: &Path,
    title: &str,
    x_label: &str,
    values: &[f64],
    bins: usize,
) -> Result<(), PlotError> {
    register_font();
    let err = fail(path);
    let logs: Vec<f64> = values.iter().map(|v| v.max(1e-300).log10().max(-18.0)).collect();
    let lo = logs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !lo.is_finite() || bins == 0 {
        return Err(PlotError { path: path.to_path_buf(), message: "no values to plot".into() });
    }
    let (lo, hi) = if hi > lo { (lo, hi) } else { (lo - 0.5, hi + 0.5) };
    let width = (hi - lo) / bins as f64;
    let mut counts = vec![0usize; bins];
    for v in &logs {
        counts[(((v - lo) / width) as usize).min(bins - 1)] += 1;
    }
    let top = *counts.iter().max().unwrap_or(&1) as f64;
    let root = BitMapBackend::new(path, (800, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(lo..hi, 0.0..top * 1.1)
        .map_err(|e| err(&e))?;
    chart.configure_mesh().x_desc(x_label).y_desc("count").draw().map_err(|e| err(&e))?;
    chart
        .draw_series(counts.iter().enumerate().map(|(k, c)| {
            let x = lo + k as f64 * width;
            Rectangle::new([(x, 0.0), (x + width, *c as f64)], PALETTE[0].mix(0.8).filled())
        }))
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))
}

/// One bar: its label, height and optional interval (drawn as a whisker).
pub struct Bar {
    /// Label under the bar.
    pub label: String,
    /// Height.
    pub value: f64,
    /// `(low, high)` whisker.
    pub interval: Option<(f64, f64)>,
}

/// Bars with interval whiskers on a `[0, top]` axis, one colour per bar.
pub fn bars(
    path: &Path,
    title: &str,
    y_label: &str,
    top: f64,
    bars: &[Bar],
) -> Result<(), PlotError> {
    register_font();
    let err = fail(path);
    if bars.is_empty() {
        return Err(PlotError { path: path.to_path_buf(), message: "no bars to plot".into() });
    }
    let root = BitMapBackend::new(path, (560, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let count = bars.len();
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..count as f64, 0.0..top)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(2 * count + 1)
        .y_desc(y_label)
        .x_label_formatter(&|x| {
            // Labels sit at the bar centres, i + 0.5.
            let i = (x - 0.5).round();
            if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 {
                bars.get(i as usize).map_or(String::new(), |b| b.label.clone())
            } else {
                String::new()
            }
        })
        .draw()
        .map_err(|e| err(&e))?;
    for (i, bar) in bars.iter().enumerate() {
        let (x, color) = (i as f64, PALETTE[i % PALETTE.len()]);
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x + 0.15, 0.0), (x + 0.85, bar.value)],
                color.mix(0.75).filled(),
            )))
            .map_err(|e| err(&e))?;
        if let Some((lo, hi)) = bar.interval {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(x + 0.5, lo), (x + 0.5, hi)],
                    BLACK.stroke_width(2),
                )))
                .map_err(|e| err(&e))?;
        }
    }
    root.present().map_err(|e| err(&e))
}

/// One point of a [`Curve`], with an optional `(low, high)` whisker.
pub struct CurvePoint {
    /// Abscissa.
    pub x: f64,
    /// Ordinate.
    pub y: f64,
    /// `(low, high)` whisker.
    pub interval: Option<(f64, f64)>,
}

/// A named line of points, with an optional x to mark by a dashed vertical line (the step a
/// selection rule picked).
pub struct Curve {
    /// Legend entry.
    pub name: String,
    /// Points in order of x.
    pub points: Vec<CurvePoint>,
    /// Where the dashed line goes.
    pub marked_x: Option<f64>,
}

/// One panel of [`panels`]: curves on a `[0, top]` y axis.
pub struct Panel {
    /// The y axis' name.
    pub y_label: String,
    /// The y axis' upper end.
    pub top: f64,
    /// Curves, coloured in order.
    pub curves: Vec<Curve>,
}

/// Panels side by side that share an x axis, each curve with its whiskers and marked x, one
/// colour per curve across panels.
pub fn panels(path: &Path, title: &str, x_label: &str, panels: &[Panel]) -> Result<(), PlotError> {
    register_font();
    let err = fail(path);
    let all = panels
        .iter()
        .flat_map(|p| &p.curves)
        .flat_map(|c| c.points.iter().map(|p| p.x).chain(c.marked_x));
    let (x0, x1) =
        all.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
    if !x0.is_finite() {
        return Err(PlotError { path: path.to_path_buf(), message: "no points to plot".into() });
    }
    let (x0, x1) = padded(x0, x1);
    let root =
        BitMapBackend::new(path, (520 * panels.len().max(1) as u32, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(|e| err(&e))?;
    for (area, panel) in root.split_evenly((1, panels.len().max(1))).iter().zip(panels) {
        let mut chart = ChartBuilder::on(area)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(x0..x1, 0.0..panel.top)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(panel.y_label.as_str())
            .draw()
            .map_err(|e| err(&e))?;
        for (k, curve) in panel.curves.iter().enumerate() {
            let color = PALETTE[k % PALETTE.len()];
            let line = curve.points.iter().map(|p| (p.x, p.y));
            chart
                .draw_series(LineSeries::new(line, color.stroke_width(2)).point_size(3))
                .map_err(|e| err(&e))?
                .label(curve.name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
            let whiskers =
                curve.points.iter().filter_map(|p| p.interval.map(|(lo, hi)| (p.x, lo, hi)));
            chart
                .draw_series(whiskers.map(|(x, lo, hi)| {
                    PathElement::new(vec![(x, lo), (x, hi)], color.mix(0.6).stroke_width(1))
                }))
                .map_err(|e| err(&e))?;
            if let Some(x) = curve.marked_x {
                let dashes = (0..20).map(|i| {
                    let (a, b) = (i as f64 / 20.0 * panel.top, (i as f64 + 0.5) / 20.0 * panel.top);
                    PathElement::new(vec![(x, a), (x, b)], color.stroke_width(1))
                });
                chart.draw_series(dashes).map_err(|e| err(&e))?;
            }
        }
        draw_legend(&mut chart).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn losses_spanning_hundreds_of_decades_and_infinities_still_draw() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("losses.png");
        let series = vec![(
            "diverged".to_string(),
            vec![(0.0, 1e-300), (1.0, 1e300), (2.0, f64::INFINITY), (3.0, f64::MAX), (4.0, 0.5)],
        )];
        log_lines(&path, "extreme", "step", &series).unwrap();
        assert!(std::fs::read(&path).unwrap().starts_with(b"\x89PNG"));
    }

    #[test]
    fn panels_draw_whiskers_and_marks_and_refuse_nothing_to_draw() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curve.png");
        let point =
            |x: f64, y: f64| CurvePoint { x, y, interval: Some((y / 2.0, y.min(0.5) * 2.0)) };
        let curve = |name: &str| Curve {
            name: name.into(),
            points: vec![point(5.0, 0.1), point(10.0, 0.4)],
            marked_x: Some(7.0),
        };
        let panel = |label: &str| Panel {
            y_label: label.into(),
            top: 1.0,
            curves: vec![curve("FM"), curve("MSFM")],
        };
        panels(&path, "success", "epoch", &[panel("success rate"), panel("reward")]).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"\x89PNG"));
        // Width 2 × 520 in the IHDR chunk.
        assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 1040);
        let empty = Panel { y_label: "nothing".into(), top: 1.0, curves: Vec::new() };
        assert!(
            panels(&path, "empty", "epoch", &[empty]).unwrap_err().message.contains("no points")
        );
    }
}
