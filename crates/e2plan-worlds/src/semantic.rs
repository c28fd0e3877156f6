//! Miniworld-Semantic (`docs/visual.md`): the stand-in for the paper's semantic-goal proof of
//! concept (§V-D). Mazes are "scenes", split by maze; each holds fixed objects (one instance
//! per target category, and distractors); its graphs have nodes only in free cells, away from
//! the objects, edges only where the robot can drive, and no goal or obstacle input: the goal
//! is the node nearest the target object, and it must be recognised in the images.
//!
//! Per maze: a Grid World maze; `1 + D` objects (level A: the fixed target category and `D`
//! distractors of other categories) or `3 + D` (level B: the three pillars, each a possible
//! target, and `D` floor distractors), each at the centre of a distinct interior free cell.
//! Per graph: the target category (level A: always the fixed one; level B: one of the three
//! pillars, uniformly); `N` positions uniform over the free cells at least `clearance` from
//! every object; the kNN graph with wall-crossing edges removed and self-loops; its largest
//! component kept (the graph is drawn again when that is under `min_component` of the nodes);
//! the goal is the node nearest the target object among those that see its centre along a
//! segment entering no wall cell (drawn again when none does); the Dijkstra expert. A rollout
//! succeeds on entering any node within `success_radius` of path length from the goal.

use rand::Rng;
use rand::seq::index;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::expert::{ObstacleRule, solve};
use crate::graph::Graph;
use crate::graph_world::knn_edges;
use crate::grid::generate_maze;
use crate::layout::segment_enters_wall;
use crate::sample::Sample;

/// The object categories, by id (the renderer's table has the same names).
pub const CATEGORIES: [&str; 6] = [
    "red-pillar",
    "green-pillar",
    "blue-pillar",
    "yellow-duckie",
    "blue-ball",
    "barrel",
];
/// The categories that can be targets: tall enough to be seen from the next cell (floor
/// objects are invisible within about 2 m of a camera at 1.5 m).
pub const PILLARS: [u32; 3] = [0, 1, 2];

/// Which goal the task gives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SemanticLevel {
    /// One fixed target category for the whole dataset (the paper's setting).
    A,
    /// A target category per graph, given to every node as a one-hot.
    B,
}

/// Parameters of the Miniworld-Semantic generator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MiniworldSemanticConfig {
    /// Maze side `m`.
    pub maze_size: usize,
    /// Positions drawn per graph (fewer remain when the largest component is kept).
    pub nodes: usize,
    /// Neighbours per node before symmetrisation.
    pub k: usize,
    /// Graphs per maze.
    pub graphs_per_maze: usize,
    /// Distractor objects per maze.
    pub distractors: usize,
    /// Level A (one target category) or B (one per graph).
    pub level: SemanticLevel,
    /// The target category of level A (an id of [`CATEGORIES`] among [`PILLARS`]).
    pub target: u32,
    /// The smallest distance from a node to an object's centre.
    pub clearance: f32,
    /// The fraction of the drawn nodes the largest component must keep.
    pub min_component: f64,
    /// Success: reaching a node within this path length of the goal.
    pub success_radius: f32,
    /// The category names, by id (recorded for the renderer).
    pub categories: Vec<String>,
}

impl Default for MiniworldSemanticConfig {
    fn default() -> Self {
        Self {
            maze_size: 15,
            nodes: 128,
            k: 10,
            graphs_per_maze: 20,
            distractors: 3,
            level: SemanticLevel::A,
            target: 0,
            clearance: 0.4,
            min_component: 0.9,
            success_radius: 1.0,
            categories: CATEGORIES.map(String::from).to_vec(),
        }
    }
}

impl MiniworldSemanticConfig {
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
        if self.graphs_per_maze == 0 {
            return Err(Error::parameter("--graphs-per-maze", "at least 1", 0));
        }
        let most = match self.level {
            SemanticLevel::A => CATEGORIES.len() - 1,
            SemanticLevel::B => CATEGORIES.len() - PILLARS.len(),
        };
        if self.distractors > most {
            return Err(Error::parameter(
                "--distractors",
                format!("at most {most} (one per other category)"),
                self.distractors,
            ));
        }
        if !PILLARS.contains(&self.target) {
            return Err(Error::parameter(
                "--target",
                "red-pillar, green-pillar or blue-pillar",
                self.target,
            ));
        }
        if !(self.clearance.is_finite() && (0.0..0.5).contains(&self.clearance)) {
            return Err(Error::parameter(
                "--clearance",
                "a distance in [0, 0.5) (objects stand at cell centres)",
                self.clearance,
            ));
        }
        if !(0.0..=1.0).contains(&self.min_component) {
            return Err(Error::parameter(
                "--min-component",
                "a fraction in [0, 1]",
                self.min_component,
            ));
        }
        if !(self.success_radius.is_finite() && self.success_radius >= 0.0) {
            return Err(Error::parameter(
                "--success-radius",
                "a non-negative path length",
                self.success_radius,
            ));
        }
        if self.categories != CATEGORIES.map(String::from).to_vec() {
            return Err(Error::parameter(
                "categories",
                CATEGORIES.join(", "),
                self.categories.join(", "),
            ));
        }
        Ok(())
    }
}

/// One object standing in a maze.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Object {
    /// Its category, an index of [`CATEGORIES`].
    pub category: u32,
    /// Its centre `(row, col)`.
    pub position: [f32; 2],
}

/// What a semantic graph adds to its sample: its maze within the split, its objects and the
/// category it must find.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneInfo {
    /// The maze ("scene") index within the split; graphs of one maze share it.
    pub scene: u32,
    /// The target category.
    pub target: u32,
    /// The maze's objects.
    pub objects: Vec<Object>,
}

/// A semantic maze: its walls and objects, or `None` when it has too few interior free cells.
pub fn semantic_scene(
    config: &MiniworldSemanticConfig,
    rng: &mut impl Rng,
) -> Option<(Vec<bool>, Vec<Object>)> {
    let m = config.maze_size;
    let walls = generate_maze(m, rng).walls().to_vec();
    let cells: Vec<usize> = (0..m * m)
        .filter(|&i| !walls[i] && (1..m - 1).contains(&(i / m)) && (1..m - 1).contains(&(i % m)))
        .collect();
    let (targets, others): (Vec<u32>, Vec<u32>) = match config.level {
        SemanticLevel::A => (
            vec![config.target],
            (0..CATEGORIES.len() as u32)
                .filter(|&c| c != config.target)
                .collect(),
        ),
        SemanticLevel::B => (
            PILLARS.to_vec(),
            (0..CATEGORIES.len() as u32)
                .filter(|c| !PILLARS.contains(c))
                .collect(),
        ),
    };
    let count = targets.len() + config.distractors;
    if cells.len() < count + 2 {
        return None;
    }
    let mut categories = targets;
    categories.extend(
        index::sample(rng, others.len(), config.distractors)
            .iter()
            .map(|i| others[i]),
    );
    let objects = index::sample(rng, cells.len(), count)
        .iter()
        .zip(categories)
        .map(|(at, category)| {
            let i = cells[at];
            Object {
                category,
                position: [(i / m) as f32 + 0.5, (i % m) as f32 + 0.5],
            }
        })
        .collect();
    Some((walls, objects))
}

/// One semantic graph in a scene, or `None` when it must be drawn again (the largest
/// component too small, or no node sees the target).
pub fn semantic_graph(
    config: &MiniworldSemanticConfig,
    walls: &[bool],
    objects: &[Object],
    rng: &mut impl Rng,
) -> Option<(u32, Sample)> {
    let m = config.maze_size;
    let target = match config.level {
        SemanticLevel::A => config.target,
        SemanticLevel::B => PILLARS[rng.random_range(0..PILLARS.len())],
    };
    let side = m as f32;
    let clear2 = config.clearance * config.clearance;
    let mut positions = Vec::with_capacity(config.nodes);
    for _ in 0..1000 * config.nodes {
        if positions.len() == config.nodes {
            break;
        }
        let p = [rng.random_range(0.0..side), rng.random_range(0.0..side)];
        let cell = (p[0] as usize).min(m - 1) * m + (p[1] as usize).min(m - 1);
        let near = objects.iter().any(|o| {
            let (dr, dc) = (p[0] - o.position[0], p[1] - o.position[1]);
            dr * dr + dc * dc < clear2
        });
        if !walls[cell] && !near {
            positions.push(p);
        }
    }
    if positions.len() < config.nodes {
        return None;
    }
    let edges: Vec<[u32; 2]> = knn_edges(&positions, config.k)
        .into_iter()
        .filter(|&[i, j]| {
            i == j || !segment_enters_wall(walls, m, positions[i as usize], positions[j as usize])
        })
        .collect();
    let keep = largest_component(positions.len(), &edges);
    if (keep.len() as f64) < config.min_component * positions.len() as f64 {
        return None;
    }
    let mut new_index = vec![u32::MAX; positions.len()];
    for (k, &i) in keep.iter().enumerate() {
        new_index[i] = k as u32;
    }
    let positions: Vec<[f32; 2]> = keep.iter().map(|&i| positions[i]).collect();
    let edges: Vec<[u32; 2]> = edges
        .iter()
        .filter(|e| new_index[e[0] as usize] != u32::MAX)
        .map(|e| [new_index[e[0] as usize], new_index[e[1] as usize]])
        .collect();
    let object = objects
        .iter()
        .find(|o| o.category == target)
        .expect("the target stands in every scene");
    let goal = positions
        .iter()
        .enumerate()
        .filter(|(_, p)| !segment_enters_wall(walls, m, **p, object.position))
        .min_by(|(_, a), (_, b)| {
            let d = |p: &[f32; 2]| {
                (p[0] - object.position[0]).powi(2) + (p[1] - object.position[1]).powi(2)
            };
            d(a).total_cmp(&d(b))
        })
        .map(|(i, _)| i)?;
    let n = positions.len();
    let graph = Graph::new(positions, edges, goal as u32, vec![false; n])
        .expect("a generated graph is valid by construction");
    let solution = solve(&graph, ObstacleRule::Symmetric, rng);
    let sample = Sample::from_expert(graph, &solution, f32::NEG_INFINITY);
    Some((target, sample))
}

/// The nodes of the largest connected component (ties: the one with the smallest node), in
/// index order.
fn largest_component(n: usize, edges: &[[u32; 2]]) -> Vec<usize> {
    let mut adjacency = vec![Vec::new(); n];
    for &[i, j] in edges {
        adjacency[i as usize].push(j as usize);
    }
    let mut label = vec![usize::MAX; n];
    let mut best = (0, 0);
    for start in 0..n {
        if label[start] != usize::MAX {
            continue;
        }
        let mut stack = vec![start];
        label[start] = start;
        let mut size = 0;
        while let Some(i) = stack.pop() {
            size += 1;
            for &j in &adjacency[i] {
                if label[j] == usize::MAX {
                    label[j] = start;
                    stack.push(j);
                }
            }
        }
        if size > best.0 {
            best = (size, start);
        }
    }
    (0..n).filter(|&i| label[i] == best.1).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seed::{Purpose, stream};

    #[test]
    fn semantic_graphs_keep_their_invariants() {
        for level in [SemanticLevel::A, SemanticLevel::B] {
            let config = MiniworldSemanticConfig {
                level,
                ..Default::default()
            };
            let m = config.maze_size;
            let mut rng = stream(0, Purpose::MiniworldGraph, 1, 2);
            let (walls, objects) = semantic_scene(&config, &mut rng).unwrap();
            assert_eq!(objects.len(), if level == SemanticLevel::A { 4 } else { 6 });
            let mut cells: Vec<[u32; 2]> = objects
                .iter()
                .map(|o| [o.position[0] as u32, o.position[1] as u32])
                .collect();
            cells.sort();
            cells.dedup();
            assert_eq!(cells.len(), objects.len(), "distinct cells");
            let mut made = 0;
            for attempt in 0..10 {
                let mut rng = stream(0, Purpose::MiniworldGraph, 3, attempt);
                let Some((target, s)) = semantic_graph(&config, &walls, &objects, &mut rng) else {
                    continue;
                };
                made += 1;
                let g = s.graph();
                assert!(PILLARS.contains(&target));
                assert!(g.num_nodes() as f64 >= 0.9 * 128.0);
                for (i, p) in g.positions().iter().enumerate() {
                    assert!(!g.is_obstacle(i));
                    assert!(
                        !walls[p[0] as usize * m + p[1] as usize],
                        "a node in a wall cell"
                    );
                    for o in &objects {
                        let d = ((p[0] - o.position[0]).powi(2) + (p[1] - o.position[1]).powi(2))
                            .sqrt();
                        assert!(d >= 0.4, "node {i} {d} from an object");
                    }
                }
                for &[i, j] in g.edges() {
                    assert!(!segment_enters_wall(
                        &walls,
                        m,
                        g.positions()[i as usize],
                        g.positions()[j as usize]
                    ));
                }
                assert!(
                    (0..g.num_nodes()).all(|i| s.is_reachable(i)),
                    "one component"
                );
                let object = objects.iter().find(|o| o.category == target).unwrap();
                assert!(!segment_enters_wall(
                    &walls,
                    m,
                    g.positions()[g.goal()],
                    object.position
                ));
            }
            assert!(made >= 7, "{made} of 10");
        }
    }

    #[test]
    fn the_largest_component_is_kept() {
        // 0-1-2 and 3-4.
        let edges = [[0, 1], [1, 0], [1, 2], [2, 1], [3, 4], [4, 3]];
        assert_eq!(largest_component(5, &edges), vec![0, 1, 2]);
    }
}
