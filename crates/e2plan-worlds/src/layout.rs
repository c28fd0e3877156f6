//! Layouts of the visual tasks (`docs/visual.md`): datasets whose nodes stand in a maze that a
//! simulator renders.
//!
//! - `miniworld-grid`: Grid World mazes, as they are (grids for VIN and SymVIN, grid graphs for
//!   the MP-VIN family); every free cell is seen from its centre.
//! - `miniworld-graph`: per maze, `N` positions uniform in `[0, m)²` (`(row, col)`, the cell of
//!   `p` is `⌊p⌋`); a node is an obstacle iff its cell is a wall; a k-nearest-neighbour graph,
//!   undirected, with self-loops, from which every free–free edge whose segment enters the
//!   interior of a wall cell is removed (edges are navigability); a uniform free goal; the
//!   Dijkstra expert under the symmetric rule; graphs whose goal reaches fewer than half the
//!   free nodes are drawn again, and the dataset records how many were.
//!
//! Each layout file carries a `layout_id`, a hash of everything that decides its bytes, which
//! the views file rendered from it repeats.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::expert::{LabelRule, ObstacleRule, solve_labelled};
use crate::graph::Graph;
use crate::graph_world::knn_edges;
use crate::grid::generate_maze;
use crate::sample::Sample;

/// Which visual layout a dataset is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LayoutKind {
    /// Grid World mazes, every free cell a camera position.
    MiniworldGrid,
    /// Random graphs in mazes, every free node a camera position.
    MiniworldGraph,
    /// Semantic-goal graphs in mazes with objects (`crate::semantic`).
    MiniworldSemantic,
}

impl LayoutKind {
    /// The kebab-case name (`e2plan generate NAME`).
    pub fn name(self) -> &'static str {
        match self {
            Self::MiniworldGrid => "miniworld-grid",
            Self::MiniworldGraph => "miniworld-graph",
            Self::MiniworldSemantic => "miniworld-semantic",
        }
    }
}

/// What the metadata of a layout dataset says about it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Layout {
    /// The layout.
    pub kind: LayoutKind,
    /// 16 hex digits identifying the layout; a views file repeats them.
    pub layout_id: String,
    /// Graphs drawn and rejected by the goal-component rule (0 for grids).
    pub rejected: u64,
}

/// The identifier of a layout: the first 16 hex digits of the SHA-256 of `what` (the
/// generator's parameters, seed and split sizes, serialised), so two files with the same
/// identifier hold the same layout.
pub fn layout_id(what: &impl Serialize) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(b"e2plan-layout-v1");
    h.update(serde_json::to_vec(what).expect("parameters serialise"));
    h.finalize()[..8]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Parameters of the Miniworld-Graph generator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MiniworldGraphConfig {
    /// Maze side `m` (odd, ≥ 5; 15 in the paper).
    pub maze_size: usize,
    /// Positions per maze `N`, obstacles included (256 in the paper).
    pub nodes: usize,
    /// Neighbours per node before symmetrisation.
    pub k: usize,
    /// The fraction of the free nodes the goal must reach, or the graph is drawn again.
    pub min_goal_component: f64,
}

impl Default for MiniworldGraphConfig {
    fn default() -> Self {
        Self {
            maze_size: 15,
            nodes: 256,
            k: 10,
            min_goal_component: 0.5,
        }
    }
}

impl MiniworldGraphConfig {
    /// Checks the parameters.
    ///
    /// # Errors
    /// [`Error::Parameter`] naming the flag.
    pub fn validate(&self) -> Result<()> {
        crate::grid::GridWorldConfig {
            size: self.maze_size,
        }
        .validate()?;
        crate::graph_world::check_nodes_and_k(self.nodes, self.k)?;
        if !(0.0..=1.0).contains(&self.min_goal_component) {
            return Err(Error::parameter(
                "--min-goal-component",
                "a fraction in [0, 1]",
                self.min_goal_component,
            ));
        }
        Ok(())
    }
}

/// Whether the segment from `a` to `b` (positions `(row, col)`) passes through the interior
/// of a wall cell of the `m × m` maze `walls` (row-major). Touching a corner or running along
/// a cell's side does not count; points outside the maze are not walls.
///
/// The segment is cut at every grid line it crosses; each piece lies inside one cell (or on a
/// line), which its midpoint names.
pub fn segment_enters_wall(walls: &[bool], m: usize, a: [f32; 2], b: [f32; 2]) -> bool {
    let a = [f64::from(a[0]), f64::from(a[1])];
    let d = [f64::from(b[0]) - a[0], f64::from(b[1]) - a[1]];
    let mut cuts = vec![0.0, 1.0];
    for axis in 0..2 {
        if d[axis] != 0.0 {
            let (lo, hi) = (
                a[axis].min(a[axis] + d[axis]),
                a[axis].max(a[axis] + d[axis]),
            );
            let mut line = lo.floor() + 1.0;
            while line < hi {
                cuts.push((line - a[axis]) / d[axis]);
                line += 1.0;
            }
        }
    }
    cuts.sort_by(f64::total_cmp);
    for w in cuts.windows(2) {
        if w[1] <= w[0] {
            continue;
        }
        let t = 0.5 * (w[0] + w[1]);
        let p = [a[0] + t * d[0], a[1] + t * d[1]];
        // A piece parallel to an axis on one of its grid lines is on a cell's side.
        if (0..2).any(|axis| d[axis] == 0.0 && p[axis].fract() == 0.0) {
            continue;
        }
        if p[0] < 0.0 || p[1] < 0.0 {
            continue;
        }
        let (r, c) = (p[0].floor() as usize, p[1].floor() as usize);
        if r < m && c < m && walls[r * m + c] {
            return true;
        }
    }
    false
}

/// The cell `⌊p⌋` of a position, inside the maze.
fn cell(m: usize, p: [f32; 2]) -> usize {
    let r = (p[0].floor() as usize).min(m - 1);
    let c = (p[1].floor() as usize).min(m - 1);
    r * m + c
}

/// One Miniworld-Graph candidate: the maze's walls and the labelled graph, or `None` when the
/// goal reaches fewer than `min_goal_component` of the free nodes.
pub fn miniworld_graph_candidate(
    config: &MiniworldGraphConfig,
    rng: &mut impl Rng,
) -> Option<(Vec<bool>, Sample)> {
    let m = config.maze_size;
    let walls = generate_maze(m, rng).walls().to_vec();
    let side = m as f32;
    let positions: Vec<[f32; 2]> = (0..config.nodes)
        .map(|_| [rng.random_range(0.0..side), rng.random_range(0.0..side)])
        .collect();
    let obstacles: Vec<bool> = positions.iter().map(|&p| walls[cell(m, p)]).collect();
    let free: Vec<usize> = (0..config.nodes).filter(|&i| !obstacles[i]).collect();
    if free.is_empty() {
        return None;
    }
    let edges: Vec<[u32; 2]> = knn_edges(&positions, config.k)
        .into_iter()
        .filter(|&[i, j]| {
            let (i, j) = (i as usize, j as usize);
            i == j
                || obstacles[i]
                || obstacles[j]
                || !segment_enters_wall(&walls, m, positions[i], positions[j])
        })
        .collect();
    let goal = free[rng.random_range(0..free.len())];
    let graph = Graph::new(positions, edges, goal as u32, obstacles)
        .expect("a generated graph is valid by construction");
    let solution = solve_labelled(
        &graph,
        ObstacleRule::Symmetric,
        LabelRule::ShortestPath,
        rng,
    );
    let sample = Sample::from_expert(graph, &solution, f32::NEG_INFINITY);
    let reached = free.iter().filter(|&&i| sample.is_reachable(i)).count();
    (reached as f64 >= config.min_goal_component * free.len() as f64
        && !sample.valid_starts().is_empty())
    .then_some((walls, sample))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seed::{Purpose, stream};

    /// An independent test: clip the segment to each wall cell's closed square
    /// (Liang–Barsky) and ask whether a piece of positive length has its midpoint strictly
    /// inside.
    fn enters_by_clipping(walls: &[bool], m: usize, a: [f32; 2], b: [f32; 2]) -> bool {
        let a = [f64::from(a[0]), f64::from(a[1])];
        let d = [f64::from(b[0]) - a[0], f64::from(b[1]) - a[1]];
        (0..m * m).filter(|&i| walls[i]).any(|i| {
            let lo = [(i / m) as f64, (i % m) as f64];
            let (mut t0, mut t1) = (0.0f64, 1.0f64);
            for axis in 0..2 {
                if d[axis] == 0.0 {
                    if a[axis] < lo[axis] || a[axis] > lo[axis] + 1.0 {
                        return false;
                    }
                } else {
                    let u = (lo[axis] - a[axis]) / d[axis];
                    let v = (lo[axis] + 1.0 - a[axis]) / d[axis];
                    t0 = t0.max(u.min(v));
                    t1 = t1.min(u.max(v));
                }
            }
            if t1 <= t0 {
                return false;
            }
            let t = 0.5 * (t0 + t1);
            (0..2).all(|axis| {
                let p = a[axis] + t * d[axis];
                p > lo[axis] && p < lo[axis] + 1.0
            })
        })
    }

    #[test]
    fn segments_enter_walls_exactly_and_corners_do_not_count() {
        // 3×3 with one wall in the middle.
        let mut walls = vec![false; 9];
        walls[4] = true;
        let enters = |a: [f32; 2], b: [f32; 2]| segment_enters_wall(&walls, 3, a, b);
        assert!(
            enters([0.5, 0.5], [2.5, 2.5]),
            "the diagonal crosses the centre"
        );
        assert!(!enters([0.5, 0.5], [0.5, 2.5]), "the top row is free");
        assert!(
            enters([0.5, 2.5], [2.5, 0.5]),
            "the anti-diagonal crosses the centre"
        );
        assert!(
            !enters([0.5, 1.5], [1.5, 2.5]),
            "through the corner (1, 2) only"
        );
        assert!(!enters([1.0, 0.5], [1.0, 2.5]), "along the wall's top side");
        assert!(enters([1.5, 0.5], [1.5, 2.5]), "through the middle row");
        assert!(
            enters([0.9, 0.9], [1.1, 1.1]),
            "a short clip of the wall's corner"
        );
    }

    #[test]
    fn the_two_wall_tests_agree_on_random_segments() {
        let mut rng = stream(1, Purpose::GraphWorld, 99, 0);
        for _ in 0..200 {
            let maze = generate_maze(9, &mut rng);
            for _ in 0..50 {
                let p = |rng: &mut rand_chacha::ChaCha8Rng| {
                    [rng.random_range(0.0..9.0f32), rng.random_range(0.0..9.0f32)]
                };
                let (a, b) = (p(&mut rng), p(&mut rng));
                assert_eq!(
                    segment_enters_wall(maze.walls(), 9, a, b),
                    enters_by_clipping(maze.walls(), 9, a, b),
                    "{a:?} → {b:?}"
                );
            }
        }
    }

    #[test]
    fn candidates_keep_their_invariants() {
        let config = MiniworldGraphConfig::default();
        let m = config.maze_size;
        let mut kept = 0;
        for attempt in 0..20 {
            let Some((walls, s)) =
                miniworld_graph_candidate(&config, &mut stream(0, Purpose::GraphWorld, 7, attempt))
            else {
                continue;
            };
            kept += 1;
            let g = s.graph();
            for (i, &p) in g.positions().iter().enumerate() {
                assert_eq!(g.is_obstacle(i), walls[cell(m, p)], "obstacle ⇔ wall cell");
            }
            assert!(!g.is_obstacle(g.goal()));
            for &[i, j] in g.edges() {
                let (i, j) = (i as usize, j as usize);
                if i == j || g.is_obstacle(i) || g.is_obstacle(j) {
                    continue;
                }
                // Dense sampling along the edge: no point strictly inside a wall cell.
                let (a, b) = (g.positions()[i], g.positions()[j]);
                for k in 0..=2000 {
                    let t = k as f32 / 2000.0;
                    let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
                    if p[0].fract() != 0.0 && p[1].fract() != 0.0 {
                        assert!(!walls[cell(m, p)], "edge {i}→{j} enters a wall at {p:?}");
                    }
                }
            }
            let free = (0..g.num_nodes()).filter(|&i| !g.is_obstacle(i)).count();
            let reached = (0..g.num_nodes())
                .filter(|&i| !g.is_obstacle(i) && s.is_reachable(i))
                .count();
            assert!(2 * reached >= free, "{reached} of {free}");
        }
        // About 7 % of 15×15, 256-node draws have a goal component under half (docs/visual.md).
        assert!(kept >= 15, "only {kept} of 20 candidates kept");
    }
}
