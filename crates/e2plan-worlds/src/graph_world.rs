//! Graph World (`docs/worlds.md`): `N` uniform random nodes in `[0, S)²`, an undirected
//! k-nearest-neighbour graph with self-loops, `N // 10` obstacles and one free goal.

use std::num::NonZero;

use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use rand::Rng;
use rand::seq::index;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::expert::{LabelRule, ObstacleRule};
use crate::graph::{Graph, MAX_COORDINATE};

/// The smallest side of the square the nodes are drawn from: below it, float32 positions of
/// distinct nodes coincide often enough to give zero-length edges.
pub const MIN_EXTENT: f32 = 1e-3;

/// Parameters of the Graph World generator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GraphWorldConfig {
    /// Nodes per graph `N` (128 and 256 in the paper).
    pub nodes: usize,
    /// Neighbours per node before symmetrisation (10 in the paper).
    pub k: usize,
    /// Side `S` of the square the positions are drawn from (15 in the reference for all N).
    pub extent: f32,
    /// How the expert treats obstacles.
    pub obstacle_rule: ObstacleRule,
    /// Which neighbour the expert's labels point to. Written only when it is not the default
    /// shortest path, so that the files (and fingerprints) of shortest-path data are those of
    /// the versions before the field.
    #[serde(default, skip_serializing_if = "LabelRule::is_shortest_path")]
    pub label_rule: LabelRule,
}

impl Default for GraphWorldConfig {
    fn default() -> Self {
        Self {
            nodes: 128,
            k: 10,
            extent: 15.0,
            obstacle_rule: ObstacleRule::Symmetric,
            label_rule: LabelRule::ShortestPath,
        }
    }
}

impl GraphWorldConfig {
    /// The number of obstacle nodes, `N // 10`.
    pub fn num_obstacles(&self) -> usize {
        self.nodes / 10
    }

    /// About how many bytes one generated graph takes in memory (positions, edges in both
    /// directions and their index, expert values and moves), for refusing a dataset that
    /// cannot fit before generating it.
    pub fn bytes_per_graph(&self) -> u64 {
        let n = self.nodes as u64;
        let edges = n.saturating_mul(2 * self.k as u64 + 1);
        n.saturating_mul(48)
            .saturating_add(edges.saturating_mul(16))
    }

    /// Checks the parameters.
    ///
    /// # Errors
    /// [`Error::Parameter`] for fewer than 3 nodes, `k = 0`, `k ≥ N`, or an extent outside
    /// `[MIN_EXTENT, MAX_COORDINATE]`.
    pub fn validate(&self) -> Result<()> {
        check_nodes_and_k(self.nodes, self.k)?;
        if !(self.extent.is_finite() && (MIN_EXTENT..=MAX_COORDINATE).contains(&self.extent)) {
            return Err(Error::parameter(
                "--extent",
                "a side length between 0.001 and 1e6 (smaller squares put distinct nodes at \
                 the same float32 position)",
                self.extent,
            ));
        }
        Ok(())
    }
}

/// Checks the node count (3 to 2³¹) and the neighbour count (1 to `nodes − 1`) of a kNN
/// graph generator.
///
/// # Errors
/// [`Error::Parameter`] naming `--nodes` or `--k`.
pub(crate) fn check_nodes_and_k(nodes: usize, k: usize) -> Result<()> {
    if nodes < 3 || nodes > u32::MAX as usize / 2 {
        return Err(Error::parameter(
            "--nodes",
            "at least 3 nodes per graph",
            nodes,
        ));
    }
    if k == 0 || k >= nodes {
        return Err(Error::parameter(
            "--k",
            format!("a neighbour count in 1..{nodes} (fewer than --nodes)"),
            k,
        ));
    }
    Ok(())
}

/// The undirected kNN edge list of a point set, with a self-loop per node, sorted.
///
/// Each node is joined to its `k` nearest other nodes (a k-d tree query), then every edge
/// is added in both directions and duplicates are removed.
///
/// # Complexity
/// `O(N k log N)`.
pub fn knn_edges(positions: &[[f32; 2]], k: usize) -> Vec<[u32; 2]> {
    let n = positions.len();
    let k = k.min(n.saturating_sub(1));
    let mut edges = Vec::with_capacity(n * (2 * k + 1));
    for i in 0..n {
        edges.push([i as u32, i as u32]);
    }
    if k > 0 {
        let tree: ImmutableKdTree<f32, u32, 2, 32> = ImmutableKdTree::new_from_slice(positions);
        let qty = NonZero::new(k + 1).expect("k + 1 > 0");
        for (i, p) in positions.iter().enumerate() {
            let found = tree.nearest_n::<SquaredEuclidean>(p, qty);
            let mut taken = 0;
            for nb in found {
                let j = nb.item;
                if j as usize == i || taken == k {
                    continue;
                }
                taken += 1;
                edges.push([i as u32, j]);
                edges.push([j, i as u32]);
            }
        }
    }
    edges.sort_unstable();
    edges.dedup();
    edges
}

/// Draws one Graph World graph (without its expert).
pub fn generate_graph(config: &GraphWorldConfig, rng: &mut impl Rng) -> Graph {
    let n = config.nodes;
    let s = config.extent;
    let positions: Vec<[f32; 2]> = (0..n)
        .map(|_| [rng.random_range(0.0..s), rng.random_range(0.0..s)])
        .collect();
    let edges = knn_edges(&positions, config.k);
    let mut obstacles = vec![false; n];
    for i in index::sample(rng, n, config.num_obstacles()) {
        obstacles[i] = true;
    }
    let free: Vec<usize> = (0..n).filter(|&i| !obstacles[i]).collect();
    let goal = free[rng.random_range(0..free.len())];
    Graph::new(positions, edges, goal as u32, obstacles)
        .expect("a generated graph is valid by construction")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seed::{Purpose, stream};

    /// Brute-force kNN for comparison.
    fn knn_brute(positions: &[[f32; 2]], k: usize) -> Vec<[u32; 2]> {
        let n = positions.len();
        let mut edges = Vec::new();
        for i in 0..n {
            edges.push([i as u32, i as u32]);
            let mut d: Vec<(f32, usize)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| {
                    let dx = positions[j][0] - positions[i][0];
                    let dy = positions[j][1] - positions[i][1];
                    (dx * dx + dy * dy, j)
                })
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0));
            for &(_, j) in d.iter().take(k) {
                edges.push([i as u32, j as u32]);
                edges.push([j as u32, i as u32]);
            }
        }
        edges.sort_unstable();
        edges.dedup();
        edges
    }

    #[test]
    fn kd_tree_knn_matches_brute_force() {
        for seed in 0..10 {
            let cfg = GraphWorldConfig {
                nodes: 200,
                ..Default::default()
            };
            let g = generate_graph(&cfg, &mut stream(seed, Purpose::GraphWorld, 0, 0));
            assert_eq!(g.edges(), knn_brute(g.positions(), 10).as_slice());
        }
    }

    #[test]
    fn graphs_have_the_specified_structure() {
        let cfg = GraphWorldConfig {
            nodes: 128,
            ..Default::default()
        };
        let g = generate_graph(&cfg, &mut stream(3, Purpose::GraphWorld, 0, 0));
        assert_eq!(g.num_nodes(), 128);
        assert_eq!(g.num_obstacles(), 12);
        assert!(!g.is_obstacle(g.goal()));
        for (i, p) in g.positions().iter().enumerate() {
            assert!(p[0] >= 0.0 && p[0] < 15.0 && p[1] >= 0.0 && p[1] < 15.0);
            let succ: Vec<usize> = g.successors(i).collect();
            assert!(succ.contains(&i), "self-loop");
            assert!(succ.len() >= 11, "at least k neighbours plus the self-loop");
            for j in succ {
                assert!(g.successors(j).any(|x| x == i), "undirected");
            }
        }
    }

    #[test]
    fn config_validation() {
        let ok = GraphWorldConfig::default();
        assert!(ok.validate().is_ok());
        for bad in [
            GraphWorldConfig {
                nodes: 0,
                ..ok.clone()
            },
            GraphWorldConfig { k: 0, ..ok.clone() },
            GraphWorldConfig {
                k: 128,
                ..ok.clone()
            },
            GraphWorldConfig {
                extent: 0.0,
                ..ok.clone()
            },
            GraphWorldConfig {
                extent: f32::NAN,
                ..ok.clone()
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
        let e = GraphWorldConfig { k: 200, ..ok }
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("--k") && e.contains("200"), "{e}");
    }
}
