//! The JSON graph interchange format, for one graph:
//!
//! ```json
//! {"positions": [[x, y], …], "edges": [[src, dst], …], "goal": i, "obstacles": [i, …],
//!  "labels": [[dx, dy] or null, …]}
//! ```
//!
//! `labels` is optional: one entry per node, `null` where the expert has no action (goal,
//! obstacles, unreachable nodes). Self-loops appear in `edges` as in the dataset.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, GraphError, Result};
use crate::graph::{Graph, obstacle_mask};
use crate::sample::Sample;

/// A graph as it appears in JSON.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphJson {
    /// Node positions.
    pub positions: Vec<[f64; 2]>,
    /// Directed edges `[src, dst]`.
    pub edges: Vec<[i64; 2]>,
    /// Goal node.
    pub goal: i64,
    /// Obstacle nodes.
    pub obstacles: Vec<i64>,
    /// Expert displacement per node, if known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<Vec<Option<[f64; 2]>>>,
}

impl GraphJson {
    /// The JSON form of a sample, with its expert labels.
    pub fn from_sample(sample: &Sample) -> Self {
        let g = sample.graph();
        let mut json = Self::from_graph(g);
        json.labels = Some(
            (0..g.num_nodes())
                .map(|i| sample.label(i).map(|d| [d[0] as f64, d[1] as f64]))
                .collect(),
        );
        json
    }

    /// The JSON form of a graph, without labels.
    pub fn from_graph(g: &Graph) -> Self {
        Self {
            positions: g
                .positions()
                .iter()
                .map(|p| [p[0] as f64, p[1] as f64])
                .collect(),
            edges: g
                .edges()
                .iter()
                .map(|e| [e[0] as i64, e[1] as i64])
                .collect(),
            goal: g.goal() as i64,
            obstacles: (0..g.num_nodes())
                .filter(|&i| g.is_obstacle(i))
                .map(|i| i as i64)
                .collect(),
            labels: None,
        }
    }

    /// Validates and converts to a [`Graph`] (positions are stored as f32).
    ///
    /// # Errors
    /// A [`GraphError`] naming the field.
    pub fn to_graph(&self) -> Result<Graph, GraphError> {
        let n = self.positions.len();
        let positions: Vec<[f32; 2]> = self
            .positions
            .iter()
            .map(|p| [p[0] as f32, p[1] as f32])
            .collect();
        let mut edges = Vec::with_capacity(self.edges.len());
        for (edge, e) in self.edges.iter().enumerate() {
            let in_range = |x: i64| x >= 0 && (x as u64) < n as u64;
            if !in_range(e[0]) || !in_range(e[1]) {
                return Err(GraphError::EdgeOutOfRange {
                    edge,
                    src: e[0],
                    dst: e[1],
                    nodes: n,
                });
            }
            edges.push([e[0] as u32, e[1] as u32]);
        }
        if n == 0 {
            return Err(GraphError::Empty);
        }
        if self.goal < 0 || self.goal as u64 >= n as u64 {
            return Err(GraphError::GoalOutOfRange {
                goal: self.goal,
                nodes: n,
            });
        }
        let obstacles = obstacle_mask(n, &self.obstacles)?;
        if let Some(labels) = &self.labels
            && labels.len() != n
        {
            return Err(GraphError::LengthMismatch {
                field: "labels",
                nodes: n,
                found: labels.len(),
            });
        }
        Graph::new(positions, edges, self.goal as u32, obstacles)
    }

    /// The graph with the expert's values (symmetric obstacle rule) and, as moves, the
    /// file's `labels` when present (each must be the displacement of an edge from its node,
    /// within 1e-4), else the expert's own moves.
    ///
    /// # Errors
    /// A [`GraphError`] for an invalid graph; [`Error::Mismatch`] naming `labels[i]` when a
    /// label is not an edge displacement.
    pub fn to_sample(&self) -> Result<Sample> {
        let graph = self.to_graph()?;
        let mut rng = crate::seed::stream(0, crate::seed::Purpose::Import, 0, 0);
        let expert = crate::expert::solve(&graph, crate::expert::ObstacleRule::Symmetric, &mut rng);
        let sample = Sample::from_expert(graph, &expert, f32::NEG_INFINITY);
        let Some(labels) = &self.labels else {
            return Ok(sample);
        };
        let g = sample.graph();
        let mut next = Vec::with_capacity(labels.len());
        for (i, label) in labels.iter().enumerate() {
            next.push(match label {
                None => None,
                Some(d) => {
                    let j = g.successors(i).filter(|&j| j != i).find(|&j| {
                        let e = g.displacement(i, j);
                        (e[0] as f64 - d[0]).abs() <= 1e-4 && (e[1] as f64 - d[1]).abs() <= 1e-4
                    });
                    Some(j.ok_or_else(|| {
                        Error::Mismatch(format!(
                            "field `labels[{i}]`: expected the displacement of an edge from node {i}, found [{}, {}]",
                            d[0], d[1]
                        ))
                    })? as u32)
                }
            });
        }
        let (graph, values) = (g.clone(), sample.values().to_vec());
        Sample::new(graph, values, next)
    }

    /// Reads and validates a JSON graph file.
    ///
    /// # Errors
    /// [`Error::File`] naming the file and the field.
    pub fn read(path: &Path) -> Result<(Self, Graph)> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::file(path, format!("cannot read: {e}")))?;
        let json: Self = serde_json::from_str(&text).map_err(|e| {
            Error::file(path, format!("expected a JSON graph {{\"positions\", \"edges\", \"goal\", \"obstacles\"[, \"labels\"]}}: {e}"))
        })?;
        let graph = json
            .to_graph()
            .map_err(|e| Error::file(path, e.to_string()))?;
        Ok((json, graph))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Graph, String> {
        let j: GraphJson = serde_json::from_str(s).map_err(|e| e.to_string())?;
        j.to_graph().map_err(|e| e.to_string())
    }

    #[test]
    fn valid_and_invalid_json_graphs() {
        let ok = r#"{"positions": [[0,0],[0,1]], "edges": [[0,1],[1,0],[0,0],[1,1]], "goal": 1, "obstacles": []}"#;
        let g = parse(ok).unwrap();
        assert_eq!(g.num_edges(), 4);
        let cases = [
            (
                r#"{"positions": [], "edges": [], "goal": 0, "obstacles": []}"#,
                "empty graph",
            ),
            (
                r#"{"positions": [[0,0]], "edges": [[0,3]], "goal": 0, "obstacles": []}"#,
                "edges[0]",
            ),
            (
                r#"{"positions": [[0,0]], "edges": [[-1,0]], "goal": 0, "obstacles": []}"#,
                "edges[0]",
            ),
            (
                r#"{"positions": [[0,0],[1,1]], "edges": [[0,1],[0,1]], "goal": 0, "obstacles": []}"#,
                "twice",
            ),
            (
                r#"{"positions": [[0,0],[1,1]], "edges": [], "goal": 1, "obstacles": [1]}"#,
                "obstacle",
            ),
            (
                r#"{"positions": [[0,0],[1,1]], "edges": [], "goal": 5, "obstacles": []}"#,
                "goal",
            ),
            (
                r#"{"positions": [[0,0],[1,1]], "edges": [], "goal": 0, "obstacles": [9]}"#,
                "obstacles[0]",
            ),
            (
                r#"{"positions": [[1e39,0],[1,1]], "edges": [], "goal": 0, "obstacles": []}"#,
                "positions[0]",
            ),
            (
                r#"{"positions": [[0,0]], "edges": [], "goal": 0, "obstacles": [], "labels": []}"#,
                "labels",
            ),
            (
                r#"{"positions": [[0,0]], "edges": [], "goal": 0}"#,
                "obstacles",
            ),
            (
                r#"{"positions": [[0,0]], "edges": [], "goal": 0, "obstacles": [], "extra": 1}"#,
                "extra",
            ),
        ];
        let bad_label = r#"{"positions": [[0,0],[0,1]], "edges": [[0,1],[1,0]], "goal": 1, "obstacles": [], "labels": [[1,1], null]}"#;
        let j: GraphJson = serde_json::from_str(bad_label).unwrap();
        assert!(j.to_sample().unwrap_err().to_string().contains("labels[0]"));
        for (text, needle) in cases {
            let e = parse(text).unwrap_err();
            assert!(e.contains(needle), "{text}: {e}");
        }
    }
}
