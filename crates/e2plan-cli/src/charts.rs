//! The pictures of `e2plan repro`: learning curves over methods (mean line, one standard
//! deviation band), and summaries over an experiment's columns (grouped bars or lines with
//! error bars).

use std::path::Path;

use e2plan_repro::results::{Curve, MethodSummary};
use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// One colour per method, in the experiment's order (repeating after eight).
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

/// Every method's test success per column.
pub type Summary = [MethodSummary];

/// Learning curves of several methods against optimizer steps: training loss (top, on a
/// log scale: the planners' losses differ by orders of magnitude) and validation success in %
/// (bottom), the mean over seeds as a line and ± one standard deviation as a band.
pub fn draw_method_curves(curves: &[Curve], title: &str, path: &Path) -> Result<(), String> {
    let area = BitMapBackend::new(path, (900, 760)).into_drawing_area();
    area.fill(&WHITE).map_err(err)?;
    let area = area.titled(title, ("sans-serif", 18)).map_err(err)?;
    let (top, bottom) = area.split_vertically(350);
    let x_end = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.steps as f64))
        .fold(1.0, f64::max);
    let losses = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.loss.0))
        .filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = losses.fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = if lo.is_finite() {
        (lo / 1.5, hi * 1.5)
    } else {
        (0.1, 10.0)
    };
    let mut loss = ChartBuilder::on(&top)
        .margin(12)
        .x_label_area_size(38)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_end, (lo..hi).log_scale())
        .map_err(err)?;
    panel(
        &mut loss,
        curves,
        (lo, hi),
        "training loss (log scale)",
        |p| p.loss,
        false,
    )?;
    let mut success = ChartBuilder::on(&bottom)
        .margin(12)
        .x_label_area_size(38)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_end, 0.0..100.0)
        .map_err(err)?;
    panel(
        &mut success,
        curves,
        (0.0, 100.0),
        "validation success, random start (%)",
        |p| p.val,
        true,
    )?;
    area.present().map_err(err)
}

fn panel<'a, Y: Ranged<ValueType = f64> + ValueFormatter<f64>>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<RangedCoordf64, Y>>,
    curves: &[Curve],
    (y_lo, y_end): (f64, f64),
    y_desc: &str,
    value: fn(&e2plan_repro::results::CurvePoint) -> (f64, f64),
    legend: bool,
) -> Result<(), String> {
    chart
        .configure_mesh()
        .x_desc("optimizer steps")
        .y_desc(y_desc)
        .label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 14))
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    for (i, c) in curves.iter().enumerate() {
        if c.points.is_empty() {
            continue;
        }
        let col = colour(i);
        let upper = c.points.iter().map(|p| {
            let (m, s) = value(p);
            (p.steps as f64, (m + s).min(y_end))
        });
        let lower = c.points.iter().rev().map(|p| {
            let (m, s) = value(p);
            (p.steps as f64, (m - s).max(y_lo))
        });
        let band: Vec<(f64, f64)> = upper.chain(lower).collect();
        chart
            .draw_series([Polygon::new(band, col.mix(0.18).filled())])
            .map_err(err)?;
        let line = c
            .points
            .iter()
            .map(|p| (p.steps as f64, value(p).0.clamp(y_lo, y_end)));
        chart
            .draw_series(LineSeries::new(line, col.stroke_width(2)).point_size(2))
            .map_err(err)?
            .label(c.method.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(3)));
    }
    if legend {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// Grouped bars: one group per column, one bar per method (its mean test success), with a
/// ± one standard deviation whisker.
pub fn draw_bars(summary: &Summary, x_label: &str, title: &str, path: &Path) -> Result<(), String> {
    let columns: Vec<String> = column_names(summary);
    let area = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    area.fill(&WHITE).map_err(err)?;
    let area = area.titled(title, ("sans-serif", 18)).map_err(err)?;
    let n = columns.len().max(1) as f64;
    let mut chart = ChartBuilder::on(&area)
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..n, 0.0..100.0)
        .map_err(err)?;
    let names = columns.clone();
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("test success (%)")
        .x_labels(columns.len() * 2 + 1)
        .x_label_formatter(&|x| {
            let i = (x - 0.5).round();
            if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 14))
        .light_line_style(WHITE)
        .disable_x_mesh()
        .draw()
        .map_err(err)?;
    let methods = summary.len().max(1) as f64;
    let width = 0.8 / methods;
    for (mi, s) in summary.iter().enumerate() {
        let col = colour(mi);
        let bars: Vec<_> = s
            .points
            .iter()
            .filter_map(|p| {
                let ci = columns.iter().position(|c| *c == p.column)? as f64;
                let x0 = ci + 0.1 + mi as f64 * width;
                Some((x0, p.mean, p.std))
            })
            .collect();
        chart
            .draw_series(bars.iter().map(|&(x0, mean, _)| {
                Rectangle::new([(x0, 0.0), (x0 + width * 0.9, mean)], col.filled())
            }))
            .map_err(err)?
            .label(s.method.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], col.filled()));
        chart
            .draw_series(bars.iter().map(|&(x0, mean, std)| {
                let xc = x0 + width * 0.45;
                PathElement::new(
                    vec![(xc, (mean - std).max(0.0)), (xc, (mean + std).min(100.0))],
                    BLACK.stroke_width(1),
                )
            }))
            .map_err(err)?;
    }
    legend(&mut chart)?;
    area.present().map_err(err)
}

/// Lines over the columns' positions: each method's mean test success with ± one standard
/// deviation whiskers.
pub fn draw_lines(
    summary: &Summary,
    x_label: &str,
    title: &str,
    path: &Path,
) -> Result<(), String> {
    let xs: Vec<f64> = summary
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.x))
        .collect();
    let lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let pad = ((hi - lo) * 0.05).max(1.0);
    let area = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    area.fill(&WHITE).map_err(err)?;
    let area = area.titled(title, ("sans-serif", 18)).map_err(err)?;
    let mut chart = ChartBuilder::on(&area)
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d((lo - pad)..(hi + pad), 0.0..100.0)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("test success (%)")
        .label_style(("sans-serif", 13))
        .axis_desc_style(("sans-serif", 14))
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    for (mi, s) in summary.iter().enumerate() {
        let col = colour(mi);
        chart
            .draw_series(
                LineSeries::new(s.points.iter().map(|p| (p.x, p.mean)), col.stroke_width(2))
                    .point_size(4),
            )
            .map_err(err)?
            .label(s.method.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(3)));
        chart
            .draw_series(s.points.iter().map(|p| {
                PathElement::new(
                    vec![
                        (p.x, (p.mean - p.std).max(0.0)),
                        (p.x, (p.mean + p.std).min(100.0)),
                    ],
                    col.stroke_width(1),
                )
            }))
            .map_err(err)?;
    }
    legend(&mut chart)?;
    area.present().map_err(err)
}

/// A chart of the pictures here: f64 on both axes.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn legend<'a>(chart: &mut Chart<'a, 'a>) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK.mix(0.3))
        .label_font(("sans-serif", 13))
        .draw()
        .map_err(err)
}

fn column_names(summary: &Summary) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for s in summary {
        for p in &s.points {
            if !names.contains(&p.column) {
                names.push(p.column.clone());
            }
        }
    }
    names
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plot::write_picture;
    use e2plan_repro::results::{ColumnPoint, CurvePoint};

    #[test]
    fn the_repro_pictures_draw() {
        let dir = tempfile::tempdir().unwrap();
        let point = |steps, v| CurvePoint {
            steps,
            val: (v, 3.0),
            loss: (1.0 - v / 200.0, 0.05),
        };
        let curves = vec![
            Curve {
                method: "MP-VIN R²".into(),
                points: vec![point(16, 20.0), point(32, 40.0)],
            },
            Curve {
                method: "VIN".into(),
                points: vec![point(16, 10.0)],
            },
        ];
        let at = |x: f64, mean, std| ColumnPoint {
            column: x.to_string(),
            x,
            mean,
            std,
        };
        let summary = vec![
            MethodSummary {
                method: "MP-VIN R²".to_owned(),
                points: vec![at(100.0, 40.0, 5.0), at(256.0, 60.0, 2.0)],
            },
            MethodSummary {
                method: "GCN-VIN".to_owned(),
                points: vec![at(100.0, 5.0, 1.0)],
            },
        ];
        type Draw<'a> = Box<dyn Fn(&Path) -> Result<(), String> + 'a>;
        let draws: [(&str, Draw); 3] = [
            (
                "curves.png",
                Box::new(|p| draw_method_curves(&curves, "t", p)),
            ),
            (
                "bars.png",
                Box::new(|p| draw_bars(&summary, "graphs", "t", p)),
            ),
            (
                "lines.png",
                Box::new(|p| draw_lines(&summary, "nodes", "t", p)),
            ),
        ];
        for (name, draw) in draws {
            let path = dir.path().join(name);
            write_picture(&path, |tmp| draw(tmp)).unwrap_or_else(|e| panic!("{name}: {}", e.0));
            assert_eq!(&std::fs::read(&path).unwrap()[1..4], b"PNG");
        }
    }
}
