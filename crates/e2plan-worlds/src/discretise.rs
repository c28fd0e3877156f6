//! Grid baselines on graphs (`docs/worlds.md`): a graph is discretised onto an `m×m` grid, a grid
//! planner is trained on the grid expert, and its grid policy is read back on the graph.
//!
//! - Cell of a node: `(floor(p₀), floor(p₁))`, clamped into the grid (positions lie in
//!   `[0, S)²` with `m = S`).
//! - A cell is a wall when any obstacle node falls in it — except the goal node's cell, which
//!   is the grid's goal and always free.
//! - The grid expert is the Dijkstra expert on the 4-neighbour grid graph (walls impassable).
//! - On the graph, each node takes the unit vector of its cell's grid action.

use rand::Rng;

use crate::expert::{ObstacleRule, solve};
use crate::grid::grid_graph;
use crate::metric::ActionField;
use crate::sample::Sample;

/// The grid cell `(row, col)` of a position.
pub fn cell_of(p: [f32; 2], m: usize) -> (usize, usize) {
    let clamp = |x: f32| {
        if x.is_finite() && x > 0.0 {
            (x.floor() as usize).min(m - 1)
        } else {
            0
        }
    };
    (clamp(p[0]), clamp(p[1]))
}

/// The graph discretised onto an `m×m` grid, labelled by the grid expert (`rng` breaks its
/// ties). The result is a Grid World sample: node `r·m + c` at `(r, c)`.
///
/// # Panics
/// If `m` is 0.
pub fn discretise(sample: &Sample, m: usize, rng: &mut impl Rng) -> Sample {
    assert!(m > 0, "the grid needs at least one cell");
    let g = sample.graph();
    let (gr, gc) = cell_of(g.positions()[g.goal()], m);
    let mut walls = vec![false; m * m];
    for (i, &p) in g.positions().iter().enumerate() {
        if g.is_obstacle(i) {
            let (r, c) = cell_of(p, m);
            walls[r * m + c] = true;
        }
    }
    walls[gr * m + gc] = false;
    let grid = grid_graph(m, walls, (gr, gc));
    let solution = solve(&grid, ObstacleRule::Symmetric, rng);
    Sample::from_expert(grid, &solution, -((m * m) as f32))
}

/// The grid policy `field` (one entry per cell of the `m×m` grid) read on the graph of
/// `sample`: every node moves along its cell's action vector.
pub fn grid_policy_on_graph(sample: &Sample, m: usize, field: &ActionField) -> ActionField {
    ActionField::Continuous(
        sample
            .graph()
            .positions()
            .iter()
            .map(|&p| {
                let (r, c) = cell_of(p, m);
                field.vector(r * m + c)
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::Graph;
    use crate::seed::{Purpose, stream};

    #[test]
    fn cells_walls_goal_and_policy() {
        // 3 nodes on a 3×3 grid: the goal at (0.5, 0.5), an obstacle in cell (1, 1), and a
        // free node at (2.9, 2.2); an obstacle sharing the goal's cell does not wall it.
        let g = Graph::new(
            vec![[0.5, 0.5], [1.2, 1.7], [2.9, 2.2], [0.1, 0.9]],
            vec![[0, 0], [1, 1], [2, 2], [3, 3], [0, 2], [2, 0]],
            0,
            vec![false, true, false, true],
        )
        .unwrap();
        let s = Sample::new(g, vec![0.0; 4], vec![None; 4]).unwrap();
        let grid = discretise(&s, 3, &mut stream(0, Purpose::Import, 0, 0));
        assert_eq!(grid.graph().num_nodes(), 9);
        assert_eq!(grid.graph().goal(), 0);
        let walls: Vec<usize> = (0..9).filter(|&i| grid.graph().is_obstacle(i)).collect();
        assert_eq!(walls, vec![4]);
        // Cell (2, 2) is 4 moves from the goal around nothing: its value is −4.
        assert_eq!(grid.values()[8], -4.0);
        assert_eq!(cell_of([3.5, -1.0], 3), (2, 0));
        assert_eq!(cell_of([f32::NAN, 2.0], 3), (0, 2));
        let field = ActionField::expert_discrete(&grid);
        let on_graph = grid_policy_on_graph(&s, 3, &field);
        // Node 2 sits in cell (2, 2), whose expert action is North or West (a tie).
        let v = on_graph.vector(2).unwrap();
        assert!(v == [-1.0, 0.0] || v == [0.0, -1.0], "{v:?}");
        assert_eq!(on_graph.vector(0), None); // the goal cell has no move
    }
}
