//! Every picture the program draws, in one place: mazes and graphs (with arrows, and values
//! for a trained planner), learning curves, and the ASCII maze. Pictures are written to a
//! temporary file and renamed, and their text is set in a font compiled into the program.

use std::path::Path;

use e2plan_worlds::atomic::{replace, temporary_path};
use e2plan_worlds::metric::step;
use e2plan_worlds::{ActionField, GridAction, Sample};
use plotters::prelude::*;

use crate::{CliError, CliResult};

/// The maze as text: `█` walls, `G` goal, the expert's arrows, `·` unreachable free cells.
pub fn ascii_maze(sample: &Sample, m: usize) -> String {
    let g = sample.graph();
    let mut s = String::new();
    for r in 0..m {
        for c in 0..m {
            let i = r * m + c;
            let ch = if g.is_obstacle(i) {
                '█'
            } else if i == g.goal() {
                'G'
            } else {
                sample.grid_action(i).map_or('·', GridAction::arrow)
            };
            s.push(ch);
        }
        s.push('\n');
    }
    s
}

const WALL: RGBColor = RGBColor(60, 60, 60);
const FREE: RGBColor = RGBColor(250, 250, 250);
const GOAL: RGBColor = RGBColor(220, 40, 40);
const ARROW: RGBColor = RGBColor(20, 110, 60);
const EDGE: RGBColor = RGBColor(200, 200, 210);
const NODE: RGBColor = RGBColor(70, 110, 190);

fn arrow(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    from: (f64, f64),
    to: (f64, f64),
    width: u32,
) -> Result<(), String> {
    let style = ShapeStyle::from(&ARROW).stroke_width(width);
    let (dx, dy) = (to.0 - from.0, to.1 - from.1);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 1e-9 {
        return Ok(());
    }
    let head = (len * 0.35).min(10.0);
    let (ux, uy) = (dx / len, dy / len);
    let p = |x: f64, y: f64| (x.round() as i32, y.round() as i32);
    let wing = |sign: f64| {
        let (c, s) = (
            (150f64).to_radians().cos(),
            sign * (150f64).to_radians().sin(),
        );
        p(
            to.0 + head * (ux * c - uy * s),
            to.1 + head * (ux * s + uy * c),
        )
    };
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    area.draw(&PathElement::new(
        vec![p(from.0, from.1), p(to.0, to.1)],
        style,
    ))
    .map_err(e)?;
    area.draw(&PathElement::new(
        vec![wing(1.0), p(to.0, to.1), wing(-1.0)],
        style,
    ))
    .map_err(e)?;
    Ok(())
}

/// An `m × m` maze: walls, the goal, and the expert's moves as arrows.
pub fn draw_maze(sample: &Sample, m: usize, path: &Path) -> Result<(), String> {
    let cell = (640 / m).clamp(8, 48) as i32;
    let side = cell as u32 * m as u32;
    let area = BitMapBackend::new(path, (side, side)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    area.fill(&WHITE).map_err(e)?;
    let g = sample.graph();
    for r in 0..m {
        for c in 0..m {
            let i = r * m + c;
            let color = if g.is_obstacle(i) {
                WALL
            } else if i == g.goal() {
                GOAL
            } else {
                FREE
            };
            let (x, y) = (c as i32 * cell, r as i32 * cell);
            area.draw(&Rectangle::new(
                [(x, y), (x + cell, y + cell)],
                color.filled(),
            ))
            .map_err(e)?;
            if let Some(a) = sample.grid_action(i) {
                let (dr, dc) = a.delta();
                let centre = (x as f64 + cell as f64 / 2.0, y as f64 + cell as f64 / 2.0);
                let reach = cell as f64 * 0.38;
                let from = (centre.0 - dc as f64 * reach, centre.1 - dr as f64 * reach);
                let to = (centre.0 + dc as f64 * reach, centre.1 + dr as f64 * reach);
                arrow(&area, from, to, 1)?;
            }
        }
    }
    area.present().map_err(e)
}

/// Draws what a planner does on a graph, written atomically to `out`: from every free node
/// other than the goal, an arrow to the neighbour the rollout moves to under `actions` (the
/// metric's rule, `e2plan_worlds::metric::step`), and the nodes coloured by the planner's
/// value (dark blue = lowest, yellow = highest, over the free nodes other than the goal).
pub fn draw_plan_to(
    sample: &Sample,
    actions: &ActionField,
    values: &[f32],
    out: &Path,
) -> CliResult {
    let g = sample.graph();
    let arrows: Vec<Option<[f32; 2]>> = (0..g.num_nodes())
        .map(|i| {
            if g.is_obstacle(i) || i == g.goal() {
                return None;
            }
            let next = step(g, i, actions.vector(i));
            let (p, q) = (g.positions()[i], g.positions()[next]);
            (next != i).then(|| [q[0] - p[0], q[1] - p[1]])
        })
        .collect();
    write_picture(out, |tmp| draw_graph(sample, &arrows, Some(values), tmp))
}

/// Draws a picture into a temporary file beside `out` and renames it over `out`; on failure
/// the temporary file is removed and an existing `out` is left as it was.
///
/// # Errors
/// One line naming `out` when it does not end in `.png` or drawing fails.
pub fn write_picture(out: &Path, draw: impl FnOnce(&Path) -> Result<(), String>) -> CliResult {
    if out.extension().and_then(|e| e.to_str()) != Some("png") {
        return Err(CliError(format!(
            "{}: expected a .png output path",
            out.display()
        )));
    }
    register_font();
    let tmp = temporary_path(out);
    if let Err(e) = draw(&tmp).and_then(|_| replace(&tmp, out).map_err(|e| e.to_string())) {
        let _ = std::fs::remove_file(&tmp);
        return Err(CliError(format!(
            "{}: could not draw the picture: {e}",
            out.display()
        )));
    }
    Ok(())
}

/// The font of every picture's text, registered as "sans-serif": DejaVu Sans (Bitstream Vera
/// licence, `assets/DejaVuSans-LICENSE.txt`), compiled into the program so that drawing needs
/// no system font.
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let ttf: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        // Compiled in, so it parsing is an invariant (the unit test below), not input.
        if plotters::style::register_font("sans-serif", FontStyle::Normal, ttf).is_err() {
            panic!("the embedded DejaVu Sans is not a TrueType font");
        }
    });
}

/// The colour of node `i`'s value, on a scale spanning the free nodes other than the goal
/// (the goal's and the obstacles' values would stretch it: a planner learns no value for them).
fn value_color(sample: &Sample, values: &[f32], i: usize) -> RGBColor {
    let g = sample.graph();
    let scaled = (0..g.num_nodes())
        .filter(|&j| !g.is_obstacle(j) && j != g.goal())
        .map(|j| values[j])
        .filter(|v| v.is_finite());
    let (lo, hi) = scaled.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    let t = if hi > lo {
        ((values[i] - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        0.5
    };
    let lerp = |a: f32, b: f32| (a + t * (b - a)) as u8;
    RGBColor(lerp(40.0, 250.0), lerp(30.0, 220.0), lerp(120.0, 40.0))
}

/// A graph: its edges, the given arrows (one optional displacement per node, drawn at 0.8 of
/// its length), the goal (red), obstacles (black), and free nodes coloured by `values` when
/// given.
pub fn draw_graph(
    sample: &Sample,
    arrows: &[Option<[f32; 2]>],
    values: Option<&[f32]>,
    path: &Path,
) -> Result<(), String> {
    let g = sample.graph();
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in g.positions() {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-6) as f64;
    let (side, margin) = (800u32, 30.0);
    let scale = (side as f64 - 2.0 * margin) / span;
    // Column (second coordinate) to the right, row (first) downwards, as for mazes.
    let px = |p: [f32; 2]| {
        (
            margin + (p[1] - lo[1]) as f64 * scale,
            margin + (p[0] - lo[0]) as f64 * scale,
        )
    };
    let area = BitMapBackend::new(path, (side, side)).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    area.fill(&WHITE).map_err(e)?;
    let ip = |q: (f64, f64)| (q.0.round() as i32, q.1.round() as i32);
    for edge in g.edges() {
        let (a, b) = (edge[0] as usize, edge[1] as usize);
        if a < b {
            let pa = ip(px(g.positions()[a]));
            let pb = ip(px(g.positions()[b]));
            area.draw(&PathElement::new(vec![pa, pb], EDGE.stroke_width(1)))
                .map_err(e)?;
        }
    }
    for (i, arrow_at) in arrows.iter().enumerate() {
        if let Some(d) = *arrow_at {
            let p = g.positions()[i];
            let q = [p[0] + 0.8 * d[0], p[1] + 0.8 * d[1]];
            arrow(&area, px(p), px(q), 2)?;
        }
    }
    for (i, &p) in g.positions().iter().enumerate() {
        let (color, r) = if i == g.goal() {
            (GOAL, 8)
        } else if g.is_obstacle(i) {
            (BLACK, 6)
        } else {
            (
                values.map_or(NODE, |v| value_color(sample, v, i)),
                if values.is_some() { 5 } else { 4 },
            )
        };
        area.draw(&Circle::new(ip(px(p)), r, color.filled()))
            .map_err(e)?;
    }
    area.present().map_err(e)
}

/// Learning curves, one point per epoch: the training loss (top) and the validation success
/// from a random start, in % (bottom), with the best epoch — the kept checkpoint: the first
/// epoch of highest validation success, as `Run::train` chooses it — marked.
pub fn draw_curves(history: &[(f32, f64)], title: &str, path: &Path) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    let area = BitMapBackend::new(path, (720, 600)).into_drawing_area();
    area.fill(&WHITE).map_err(e)?;
    let area = area.titled(title, ("sans-serif", 18)).map_err(e)?;
    let (top, bottom) = area.split_vertically(275);
    let epoch = |i: usize| (i + 1) as f64;
    let x_end = (history.len() as f64).max(2.0);
    let max_loss = history
        .iter()
        .map(|p| f64::from(p.0))
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max)
        .max(1e-6);
    let best = history
        .iter()
        .enumerate()
        .fold(None::<(usize, f64)>, |b, (i, p)| match b {
            Some((_, s)) if s >= p.1 => b,
            _ => Some((i, p.1)),
        });
    let panels = [
        (
            &top,
            "training loss",
            max_loss * 1.05,
            RGBColor(200, 60, 40),
        ),
        (
            &bottom,
            "validation success, random start (%)",
            100.0,
            RGBColor(40, 110, 200),
        ),
    ];
    for (panel, (on, y_desc, y_end, colour)) in panels.into_iter().enumerate() {
        let mut chart = ChartBuilder::on(on)
            .margin(12)
            .x_label_area_size(38)
            .y_label_area_size(60)
            .build_cartesian_2d(1.0..x_end, 0.0..y_end)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("epoch")
            .y_desc(y_desc)
            .x_labels(history.len().clamp(2, 12))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .light_line_style(WHITE)
            .draw()
            .map_err(e)?;
        let y = |p: &(f32, f64)| {
            if panel == 0 {
                f64::from(p.0)
            } else {
                100.0 * p.1
            }
        };
        let points = history.iter().enumerate().map(|(i, p)| (epoch(i), y(p)));
        chart
            .draw_series(LineSeries::new(points, colour.stroke_width(2)).point_size(3))
            .map_err(e)?;
        if let (1, Some((i, s))) = (panel, best) {
            let at = (epoch(i), 100.0 * s);
            chart
                .draw_series([Circle::new(at, 7, BLACK.stroke_width(2))])
                .map_err(e)?;
            let label = format!("best: epoch {}, {:.2} %", i + 1, 100.0 * s);
            let anchor = (1.0 + 0.02 * (x_end - 1.0), 92.0);
            chart
                .draw_series([Text::new(label, anchor, ("sans-serif", 14))])
                .map_err(e)?;
        }
    }
    area.present().map_err(e)
}

/// What [`draw_views`] shows: a node's camera views beside its maze or graph.
pub struct ViewsPicture<'a> {
    /// The graph (a grid layout's grid graph, or a graph layout's graph).
    pub sample: &'a Sample,
    /// The maze side and its walls (row-major).
    pub maze: (usize, &'a [bool]),
    /// The node whose views are shown.
    pub node: usize,
    /// Its views, `K × H × W × 3` u8, HWC.
    pub views: &'a [u8],
    /// The cameras' names (`N, W, S, E`).
    pub order: &'a [String],
    /// `(H, W)` of a view.
    pub image: (usize, usize),
}

/// The maze (walls grey, the graph's edges and nodes over it when it is not a grid), the
/// chosen node ringed in red, and its views to the right, each under its camera's name.
pub fn draw_views(p: &ViewsPicture, path: &Path) -> Result<(), String> {
    let (m, walls) = p.maze;
    let cell = (640 / m).clamp(8, 48) as i32;
    let side = cell * m as i32;
    let scale = 6i32;
    let (h, w) = (p.image.0 as i32, p.image.1 as i32);
    let cols = 2;
    let rows = p.order.len().div_ceil(cols) as i32;
    let panel_w = cols as i32 * (w * scale + 20) + 20;
    let panel_h = rows * (h * scale + 40) + 20;
    let area = BitMapBackend::new(path, ((side + panel_w) as u32, side.max(panel_h) as u32))
        .into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    area.fill(&WHITE).map_err(e)?;
    for r in 0..m {
        for c in 0..m {
            let color = if walls[r * m + c] { WALL } else { FREE };
            let (x, y) = (c as i32 * cell, r as i32 * cell);
            area.draw(&Rectangle::new(
                [(x, y), (x + cell, y + cell)],
                color.filled(),
            ))
            .map_err(e)?;
        }
    }
    let g = p.sample.graph();
    let grid = g.num_nodes() == m * m && g.positions()[1] == [0.0, 1.0];
    // Grid nodes stand at cell centres; graph nodes where they are.
    let at = |q: [f32; 2]| {
        let off = if grid { 0.5 } else { 0.0 };
        (
            ((q[1] as f64 + off) * cell as f64).round() as i32,
            ((q[0] as f64 + off) * cell as f64).round() as i32,
        )
    };
    if !grid {
        for edge in g.edges() {
            let (a, b) = (edge[0] as usize, edge[1] as usize);
            if a < b {
                area.draw(&PathElement::new(
                    vec![at(g.positions()[a]), at(g.positions()[b])],
                    EDGE.stroke_width(1),
                ))
                .map_err(e)?;
            }
        }
        for (i, &q) in g.positions().iter().enumerate() {
            let color = if g.is_obstacle(i) { BLACK } else { NODE };
            area.draw(&Circle::new(at(q), 3, color.filled()))
                .map_err(e)?;
        }
    }
    let goal = at(g.positions()[g.goal()]);
    area.draw(&Circle::new(goal, 6, GOAL.filled())).map_err(e)?;
    area.draw(&Circle::new(
        at(g.positions()[p.node]),
        9,
        GOAL.stroke_width(3),
    ))
    .map_err(e)?;
    let font = ("sans-serif", 18).into_font().color(&BLACK);
    let view_bytes = (h * w * 3) as usize;
    for (k, name) in p.order.iter().enumerate() {
        let (gx, gy) = ((k % cols) as i32, (k / cols) as i32);
        let x0 = side + 20 + gx * (w * scale + 20);
        let y0 = 30 + gy * (h * scale + 40);
        area.draw(&Text::new(
            format!("{name} (view {k})"),
            (x0, y0 - 24),
            font.clone(),
        ))
        .map_err(e)?;
        let view = &p.views[k * view_bytes..(k + 1) * view_bytes];
        for y in 0..h {
            for x in 0..w {
                let o = ((y * w + x) * 3) as usize;
                let color = RGBColor(view[o], view[o + 1], view[o + 2]);
                let (px, py) = (x0 + x * scale, y0 + y * scale);
                area.draw(&Rectangle::new(
                    [(px, py), (px + scale, py + scale)],
                    color.filled(),
                ))
                .map_err(e)?;
            }
        }
    }
    area.present().map_err(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The curves carry text (title, axis labels, the best-epoch note), so drawing them fails
    /// with FontUnavailable unless the embedded font registers; one epoch and several draw.
    #[test]
    fn learning_curves_draw_with_the_embedded_font() {
        let dir = tempfile::tempdir().unwrap();
        let history = [(2.1f32, 0.05f64), (1.4, 0.30), (0.9, 0.30), (f32::NAN, 0.2)];
        for n in [1, history.len()] {
            let path = dir.path().join(format!("curves-{n}.png"));
            write_picture(&path, |tmp| {
                draw_curves(&history[..n], "mp-vin r2, cpu preset, seed 0: test", tmp)
            })
            .unwrap_or_else(|e| panic!("{}", e.0));
            let png = std::fs::read(&path).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
    }
}
