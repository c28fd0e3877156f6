//! A batch of graphs as tensors: nodes of all graphs concatenated, edges re-indexed.

use burn::tensor::{Device, Int, Tensor, TensorData};
use e2plan_worlds::Sample;

/// Graphs stacked into one disconnected graph.
///
/// # Shapes
/// - positions: `[num_nodes, 2]`
/// - features: `[num_nodes, 2]` (is_goal, is_obstacle)
/// - src, dst: `[num_edges]` (an edge carries a message `src → dst`)
/// - degree: `[num_nodes, 1]` (incoming edges per node, self-loops included)
/// - targets: `[num_nodes, 2]` expert displacement (0 where none)
/// - actions: `[num_nodes]` expert grid action 0..4 (0 where none)
/// - mask: `[num_nodes, 1]` 1 where the expert has a move (the loss ignores the rest:
///   the goal, obstacles and unreachable nodes)
pub struct GraphBatch {
    /// Node positions.
    pub positions: Tensor<2>,
    /// Node features.
    pub features: Tensor<2>,
    /// Message sources.
    pub src: Tensor<1, Int>,
    /// Message destinations.
    pub dst: Tensor<1, Int>,
    /// In-degree per node, as floats.
    pub degree: Tensor<2>,
    /// Continuous targets.
    pub targets: Tensor<2>,
    /// Discrete targets.
    pub actions: Tensor<1, Int>,
    /// Loss mask.
    pub mask: Tensor<2>,
    /// Number of labelled nodes (the mask's sum).
    pub num_labelled: usize,
    /// `node_offsets[g]..node_offsets[g+1]` are graph `g`'s nodes.
    pub node_offsets: Vec<usize>,
}

impl GraphBatch {
    /// Stacks samples. Messages flow along the reversed movement edges (`j → i` for the move
    /// `i → j`); the generated graphs are undirected, so this is the same edge set.
    pub fn new(samples: &[&Sample], device: &Device) -> Self {
        let mut positions = Vec::new();
        let mut features = Vec::new();
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        let (mut targets, mut actions, mut mask) = (Vec::new(), Vec::new(), Vec::new());
        let mut node_offsets = vec![0usize];
        for s in samples {
            let g = s.graph();
            let base = *node_offsets.last().expect("non-empty") as i64;
            positions.extend(g.positions().iter().flatten().copied());
            for i in 0..g.num_nodes() {
                features.push(if i == g.goal() { 1.0f32 } else { 0.0 });
                features.push(if g.is_obstacle(i) { 1.0f32 } else { 0.0 });
                let label = s.label(i);
                targets.extend(label.unwrap_or([0.0; 2]));
                actions.push(s.grid_action(i).map_or(0i64, |a| a as i64));
                mask.push(if label.is_some() { 1.0f32 } else { 0.0 });
            }
            for e in g.edges() {
                // Movement i → j; the value at j informs i, so the message is j → i.
                src.push(base + e[1] as i64);
                dst.push(base + e[0] as i64);
            }
            node_offsets.push(base as usize + g.num_nodes());
        }
        let n = *node_offsets.last().expect("non-empty");
        let mut degree = vec![0f32; n];
        for &d in &dst {
            degree[d as usize] += 1.0;
        }
        let e = src.len();
        let num_labelled = mask.iter().filter(|&&m| m > 0.0).count();
        Self {
            targets: Tensor::from_data(TensorData::new(targets, [n, 2]), device),
            actions: Tensor::from_data(TensorData::new(actions, [n]), device),
            mask: Tensor::from_data(TensorData::new(mask, [n, 1]), device),
            num_labelled,
            positions: Tensor::from_data(TensorData::new(positions, [n, 2]), device),
            features: Tensor::from_data(TensorData::new(features, [n, 2]), device),
            src: Tensor::from_data(TensorData::new(src, [e]), device),
            dst: Tensor::from_data(TensorData::new(dst, [e]), device),
            degree: Tensor::from_data(TensorData::new(degree, [n, 1]), device),
            node_offsets,
        }
    }

    /// Total nodes.
    pub fn num_nodes(&self) -> usize {
        *self.node_offsets.last().expect("non-empty")
    }

    /// Total edges.
    pub fn num_edges(&self) -> usize {
        self.src.dims()[0]
    }
}
