//! The Dijkstra expert: shortest path lengths to the goal and the next node to move to.
//!
//! ```text
//! d(goal) = 0,   d(i) = min over passable edges (i, j), j ≠ i, of  |p_j − p_i| + d(j)
//! next(i) = a minimiser j of |p_j − p_i| + d(j)   (ties broken uniformly at random)
//! ```
//!
//! That is [`LabelRule::ShortestPath`], the default. [`LabelRule::GreedyValue`] labels the
//! authors' way instead: `next(i)` minimises `d(j)` alone, the length of the edge `(i, j)`
//! ignored. Both lead to the goal (every step lowers `d`), but not along the same edges.
//!
//! Obstacles, unreachable nodes and the goal have no `next`. Under
//! [`ObstacleRule::Symmetric`] (the default) an edge is passable iff both ends are free.
//! [`ObstacleRule::PaperAsymmetric`] reproduces the reference release's defect (`docs/worlds.md`): an
//! edge is blocked only when its lower-indexed end is an obstacle, so expert paths may cross
//! obstacles that the rollout forbids.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::graph::Graph;

/// Which edges the expert may use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObstacleRule {
    /// An edge is passable iff both endpoints are free (correct, default).
    #[default]
    Symmetric,
    /// An edge is blocked iff its lower-indexed endpoint is an obstacle (the reference
    /// release's behaviour, for comparing with the paper's Graph World numbers).
    PaperAsymmetric,
}

impl ObstacleRule {
    /// Whether the expert may traverse the edge between `i` and `j`.
    pub fn passable(self, graph: &Graph, i: usize, j: usize) -> bool {
        match self {
            ObstacleRule::Symmetric => !graph.is_obstacle(i) && !graph.is_obstacle(j),
            ObstacleRule::PaperAsymmetric => !graph.is_obstacle(i.min(j)),
        }
    }

    /// The command-line spelling.
    pub fn name(self) -> &'static str {
        match self {
            ObstacleRule::Symmetric => "symmetric",
            ObstacleRule::PaperAsymmetric => "paper-asymmetric",
        }
    }
}

impl std::str::FromStr for ObstacleRule {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "symmetric" => Ok(Self::Symmetric),
            "paper-asymmetric" => Ok(Self::PaperAsymmetric),
            _ => Err(crate::Error::parameter(
                "obstacle rule",
                "symmetric or paper-asymmetric",
                s,
            )),
        }
    }
}

/// Which neighbour the expert's label points to.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LabelRule {
    /// The next node of a shortest path: a minimiser of `|p_j − p_i| + d(j)` (default).
    #[default]
    ShortestPath,
    /// The neighbour closest to the goal by path length, `argmin_j d(j)`, whatever the edge's
    /// own length (the authors' Graph World generator, for comparing with the paper's numbers).
    GreedyValue,
}

impl LabelRule {
    /// Whether this is the default rule (for `skip_serializing_if`).
    pub fn is_shortest_path(&self) -> bool {
        *self == LabelRule::ShortestPath
    }

    /// The command-line spelling.
    pub fn name(self) -> &'static str {
        match self {
            LabelRule::ShortestPath => "shortest-path",
            LabelRule::GreedyValue => "greedy-value",
        }
    }

    fn cost(self, edge: f64, distance: f64) -> f64 {
        match self {
            LabelRule::ShortestPath => edge + distance,
            LabelRule::GreedyValue => distance,
        }
    }
}

impl std::str::FromStr for LabelRule {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "shortest-path" => Ok(Self::ShortestPath),
            "greedy-value" => Ok(Self::GreedyValue),
            _ => Err(crate::Error::parameter(
                "label rule",
                "shortest-path or greedy-value",
                s,
            )),
        }
    }
}

/// The expert's answer for one graph.
#[derive(Clone, Debug, PartialEq)]
pub struct ExpertSolution {
    /// Shortest path length to the goal; `f64::INFINITY` for obstacles and unreachable nodes.
    pub distance: Vec<f64>,
    /// The next node on a shortest path; `None` for the goal, obstacles and unreachable nodes.
    pub next: Vec<Option<u32>>,
}

#[derive(PartialEq)]
struct Entry(f64, u32);
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on distance, then on node index for a deterministic order.
        other
            .0
            .total_cmp(&self.0)
            .then_with(|| other.1.cmp(&self.1))
    }
}

/// Relative tolerance under which two path lengths count as a tie.
const TIE_TOLERANCE: f64 = 1e-9;

/// Runs Dijkstra from the goal and picks each node's next move.
///
/// `rng` breaks ties between equally short moves (needed on grids; measure-zero on random
/// graphs). Nodes are visited in index order, so the draws are reproducible.
///
/// # Complexity
/// `O(E log N)`.
pub fn solve(graph: &Graph, rule: ObstacleRule, rng: &mut impl Rng) -> ExpertSolution {
    solve_labelled(graph, rule, LabelRule::ShortestPath, rng)
}

/// [`solve`] with the labels chosen by `labels` (the distances are the same for both rules).
pub fn solve_labelled(
    graph: &Graph,
    rule: ObstacleRule,
    labels: LabelRule,
    rng: &mut impl Rng,
) -> ExpertSolution {
    let n = graph.num_nodes();
    // Reverse adjacency: for node j, the nodes i with an edge (i, j).
    let mut in_offsets = vec![0usize; n + 1];
    for e in graph.edges() {
        in_offsets[e[1] as usize + 1] += 1;
    }
    for i in 0..n {
        in_offsets[i + 1] += in_offsets[i];
    }
    let mut fill = in_offsets.clone();
    let mut preds = vec![0u32; graph.num_edges()];
    for e in graph.edges() {
        let slot = &mut fill[e[1] as usize];
        preds[*slot] = e[0];
        *slot += 1;
    }

    let mut dist = vec![f64::INFINITY; n];
    let goal = graph.goal();
    dist[goal] = 0.0;
    let mut heap = BinaryHeap::new();
    heap.push(Entry(0.0, goal as u32));
    while let Some(Entry(d, j)) = heap.pop() {
        let j = j as usize;
        if d > dist[j] {
            continue;
        }
        for &i in &preds[in_offsets[j]..in_offsets[j + 1]] {
            let i = i as usize;
            if i == j || !rule.passable(graph, i, j) {
                continue;
            }
            let nd = d + graph.edge_length(i, j);
            if nd < dist[i] {
                dist[i] = nd;
                heap.push(Entry(nd, i as u32));
            }
        }
    }

    let mut next = vec![None; n];
    let mut candidates = Vec::new();
    for i in 0..n {
        if i == goal || graph.is_obstacle(i) || !dist[i].is_finite() {
            continue;
        }
        let mut best = f64::INFINITY;
        candidates.clear();
        for j in graph.successors(i) {
            if j == i || !rule.passable(graph, i, j) || !dist[j].is_finite() {
                continue;
            }
            let via = labels.cost(graph.edge_length(i, j), dist[j]);
            let tol = TIE_TOLERANCE * best.max(1.0);
            if !best.is_finite() || via < best - tol {
                best = via;
                candidates.clear();
                candidates.push(j as u32);
            } else if via <= best + tol {
                candidates.push(j as u32);
            }
        }
        next[i] = match candidates.len() {
            0 => None,
            1 => Some(candidates[0]),
            k => Some(candidates[rng.random_range(0..k)]),
        };
    }
    for (d, &obstacle) in dist.iter_mut().zip(graph.obstacles()) {
        if obstacle {
            *d = f64::INFINITY;
        }
    }
    ExpertSolution {
        distance: dist,
        next,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seed::{Purpose, stream};

    /// A path 0 — 1 — 2 — 3 with a shortcut 0 — 3 through obstacle-free space, unit spacing.
    fn line(obstacles: Vec<bool>) -> Graph {
        let positions = vec![[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [0.0, 3.0]];
        let mut edges = Vec::new();
        for (a, b) in [(0, 1), (1, 2), (2, 3)] {
            edges.push([a, b]);
            edges.push([b, a]);
        }
        for i in 0..4 {
            edges.push([i, i]);
        }
        Graph::new(positions, edges, 3, obstacles).unwrap()
    }

    #[test]
    fn distances_and_next_on_a_line() {
        let g = line(vec![false; 4]);
        let s = solve(
            &g,
            ObstacleRule::Symmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        assert_eq!(s.distance, [3.0, 2.0, 1.0, 0.0]);
        assert_eq!(s.next, [Some(1), Some(2), Some(3), None]);
    }

    #[test]
    fn symmetric_rule_blocks_both_directions() {
        let g = line(vec![false, false, true, false]);
        let s = solve(
            &g,
            ObstacleRule::Symmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        assert_eq!(s.next, [None, None, None, None]);
        assert!(s.distance[0].is_infinite() && s.distance[2].is_infinite());
    }

    #[test]
    fn paper_asymmetric_rule_lets_paths_cross_higher_indexed_obstacles() {
        // Obstacle 2 sits between 1 and 3. Edge {1,2}: lower end 1 is free → passable;
        // edge {2,3}: lower end 2 is the obstacle → blocked. So 1 cannot pass.
        let g = line(vec![false, false, true, false]);
        let s = solve(
            &g,
            ObstacleRule::PaperAsymmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        assert_eq!(s.next[1], None);
        // Obstacle 1 between 0 and 2: {0,1} lower end 0 free, {1,2} lower end 1 blocked.
        let g = line(vec![false, true, false, false]);
        let s = solve(
            &g,
            ObstacleRule::PaperAsymmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        assert_eq!(s.next[0], None);
        // Reverse the indices so the obstacle is the higher end of both edges: passable.
        let positions = vec![[0.0, 0.0], [0.0, 1.0], [0.0, 2.0]];
        let edges = vec![[0, 2], [2, 0], [1, 2], [2, 1], [0, 0], [1, 1], [2, 2]];
        let g = Graph::new(positions, edges, 0, vec![false, false, true]).unwrap();
        let s = solve(
            &g,
            ObstacleRule::PaperAsymmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        assert_eq!(s.next[1], Some(2), "the expert walks into the obstacle");
        let s = solve(
            &g,
            ObstacleRule::Symmetric,
            &mut stream(0, Purpose::Import, 0, 0),
        );
        assert_eq!(s.next[1], None);
    }

    #[test]
    fn ties_are_broken_at_random_but_reproducibly() {
        // A 2×2 square: from the far corner both neighbours are optimal.
        let positions = vec![[0.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 1.0]];
        let mut edges = Vec::new();
        for (a, b) in [(0, 1), (0, 2), (1, 3), (2, 3)] {
            edges.push([a, b]);
            edges.push([b, a]);
        }
        let g = Graph::new(positions, edges, 0, vec![false; 4]).unwrap();
        let mut seen = [0usize; 4];
        for seed in 0..64 {
            let s = solve(
                &g,
                ObstacleRule::Symmetric,
                &mut stream(seed, Purpose::Import, 0, 0),
            );
            seen[s.next[3].unwrap() as usize] += 1;
            let again = solve(
                &g,
                ObstacleRule::Symmetric,
                &mut stream(seed, Purpose::Import, 0, 0),
            );
            assert_eq!(s, again);
        }
        assert!(seen[1] > 10 && seen[2] > 10, "{seen:?}");
        assert_eq!(seen[0] + seen[3], 0);
    }

    /// From node 0 at (10, 0) the goal (node 3, at the origin) is reached through node 1 at
    /// (9, 0), one step from it (path 1 + 9 = 10), or through node 2 at (1, 5), nearer the goal
    /// (d = 5.10) but 10.30 away (path 15.40). No edge joins 0 and the goal.
    #[test]
    fn the_greedy_value_rule_ignores_edge_lengths_where_the_shortest_path_does_not() {
        let positions = vec![[10.0, 0.0], [9.0, 0.0], [1.0, 5.0], [0.0, 0.0]];
        let mut edges = Vec::new();
        for (a, b) in [(0, 1), (0, 2), (1, 3), (2, 3)] {
            edges.push([a, b]);
            edges.push([b, a]);
        }
        for i in 0..4 {
            edges.push([i, i]);
        }
        let g = Graph::new(positions, edges, 3, vec![false; 4]).unwrap();
        let rng = || stream(0, Purpose::Import, 0, 0);
        let shortest = solve(&g, ObstacleRule::Symmetric, &mut rng());
        let greedy = solve_labelled(
            &g,
            ObstacleRule::Symmetric,
            LabelRule::GreedyValue,
            &mut rng(),
        );
        assert_eq!(shortest.distance, greedy.distance);
        assert!((shortest.distance[0] - 10.0).abs() < 1e-9);
        assert_eq!(shortest.next, vec![Some(1), Some(3), Some(3), None]);
        assert_eq!(greedy.next, vec![Some(2), Some(3), Some(3), None]);
        assert_eq!(
            solve_labelled(
                &g,
                ObstacleRule::Symmetric,
                LabelRule::ShortestPath,
                &mut rng()
            ),
            shortest
        );
        assert_eq!(
            "greedy-value".parse::<LabelRule>().unwrap(),
            LabelRule::GreedyValue
        );
        assert!("greedy".parse::<LabelRule>().is_err());
    }
}
