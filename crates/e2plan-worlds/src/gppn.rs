//! Importer for the legacy GPPN maze files (`docs/file-formats.md`).
//!
//! Two layouts, detected by array count, all arrays float64 in the originals:
//!
//! * 9 arrays `arr_0..arr_8`: for train, valid, test in turn — maze `(n, m, m)` with
//!   1 = free, goal map `(n, 1, m, m)` with a single 1, optimal policy one-hot `(n, 4, 1, m, m)`.
//! * 12 arrays `arr_0..arr_11`: the same plus optimal values `(n, m, m)` per split.
//!
//! The policy's action order is `news` (N, E, W, S) or `4abs-cc` (N, W, S, E); with
//! [`GppnActionOrder::Auto`] the importer picks the order under which at least 99 % of the
//! labels are shortest-path moves, far ahead of the other order (published files hold a few
//! non-optimal labels). Walls become obstacles (polarity flipped); labels on walls and the goal
//! are dropped; values are recomputed by e2plan's expert (−distance, walls −m²), the file's own
//! values are checked for shape only.

use std::path::Path;

use crate::dataset::{Dataset, Generator, Metadata, WorldKind};
use crate::error::{Error, Result};
use crate::expert::{ObstacleRule, solve};
use crate::grid::{GridAction, Maze};
use crate::npz::NpzReader;
use crate::sample::Sample;
use crate::seed::{Purpose, stream};

/// The least fraction of labels that must be shortest-path moves under an action order for
/// the order to be detected.
pub const MIN_EXPLAINED: f64 = 0.99;

/// How far ahead (in fraction of labels) a detected order must be of the other.
pub const MIN_MARGIN: f64 = 0.2;

/// The action order of a GPPN file's policy arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GppnActionOrder {
    /// Detect from the labels.
    Auto,
    /// North, East, West, South.
    News,
    /// North, West, South, East (e2plan's own order).
    FourAbsCc,
}

impl GppnActionOrder {
    fn table(self) -> [GridAction; 4] {
        use GridAction::*;
        match self {
            Self::News => [North, East, West, South],
            _ => [North, West, South, East],
        }
    }

    /// The spelling used in file names and flags.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::News => "news",
            Self::FourAbsCc => "4abs-cc",
        }
    }
}

impl std::str::FromStr for GppnActionOrder {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(Self::Auto),
            "news" => Ok(Self::News),
            "4abs-cc" => Ok(Self::FourAbsCc),
            _ => Err(Error::parameter(
                "--action-order",
                "auto, news or 4abs-cc",
                s,
            )),
        }
    }
}

/// What the importer found.
#[derive(Clone, Debug, PartialEq)]
pub struct GppnImport {
    /// The converted dataset.
    pub dataset: Dataset,
    /// `9-array` or `12-array`.
    pub layout: &'static str,
    /// The action order used.
    pub action_order: GppnActionOrder,
    /// Fraction of labels that are shortest-path moves under that order.
    pub optimal_fraction: f64,
}

struct RawSplit {
    m: usize,
    mazes: Vec<Maze>,
    /// Raw action index (0..4) per cell, or None.
    actions: Vec<Vec<Option<usize>>>,
}

fn read_split(
    npz: &mut NpzReader,
    first: usize,
    has_values: bool,
    layout: &str,
) -> Result<RawSplit> {
    let path = npz.path().to_owned();
    let arr = |i: usize| format!("arr_{}", first + i);
    let wrap = |e: Error| match e {
        Error::File { path, message } => Error::File {
            path,
            message: format!("{message} (detected the GPPN {layout} layout)"),
        },
        other => other,
    };
    let (maze, shape) = npz
        .read_as_f64(&arr(0), &[None, None, None])
        .map_err(wrap)?;
    let (n, m) = (shape[0], shape[1]);
    if shape[2] != m {
        return Err(wrap(Error::file(
            &path,
            format!(
                "array `{}`: expected square mazes (n, m, m), found {shape:?}",
                arr(0)
            ),
        )));
    }
    let (goal, _) = npz
        .read_as_f64(&arr(1), &[Some(n), Some(1), Some(m), Some(m)])
        .map_err(wrap)?;
    let (policy, _) = npz
        .read_as_f64(&arr(2), &[Some(n), Some(4), Some(1), Some(m), Some(m)])
        .map_err(wrap)?;
    if has_values {
        npz.info(&arr(3))
            .and_then(|info| {
                if info.shape == [n, m, m] {
                    Ok(())
                } else {
                    Err(Error::file(
                        &path,
                        format!(
                            "array `{}`: expected shape ({n}, {m}, {m}), found {:?}",
                            arr(3),
                            info.shape
                        ),
                    ))
                }
            })
            .map_err(wrap)?;
    }
    let (n, m) = (n as usize, m as usize);
    let cells = m * m;
    let mut mazes = Vec::with_capacity(n);
    let mut actions = Vec::with_capacity(n);
    for k in 0..n {
        let walls: Vec<bool> = maze[k * cells..(k + 1) * cells]
            .iter()
            .map(|&v| v == 0.0)
            .collect();
        let goals: Vec<usize> = (0..cells).filter(|&c| goal[k * cells + c] != 0.0).collect();
        if goals.len() != 1 {
            return Err(Error::file(
                &path,
                format!(
                    "array `{}` [{k}]: expected exactly one goal cell, found {}",
                    arr(1),
                    goals.len()
                ),
            ));
        }
        let g = goals[0];
        let mz = Maze::new(m, walls, (g / m, g % m))
            .map_err(|e| Error::file(&path, format!("array `{}` [{k}]: {e}", arr(1))))?;
        let mut acts = Vec::with_capacity(cells);
        for c in 0..cells {
            let hot: Vec<usize> = (0..4)
                .filter(|&a| policy[(k * 4 + a) * cells + c] != 0.0)
                .collect();
            acts.push(match hot.as_slice() {
                [a] if !mz.walls()[c] && c != g => Some(*a),
                _ => None,
            });
        }
        mazes.push(mz);
        actions.push(acts);
    }
    Ok(RawSplit { m, mazes, actions })
}

/// Converts one split under an action order; returns samples and (optimal, labelled) counts.
fn convert(raw: &RawSplit, order: GppnActionOrder) -> (Vec<Sample>, usize, usize) {
    let m = raw.m;
    let table = order.table();
    let (mut optimal, mut labelled) = (0, 0);
    let mut samples = Vec::with_capacity(raw.mazes.len());
    for (maze, acts) in raw.mazes.iter().zip(&raw.actions) {
        let graph = maze.to_graph();
        let expert = solve(
            &graph,
            ObstacleRule::Symmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        let sample = Sample::from_expert(graph.clone(), &expert, -((m * m) as f32));
        let mut next = vec![None; m * m];
        for (c, a) in acts.iter().enumerate() {
            let Some(a) = *a else { continue };
            let (dr, dc) = table[a].delta();
            let (r, cc) = ((c / m) as i64 + dr, (c % m) as i64 + dc);
            if r < 0 || cc < 0 || r >= m as i64 || cc >= m as i64 {
                continue;
            }
            let j = r as usize * m + cc as usize;
            labelled += 1;
            next[c] = Some(j as u32);
            if let (Some(dc_), Some(dj)) = (sample.distance(c), sample.distance(j))
                && !graph.is_obstacle(j)
                && (dj + 1.0 - dc_).abs() < 1e-6
            {
                optimal += 1;
            }
        }
        let s = Sample::new(graph, sample.values().to_vec(), next)
            .expect("labels move along grid edges");
        samples.push(s);
    }
    (samples, optimal, labelled)
}

/// Imports a legacy GPPN `.npz` file.
///
/// # Errors
/// [`Error::File`] naming the file, the detected layout and the array whose shape does not
/// fit, or saying that no action order makes the labels shortest-path moves.
pub fn import_gppn(path: &Path, order: GppnActionOrder) -> Result<GppnImport> {
    let mut npz = NpzReader::open(path)?;
    let mut names = npz.names();
    names.sort();
    let positional = |k: usize| {
        let mut want: Vec<String> = (0..k).map(|i| format!("arr_{i}")).collect();
        want.sort();
        names == want
    };
    let (layout, per_split) = if positional(9) {
        ("9-array", 3)
    } else if positional(12) {
        ("12-array", 4)
    } else {
        return Err(Error::file(
            path,
            format!(
                "expected a GPPN file with 9 arrays (arr_0..arr_8) or 12 arrays (arr_0..arr_11), found {} arrays [{}]",
                names.len(),
                names.join(", ")
            ),
        ));
    };
    let raws: Vec<RawSplit> = (0..3)
        .map(|s| read_split(&mut npz, s * per_split, per_split == 4, layout))
        .collect::<Result<_>>()?;
    let sizes: Vec<usize> = raws.iter().map(|r| r.m).collect();
    if sizes.iter().any(|&m| m != sizes[0]) {
        return Err(Error::file(
            path,
            format!(
                "expected one maze size across splits, found {sizes:?} (detected the GPPN {layout} layout)"
            ),
        ));
    }
    let try_order = |o: GppnActionOrder| {
        let parts: Vec<(Vec<Sample>, usize, usize)> = raws.iter().map(|r| convert(r, o)).collect();
        let optimal: usize = parts.iter().map(|p| p.1).sum();
        let labelled: usize = parts.iter().map(|p| p.2).sum();
        let frac = if labelled == 0 {
            1.0
        } else {
            optimal as f64 / labelled as f64
        };
        (parts, frac)
    };
    let (order, (parts, frac)) = match order {
        GppnActionOrder::Auto => {
            let news = try_order(GppnActionOrder::News);
            let cc = try_order(GppnActionOrder::FourAbsCc);
            // Real published files hold a handful of non-optimal labels: an order explains
            // the file when at least 99 % of its labels are shortest-path moves under it and
            // the other order is far behind.
            let explains = |a: f64, b: f64| a >= MIN_EXPLAINED && b <= a - MIN_MARGIN;
            match (explains(news.1, cc.1), explains(cc.1, news.1)) {
                (true, _) => (GppnActionOrder::News, news),
                (_, true) => (GppnActionOrder::FourAbsCc, cc),
                _ if news.1 >= MIN_EXPLAINED && cc.1 >= MIN_EXPLAINED => {
                    return Err(Error::file(
                        path,
                        format!(
                            "the labels are shortest-path moves under both action orders ({:.2} % news, {:.2} % 4abs-cc); pass --action-order news or 4abs-cc",
                            100.0 * news.1,
                            100.0 * cc.1
                        ),
                    ));
                }
                _ => {
                    return Err(Error::file(
                        path,
                        format!(
                            "expected policy labels that are shortest-path moves for at least 99 % of cells under one action order, found {:.1} % under the news order and {:.1} % under 4abs-cc; pass --action-order to import anyway",
                            100.0 * news.1,
                            100.0 * cc.1
                        ),
                    ));
                }
            }
        }
        o => (o, try_order(o)),
    };
    let m = sizes[0];
    let mut splits = parts.into_iter().map(|p| p.0);
    let (train, val, test) = (
        splits.next().unwrap(),
        splits.next().unwrap(),
        splits.next().unwrap(),
    );
    let generator = Generator::GppnImport {
        file: path
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default(),
        layout: layout.into(),
        action_order: order.name().into(),
    };
    let meta = Metadata::new(
        WorldKind::GridWorld,
        Some(m),
        None,
        ObstacleRule::Symmetric,
        generator,
    );
    Ok(GppnImport {
        dataset: Dataset::new(meta, train, val, test),
        layout,
        action_order: order,
        optimal_fraction: frac,
    })
}
