//! Geometric graphs in the plane: node positions, directed edges, one goal, obstacle flags.
//!
//! An agent standing at node `i` may move to `j` when the edge `(i, j)` exists
//! (`[src, dst]`); messages in the planners flow `j → i` along the same edges. The kNN
//! graphs of Graph World and the 4-neighbour grids are undirected (both directions stored)
//! and carry a self-loop per node.
//!
//! ```text
//!   0 ── 1        positions: [[0,0],[0,1],[1,0]]
//!   │             edges: [0,0] [0,1] [0,2] [1,0] [1,1] [2,0] [2,2]
//!   2             goal: 1, obstacles: none
//! ```

use crate::error::GraphError;

/// The largest coordinate a position may have. Planners compute differences, squares and
/// sums of positions in float32; beyond this they overflow or lose every digit of a
/// neighbour's offset, so such a graph is refused rather than planned as garbage (translate
/// or scale it first: the relative-position planners do not depend on where the origin is).
pub const MAX_COORDINATE: f32 = 1e6;

/// A validated geometric graph. Edges are sorted by `(src, dst)` and unique.
#[derive(Clone, Debug, PartialEq)]
pub struct Graph {
    positions: Vec<[f32; 2]>,
    edges: Vec<[u32; 2]>,
    offsets: Vec<u32>,
    goal: u32,
    obstacles: Vec<bool>,
}

impl Graph {
    /// Builds and validates a graph; the edge list is sorted.
    ///
    /// # Errors
    /// A [`GraphError`] naming the field: empty graph, non-finite position, edge index out of
    /// range, duplicate edge, goal out of range or on an obstacle, wrong obstacle length.
    pub fn new(
        positions: Vec<[f32; 2]>,
        mut edges: Vec<[u32; 2]>,
        goal: u32,
        obstacles: Vec<bool>,
    ) -> Result<Self, GraphError> {
        let n = positions.len();
        if n == 0 {
            return Err(GraphError::Empty);
        }
        if n > u32::MAX as usize {
            return Err(GraphError::TooManyNodes { found: n });
        }
        for (node, p) in positions.iter().enumerate() {
            let within = |x: f32| x.is_finite() && x.abs() <= MAX_COORDINATE;
            if !within(p[0]) || !within(p[1]) {
                return Err(GraphError::NonFinitePosition {
                    node,
                    x: p[0] as f64,
                    y: p[1] as f64,
                });
            }
        }
        for (edge, e) in edges.iter().enumerate() {
            if e[0] as usize >= n || e[1] as usize >= n {
                return Err(GraphError::EdgeOutOfRange {
                    edge,
                    src: e[0] as i64,
                    dst: e[1] as i64,
                    nodes: n,
                });
            }
        }
        if obstacles.len() != n {
            return Err(GraphError::LengthMismatch {
                field: "obstacles",
                nodes: n,
                found: obstacles.len(),
            });
        }
        if goal as usize >= n {
            return Err(GraphError::GoalOutOfRange {
                goal: goal as i64,
                nodes: n,
            });
        }
        if obstacles[goal as usize] {
            return Err(GraphError::GoalOnObstacle {
                goal: goal as usize,
            });
        }
        if !edges.is_sorted() {
            edges.sort_unstable();
        }
        if let Some(w) = edges.windows(2).find(|w| w[0] == w[1]) {
            return Err(GraphError::DuplicateEdge {
                src: w[0][0],
                dst: w[0][1],
            });
        }
        let mut offsets = vec![0u32; n + 1];
        for e in &edges {
            offsets[e[0] as usize + 1] += 1;
        }
        for i in 0..n {
            offsets[i + 1] += offsets[i];
        }
        Ok(Self {
            positions,
            edges,
            offsets,
            goal,
            obstacles,
        })
    }

    /// Number of nodes `N`.
    pub fn num_nodes(&self) -> usize {
        self.positions.len()
    }

    /// Number of directed edges `E` (self-loops included).
    pub fn num_edges(&self) -> usize {
        self.edges.len()
    }

    /// Node positions.
    ///
    /// # Shapes
    /// - returns: `[num_nodes][2]`
    pub fn positions(&self) -> &[[f32; 2]] {
        &self.positions
    }

    /// Directed edges `[src, dst]`, sorted.
    ///
    /// # Shapes
    /// - returns: `[num_edges][2]`
    pub fn edges(&self) -> &[[u32; 2]] {
        &self.edges
    }

    /// The goal node.
    pub fn goal(&self) -> usize {
        self.goal as usize
    }

    /// Obstacle flags, one per node.
    pub fn obstacles(&self) -> &[bool] {
        &self.obstacles
    }

    /// Whether node `i` is an obstacle.
    pub fn is_obstacle(&self, i: usize) -> bool {
        self.obstacles[i]
    }

    /// The same graph with no obstacle: every node can be entered (the edges are kept).
    pub fn without_obstacles(&self) -> Graph {
        Graph {
            obstacles: vec![false; self.obstacles.len()],
            ..self.clone()
        }
    }

    /// The nodes `j` with an edge `(i, j)`, ascending (the self-loop included if present).
    pub fn successors(&self, i: usize) -> impl ExactSizeIterator<Item = usize> + '_ {
        let (a, b) = (self.offsets[i] as usize, self.offsets[i + 1] as usize);
        self.edges[a..b].iter().map(|e| e[1] as usize)
    }

    /// The displacement `p_j − p_i`.
    pub fn displacement(&self, i: usize, j: usize) -> [f32; 2] {
        let (a, b) = (self.positions[i], self.positions[j]);
        [b[0] - a[0], b[1] - a[1]]
    }

    /// The Euclidean length of the edge `i → j`, computed in f64 from the stored positions.
    pub fn edge_length(&self, i: usize, j: usize) -> f64 {
        let (a, b) = (self.positions[i], self.positions[j]);
        let dx = b[0] as f64 - a[0] as f64;
        let dy = b[1] as f64 - a[1] as f64;
        (dx * dx + dy * dy).sqrt()
    }

    /// The number of obstacle nodes.
    pub fn num_obstacles(&self) -> usize {
        self.obstacles.iter().filter(|&&o| o).count()
    }

    /// The same graph with its nodes renumbered: new node `k` is old node `order[k]`
    /// (positions, obstacle flags, the goal and both ends of every edge follow; the edges are
    /// sorted again).
    ///
    /// # Panics
    /// If `order` is not a permutation of the nodes.
    pub fn relabelled(&self, order: &[u32]) -> Graph {
        self.relabelled_by(order, &inverse_permutation(order, self.num_nodes()))
    }

    /// [`Graph::relabelled`] with the inverse of `order` at hand (`new_of[order[k]] = k`).
    pub(crate) fn relabelled_by(&self, order: &[u32], new_of: &[u32]) -> Graph {
        let mut edges: Vec<[u32; 2]> = (self.edges.iter())
            .map(|e| [new_of[e[0] as usize], new_of[e[1] as usize]])
            .collect();
        edges.sort_unstable();
        let pick = |k: &u32| *k as usize;
        Graph::new(
            order.iter().map(|k| self.positions[pick(k)]).collect(),
            edges,
            new_of[self.goal()],
            order.iter().map(|k| self.obstacles[pick(k)]).collect(),
        )
        .expect("a renumbered valid graph is valid")
    }
}

/// The inverse of the permutation `order` of `0..n`: `inverse[order[k]] = k`.
///
/// # Panics
/// If `order` is not a permutation of `0..n`.
pub fn inverse_permutation(order: &[u32], n: usize) -> Vec<u32> {
    assert_eq!(order.len(), n, "expected a permutation of {n} nodes");
    let mut inverse = vec![u32::MAX; n];
    for (k, &old) in order.iter().enumerate() {
        let slot = &mut inverse[old as usize];
        assert_eq!(*slot, u32::MAX, "node {old} appears twice in the order");
        *slot = k as u32;
    }
    inverse
}

/// An order of the nodes in which near positions get near numbers: the nodes sorted by the
/// Morton (Z-order) code of their positions, each coordinate quantised to 16 bits over the
/// bounding box (ties kept in index order). On a large graph a planner that gathers each
/// node's neighbours' rows then finds them close in memory, mostly in cache, instead of
/// anywhere in a table of tens of MB.
pub fn locality_order(positions: &[[f32; 2]]) -> Vec<u32> {
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for p in positions {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    // Interleaves the bits of x (even bits) and y (odd bits).
    let spread = |v: u32| {
        let mut v = u64::from(v & 0xffff);
        v = (v | (v << 8)) & 0x00ff_00ff;
        v = (v | (v << 4)) & 0x0f0f_0f0f;
        v = (v | (v << 2)) & 0x3333_3333;
        (v | (v << 1)) & 0x5555_5555
    };
    let code = |p: &[f32; 2]| {
        let q = |a: usize| {
            let span = f64::from(hi[a]) - f64::from(lo[a]);
            let t = if span > 0.0 {
                (f64::from(p[a]) - f64::from(lo[a])) / span
            } else {
                0.0
            };
            (t * 65_535.0).round() as u32
        };
        spread(q(0)) | (spread(q(1)) << 1)
    };
    let codes: Vec<u64> = positions.iter().map(code).collect();
    let mut order: Vec<u32> = (0..positions.len() as u32).collect();
    order.sort_by_key(|&k| codes[k as usize]);
    order
}

/// Turns a list of obstacle node indices into per-node flags.
///
/// # Errors
/// [`GraphError::ObstacleOutOfRange`] or [`GraphError::DuplicateObstacle`].
pub fn obstacle_mask(num_nodes: usize, indices: &[i64]) -> Result<Vec<bool>, GraphError> {
    let mut mask = vec![false; num_nodes];
    for (index, &node) in indices.iter().enumerate() {
        if node < 0 || node as usize >= num_nodes {
            return Err(GraphError::ObstacleOutOfRange {
                index,
                node,
                nodes: num_nodes,
            });
        }
        if std::mem::replace(&mut mask[node as usize], true) {
            return Err(GraphError::DuplicateObstacle {
                node: node as usize,
            });
        }
    }
    Ok(mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn triangle() -> Graph {
        Graph::new(
            vec![[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]],
            vec![[2, 2], [0, 1], [0, 0], [1, 0], [0, 2], [2, 0], [1, 1]],
            1,
            vec![false; 3],
        )
        .unwrap()
    }

    #[test]
    fn edges_are_sorted_and_indexed() {
        let g = triangle();
        assert_eq!(g.num_edges(), 7);
        assert_eq!(g.successors(0).collect::<Vec<_>>(), [0, 1, 2]);
        assert_eq!(g.successors(1).collect::<Vec<_>>(), [0, 1]);
        assert_eq!(g.successors(2).collect::<Vec<_>>(), [0, 2]);
        assert_eq!(g.displacement(0, 1), [0.0, 1.0]);
        assert!((g.edge_length(1, 2) - 2f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn relabelling_moves_every_field_with_its_node() {
        let g = Graph::new(
            vec![[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]],
            vec![[0, 1], [1, 0], [1, 2], [2, 2]],
            1,
            vec![false, false, true],
        )
        .unwrap();
        let order = [2, 0, 1]; // new 0 = old 2, new 1 = old 0, new 2 = old 1
        let r = g.relabelled(&order);
        assert_eq!(r.positions(), [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]]);
        assert_eq!(r.obstacles(), [true, false, false]);
        assert_eq!(r.goal(), 2);
        assert_eq!(r.edges(), [[0, 0], [1, 2], [2, 0], [2, 1]]);
        assert_eq!(r.relabelled(&inverse_permutation(&order, 3)), g);
    }

    #[test]
    #[should_panic(expected = "appears twice")]
    fn relabelling_needs_a_permutation() {
        triangle().relabelled(&[0, 0, 1]);
    }

    /// The order is a permutation, the same for the same positions, puts each quadrant's
    /// points together, and keeps a kNN graph's edges far shorter in index than random
    /// numbering does.
    #[test]
    fn the_locality_order_numbers_near_points_near() {
        let quadrants = [
            [0.9, 0.9],
            [0.1, 0.1],
            [0.9, 0.1],
            [0.1, 0.9],
            [0.2, 0.2],
            [0.8, 0.8],
        ];
        let order = locality_order(&quadrants);
        assert_eq!(order, [1, 4, 2, 3, 5, 0]);
        assert_eq!(
            locality_order(&[[3.0, 3.0], [3.0, 3.0]]),
            [0, 1],
            "ties keep the index order"
        );
        assert_eq!(locality_order(&[]), Vec::<u32>::new());
        // A 64 × 64 lattice numbered in a scrambled order, each point joined to its right
        // and upper neighbours.
        let side = 64u32;
        let scramble = |i: u32| i.wrapping_mul(2_654_435_761) % (side * side); // odd: a bijection
        let mut positions = vec![[0.0f32; 2]; (side * side) as usize];
        for x in 0..side {
            for y in 0..side {
                positions[scramble(x * side + y) as usize] = [x as f32, y as f32];
            }
        }
        let order = locality_order(&positions);
        let new_of = inverse_permutation(&order, positions.len());
        let span = |label: &dyn Fn(u32) -> u32| {
            let mut total = 0u64;
            for x in 0..side - 1 {
                for y in 0..side - 1 {
                    let a = label(scramble(x * side + y));
                    for b in [
                        label(scramble((x + 1) * side + y)),
                        label(scramble(x * side + y + 1)),
                    ] {
                        total += u64::from(a.abs_diff(b));
                    }
                }
            }
            total as f64 / (2 * (side - 1) * (side - 1)) as f64
        };
        let (scrambled, local) = (span(&|i| i), span(&|i| new_of[i as usize]));
        assert!(
            local * 20.0 < scrambled,
            "mean index span {local} against {scrambled}"
        );
    }

    #[test]
    fn invalid_graphs_name_the_field() {
        let p = vec![[0.0, 0.0], [1.0, 0.0]];
        let e = Graph::new(vec![], vec![], 0, vec![]).unwrap_err();
        assert_eq!(e, GraphError::Empty);
        let e =
            Graph::new(vec![[f32::NAN, 0.0], [1.0, 0.0]], vec![], 0, vec![false; 2]).unwrap_err();
        assert!(e.to_string().contains("positions[0]"), "{e}");
        let e = Graph::new(p.clone(), vec![[0, 5]], 0, vec![false; 2]).unwrap_err();
        assert!(
            e.to_string().contains("edges[0]") && e.to_string().contains("0..2"),
            "{e}"
        );
        let e = Graph::new(p.clone(), vec![[0, 1], [0, 1]], 0, vec![false; 2]).unwrap_err();
        assert!(matches!(e, GraphError::DuplicateEdge { src: 0, dst: 1 }));
        let e = Graph::new(p.clone(), vec![], 2, vec![false; 2]).unwrap_err();
        assert!(e.to_string().contains("goal"), "{e}");
        let e = Graph::new(p.clone(), vec![], 1, vec![false, true]).unwrap_err();
        assert!(matches!(e, GraphError::GoalOnObstacle { goal: 1 }));
        let e = Graph::new(p, vec![], 1, vec![false]).unwrap_err();
        assert!(matches!(e, GraphError::LengthMismatch { .. }));
    }

    #[test]
    fn obstacle_masks() {
        assert_eq!(obstacle_mask(3, &[2, 0]).unwrap(), [true, false, true]);
        assert!(matches!(
            obstacle_mask(3, &[3]),
            Err(GraphError::ObstacleOutOfRange { .. })
        ));
        assert!(matches!(
            obstacle_mask(3, &[-1]),
            Err(GraphError::ObstacleOutOfRange { .. })
        ));
        assert!(matches!(
            obstacle_mask(3, &[1, 1]),
            Err(GraphError::DuplicateObstacle { node: 1 })
        ));
    }
}
