//! Grid baselines on graphs (`docs/worlds.md`): a graph is discretised onto an `m×m` grid, a grid
//! planner is trained on the grid expert, and its grid policy is read back on the graph.
//!
//! - Cell of a node: `(floor(p₀), floor(p₁))`, clamped into the grid (positions lie in
//!   `[0, S)²` with `m = S`).
//! - A cell is a wall when any obstacle node falls in it — except the goal node's cell, which
//!   is the grid's goal and always free.
//! - The grid expert is the Dijkstra expert on the 4-neighbour grid graph (walls impassable).
//! - On the graph, each node takes the unit vector of its cell's grid action.
//! - A graph with camera views (Miniworld-Graph) gives each cell the views of the rendered
//!   nodes in it ([`CellViews`]; none: the black image), which the grid mapper averages.

use std::sync::Arc;

use rand::Rng;

use crate::expert::{ObstacleRule, solve};
use crate::grid::grid_graph;
use crate::metric::ActionField;
use crate::sample::Sample;
use crate::views::CellViews;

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
/// ties). The result is a Grid World sample: node `r·m + c` at `(r, c)`, with the views of
/// its cells ([`cell_views`]) when the graph has views.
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
    let out = Sample::from_expert(grid, &solution, -((m * m) as f32));
    match cell_views(sample, m) {
        Some(cells) => out
            .with_cell_views(Arc::new(cells))
            .expect("one cell per node of a fresh grid sample"),
        None => out,
    }
}

/// The views each cell of the `m×m` discretisation of `sample` sees: the rows of the
/// rendered nodes that fall in it, in node order; `None` when the graph has no views.
///
/// # Panics
/// If `m` is 0.
pub fn cell_views(sample: &Sample, m: usize) -> Option<CellViews> {
    assert!(m > 0, "the grid needs at least one cell");
    let views = sample.shared_views()?;
    let mut members = vec![Vec::new(); m * m];
    for (&p, row) in sample.graph().positions().iter().zip(views.rows()) {
        if let Some(r) = *row {
            let (r_, c) = cell_of(p, m);
            members[r_ * m + c].push(r);
        }
    }
    Some(CellViews::new(Arc::clone(views), members).expect("each rendered node lies in one cell"))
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

    #[test]
    fn cells_see_the_views_of_their_rendered_nodes() {
        // Two free nodes share cell (0, 0), one sits in (2, 2); the obstacle in (1, 1) is
        // not rendered, and no node falls in the other cells.
        let g = Graph::new(
            vec![[0.5, 0.5], [1.2, 1.7], [2.9, 2.2], [0.1, 0.9]],
            vec![
                [0, 0],
                [1, 1],
                [2, 2],
                [3, 3],
                [0, 2],
                [2, 0],
                [0, 3],
                [3, 0],
            ],
            0,
            vec![false, true, false, false],
        )
        .unwrap();
        let rows = vec![Some(0), None, Some(1), Some(2)];
        let views = crate::views::NodeViews::features(1, 2, rows, vec![0.0; 6]).unwrap();
        let s = Sample::new(g, vec![0.0; 4], vec![None; 4])
            .unwrap()
            .with_views(Arc::new(views))
            .unwrap();
        let grid = discretise(&s, 3, &mut stream(0, Purpose::Import, 0, 0));
        let cells = grid.cell_views().expect("views are handed on");
        assert_eq!(cells.cells(), 9);
        assert_eq!(cells.members(0), &[0, 2]);
        assert_eq!(cells.members(8), &[1]);
        assert!((1..8).all(|c| cells.members(c).is_empty()));
        assert!(grid.is_seen(0) && grid.is_seen(8) && !grid.is_seen(4) && !grid.is_seen(1));
        assert!(grid.views().is_none());
        let own = Arc::new(s.views().unwrap().clone());
        assert!(
            grid.clone().with_views(own).is_err(),
            "cells or nodes, not both"
        );
        // Without views the grid has none either.
        let bare = Sample::new(s.graph().clone(), vec![0.0; 4], vec![None; 4]).unwrap();
        assert!(
            discretise(&bare, 3, &mut stream(0, Purpose::Import, 0, 0))
                .cell_views()
                .is_none()
        );
        // A row seen twice, or one that was not rendered, is refused.
        let v = Arc::new(s.views().unwrap().clone());
        assert!(CellViews::new(Arc::clone(&v), vec![vec![0], vec![0]]).is_err());
        assert!(CellViews::new(v, vec![vec![3]]).is_err());
    }
}
