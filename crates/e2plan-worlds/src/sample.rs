//! One labelled planning problem: a graph with the expert's values and next moves.

use crate::error::{Error, Result};
use crate::expert::ExpertSolution;
use crate::graph::Graph;
use crate::grid::GridAction;
use crate::views::{CellViews, NodeViews};
use std::sync::Arc;

/// A graph with the expert's answer. Node `i` is *reachable* when it is the goal or has an
/// expert move; for reachable nodes `values[i] = −(shortest path length)`; elsewhere it holds
/// the world's sentinel (`−m²` on grids, `−∞` on Graph World).
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    graph: Graph,
    values: Vec<f32>,
    next: Vec<Option<u32>>,
    /// The camera views of the nodes, once a views file is attached
    /// ([`crate::views::Views::attach`]); shared, so cloning a sample does not copy images.
    views: Option<Arc<NodeViews>>,
    /// For a graph discretised onto a grid (this sample's nodes are its cells), the views
    /// each cell sees ([`crate::discretise::discretise`]).
    cell_views: Option<Arc<CellViews>>,
}

impl Sample {
    /// A sample from the expert's solution; unreachable nodes and obstacles get `sentinel`.
    pub fn from_expert(graph: Graph, solution: &ExpertSolution, sentinel: f32) -> Self {
        let goal = graph.goal();
        let values = (0..graph.num_nodes())
            .map(|i| {
                if i == goal || solution.next[i].is_some() {
                    -(solution.distance[i] as f32)
                } else {
                    sentinel
                }
            })
            .collect();
        Self {
            graph,
            values,
            next: solution.next.clone(),
            views: None,
            cell_views: None,
        }
    }

    /// A sample from stored parts.
    ///
    /// # Errors
    /// [`Error::Mismatch`] when the arrays are not one per node, a move is not along an edge,
    /// or the goal or an obstacle has a move. (A move *onto* an obstacle is allowed: the
    /// paper-asymmetric expert makes such moves.)
    pub fn new(graph: Graph, values: Vec<f32>, next: Vec<Option<u32>>) -> Result<Self> {
        let n = graph.num_nodes();
        if values.len() != n || next.len() != n {
            return Err(Error::Mismatch(format!(
                "expected values and moves for {n} nodes, found {} and {}",
                values.len(),
                next.len()
            )));
        }
        if let Some(i) = values
            .iter()
            .position(|v| v.is_nan() || *v == f32::INFINITY)
        {
            return Err(Error::Mismatch(format!(
                "expected values that are finite or −∞ (unreachable), found {} at node {i}",
                values[i]
            )));
        }
        for (i, nx) in next.iter().enumerate() {
            if let Some(j) = *nx {
                let j = j as usize;
                if i == graph.goal() || graph.is_obstacle(i) {
                    return Err(Error::Mismatch(format!(
                        "node {i} is the goal or an obstacle but has an expert move"
                    )));
                }
                if j == i || !graph.successors(i).any(|s| s == j) {
                    return Err(Error::Mismatch(format!(
                        "the expert move of node {i} leads to {j}, which is not a neighbour"
                    )));
                }
            }
        }
        Ok(Self {
            graph,
            values,
            next,
            views: None,
            cell_views: None,
        })
    }

    /// The sample with the camera views of its nodes.
    ///
    /// # Errors
    /// As [`Sample::set_views`].
    pub fn with_views(mut self, views: Arc<NodeViews>) -> Result<Self> {
        self.set_views(views)?;
        Ok(self)
    }

    /// Attaches the camera views of the nodes.
    ///
    /// # Errors
    /// [`Error::Mismatch`] unless `views` has one row per node and images exactly for the
    /// free nodes (obstacles are walls, which no camera stands in), or when the nodes are the
    /// cells of a discretised graph that carry their own [`CellViews`].
    pub fn set_views(&mut self, views: Arc<NodeViews>) -> Result<()> {
        if self.cell_views.is_some() {
            return Err(Error::Mismatch(
                "expected a sample without its cells' views (a discretised graph's), found them: nodes see views as nodes or as cells, not both".into(),
            ));
        }
        let g = &self.graph;
        if views.rows().len() != g.num_nodes() {
            return Err(Error::Mismatch(format!(
                "expected views for {} nodes, found {}",
                g.num_nodes(),
                views.rows().len()
            )));
        }
        if let Some(i) = (0..g.num_nodes()).find(|&i| views.rows()[i].is_some() == g.is_obstacle(i))
        {
            return Err(Error::Mismatch(format!(
                "expected images exactly for the free nodes, but node {i} ({}) {}",
                if g.is_obstacle(i) {
                    "an obstacle"
                } else {
                    "free"
                },
                if g.is_obstacle(i) {
                    "has them"
                } else {
                    "has none"
                }
            )));
        }
        self.views = Some(views);
        Ok(())
    }

    /// The camera views of the nodes, if attached.
    pub fn views(&self) -> Option<&NodeViews> {
        self.views.as_deref()
    }

    /// The camera views of the nodes as shared, to hand on without copying the images.
    pub(crate) fn shared_views(&self) -> Option<&Arc<NodeViews>> {
        self.views.as_ref()
    }

    /// The sample with the views its nodes see as cells of a discretised graph.
    ///
    /// # Errors
    /// [`Error::Mismatch`] unless there is one cell per node, or when the sample carries
    /// views of its own nodes.
    pub fn with_cell_views(mut self, cells: Arc<CellViews>) -> Result<Self> {
        if cells.cells() != self.graph.num_nodes() || self.views.is_some() {
            return Err(Error::Mismatch(format!(
                "expected the views of {} cells of a sample without views of its own, found {} cells{}",
                self.graph.num_nodes(),
                cells.cells(),
                if self.views.is_some() {
                    " beside its own views"
                } else {
                    ""
                }
            )));
        }
        self.cell_views = Some(cells);
        Ok(self)
    }

    /// The views the nodes see as cells of a discretised graph, if attached.
    pub fn cell_views(&self) -> Option<&CellViews> {
        self.cell_views.as_deref()
    }

    /// Whether node `i` was seen by a camera: it has views of its own, or as a cell of a
    /// discretised graph it holds a rendered node.
    pub fn is_seen(&self, i: usize) -> bool {
        self.views.as_ref().is_some_and(|v| v.rows()[i].is_some())
            || self
                .cell_views
                .as_ref()
                .is_some_and(|c| !c.members(i).is_empty())
    }

    /// The sample for a rollout that ignores walls (`e2plan eval --rollout-walls ignore`,
    /// the authors' release's behaviour, for comparison only): obstacle nodes can be entered;
    /// the edges, the expert's values and moves, and so the starts and the optimal lengths,
    /// are the sample's own.
    pub fn with_walls_ignored(&self) -> Self {
        Self {
            graph: self.graph.without_obstacles(),
            ..self.clone()
        }
    }

    /// The same sample with its nodes renumbered ([`Graph::relabelled`]): new node `k` is
    /// old node `order[k]`; values and expert moves follow. `None` for a sample that carries
    /// camera views (their rows are the old nodes').
    ///
    /// # Panics
    /// If `order` is not a permutation of the nodes.
    pub fn relabelled(&self, order: &[u32]) -> Option<Self> {
        if self.views.is_some() || self.cell_views.is_some() {
            return None;
        }
        let new_of = crate::graph::inverse_permutation(order, self.graph.num_nodes());
        Some(Self {
            graph: self.graph.relabelled_by(order, &new_of),
            values: order.iter().map(|&k| self.values[k as usize]).collect(),
            next: (order.iter())
                .map(|&k| self.next[k as usize].map(|j| new_of[j as usize]))
                .collect(),
            views: None,
            cell_views: None,
        })
    }

    /// The graph.
    pub fn graph(&self) -> &Graph {
        &self.graph
    }

    /// Values per node.
    pub fn values(&self) -> &[f32] {
        &self.values
    }

    /// The expert's next node per node.
    pub fn next(&self) -> &[Option<u32>] {
        &self.next
    }

    /// Whether the expert can reach the goal from `i`.
    pub fn is_reachable(&self, i: usize) -> bool {
        i == self.graph.goal() || self.next[i].is_some()
    }

    /// Shortest path length from `i`, if reachable.
    pub fn distance(&self, i: usize) -> Option<f64> {
        self.is_reachable(i).then(|| -(self.values[i] as f64))
    }

    /// The expert's displacement label `p_next − p_i` (the continuous action).
    pub fn label(&self, i: usize) -> Option<[f32; 2]> {
        self.next[i].map(|j| self.graph.displacement(i, j as usize))
    }

    /// The expert's discrete action, when the move is one grid step.
    pub fn grid_action(&self, i: usize) -> Option<GridAction> {
        let d = self.label(i)?;
        GridAction::from_delta(d[0].round() as i64, d[1].round() as i64)
    }

    /// Start nodes for the rollout metric: free, reachable, not the goal.
    pub fn valid_starts(&self) -> Vec<usize> {
        (0..self.graph.num_nodes())
            .filter(|&i| self.next[i].is_some())
            .collect()
    }

    /// Fraction of free nodes from which the goal is reachable (the goal included).
    pub fn reachable_fraction(&self) -> f64 {
        let free = self.graph.num_nodes() - self.graph.num_obstacles();
        let reach = (0..self.graph.num_nodes())
            .filter(|&i| self.is_reachable(i))
            .count();
        reach as f64 / free as f64
    }
}
