//! `e2plan render`: a picture of one maze or graph (plotters), or an ASCII maze.

use std::path::{Path, PathBuf};

use clap::Args;
use e2plan_worlds::npz::temporary_path;
use e2plan_worlds::{GridAction, Sample, WorldKind};
use plotters::prelude::*;

use crate::inspect::pick;
use crate::{CliError, CliResult, Pick};

/// `e2plan render`.
#[derive(Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub pick: Pick,
    /// Output PNG (written atomically).
    #[arg(long, required_unless_present = "ascii")]
    pub out: Option<PathBuf>,
    /// Print the maze in the terminal instead (arrows, █ walls, G goal).
    #[arg(long)]
    pub ascii: bool,
}

/// `e2plan render`.
pub fn run(args: &RenderArgs) -> CliResult {
    let picked = pick(&args.pick)?;
    let sample = picked.sample();
    let world = picked.world;
    if args.ascii {
        let m = picked.grid_size.filter(|_| world == WorldKind::GridWorld).ok_or_else(|| {
            CliError(format!(
                "{}: --ascii expected a grid-world dataset, found a {} dataset (use --out picture.png)",
                args.pick.file.display(),
                world.name()
            ))
        })?;
        say_raw!("{}", ascii_maze(sample, m));
        return Ok(());
    }
    let out = args
        .out
        .as_ref()
        .expect("clap requires --out without --ascii");
    crate::generate::check_out(out)?;
    if out.extension().and_then(|e| e.to_str()) != Some("png") {
        return Err(CliError(format!(
            "{}: expected a .png output path",
            out.display()
        )));
    }
    let labels: Vec<Option<[f32; 2]>> = (0..sample.graph().num_nodes())
        .map(|i| sample.label(i))
        .collect();
    write_picture(out, |tmp| match (world, picked.grid_size) {
        (WorldKind::GridWorld, Some(m)) => draw_maze(sample, m, tmp),
        _ => draw_graph(sample, &labels, None, tmp),
    })?;
    say!("wrote {}", out.display());
    Ok(())
}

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

fn draw_maze(sample: &Sample, m: usize, path: &Path) -> Result<(), String> {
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

/// Draws a graph with the given arrows (one per node) and, when given, nodes coloured by
/// value (dark blue = lowest, yellow = highest), written atomically to `out`.
pub fn draw_graph_to(
    sample: &Sample,
    arrows: &[Option<[f32; 2]>],
    values: Option<&[f32]>,
    out: &Path,
) -> CliResult {
    write_picture(out, |tmp| draw_graph(sample, arrows, values, tmp))
}

/// Draws a picture into a temporary file beside `out` and renames it over `out`; on failure
/// the temporary file is removed and an existing `out` is left as it was.
pub fn write_picture(out: &Path, draw: impl FnOnce(&Path) -> Result<(), String>) -> CliResult {
    register_font();
    let tmp = temporary_path(out);
    if let Err(e) = draw(&tmp).and_then(|_| std::fs::rename(&tmp, out).map_err(|e| e.to_string())) {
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

fn value_color(values: &[f32], i: usize) -> RGBColor {
    let finite = values.iter().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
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

fn draw_graph(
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
                values.map_or(NODE, |v| value_color(v, i)),
                if values.is_some() { 5 } else { 4 },
            )
        };
        area.draw(&Circle::new(ip(px(p)), r, color.filled()))
            .map_err(e)?;
    }
    area.present().map_err(e)
}
