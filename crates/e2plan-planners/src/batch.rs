//! A batch of graphs as tensors: nodes of all graphs concatenated, edges re-indexed, with the
//! same edges as a host-side index ([`EdgeIndex`]) for the kernels.

use std::sync::Arc;

use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};
use e2plan_worlds::{NodeViews, Sample, ViewData, ViewKind};
use serde::{Deserialize, Serialize};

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
/// - neighbourhood: `[num_nodes · max_degree]` the incoming edges of each node (edges are
///   sorted by destination), padded with the index `num_edges` (a padding row)
/// - gcn_norm: `[num_edges, 1]` `1 / sqrt(deg_i · deg_j)` (GCN's symmetric normalisation;
///   the self-loops are already edges)
/// - views: the camera images, when every sample carries them ([`BatchViews`])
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
    /// Padded incoming-edge lists (for max aggregation and per-node softmax).
    pub neighbourhood: Tensor<1, Int>,
    /// Largest in-degree.
    pub max_degree: usize,
    /// GCN edge weights.
    pub gcn_norm: Tensor<2>,
    /// The edges as host arrays (for the kernels).
    pub edges: Arc<EdgeIndex>,
    /// The nodes' camera views (the visual tasks), when every sample has them.
    pub views: Option<BatchViews>,
}

/// The camera views of a batch's nodes, for the image encoder (or, for precomputed
/// features, for the mapper directly).
///
/// # Shapes
/// - input: images `[rendered · K + 1, 3, H, W]` in `[0, 1]`, or features
///   `[rendered · K + 1, F]`: the `K` views of each rendered node of the batch, node by node,
///   then one black image (zero features)
/// - rows: `[members · K]` the image each camera of each member sees. A node's one member is
///   itself: its own views, or the black image for a node that was not rendered (a wall: one
///   image of "nothing", so that the encoder runs once per real view). A cell of a
///   discretised graph has as members the rendered nodes in it, or the black image alone.
/// - pool: for cells, which cell each member belongs to and `1 / members` per cell (the
///   mapper averages a cell's members); `None` when every node is its one member
pub struct BatchViews {
    /// The images or features.
    pub input: ViewInput,
    /// Per member and camera, its view's row in `input`.
    pub rows: Tensor<1, Int>,
    /// Cameras per node (counter-clockwise).
    pub cameras: usize,
    /// The target one-hot of every node `[num_nodes, T]`, when the samples name a target
    /// category (semantic level b).
    pub targets: Option<Tensor<2>>,
    /// How the members make up the cells of discretised graphs.
    pub pool: Option<Pool>,
}

/// The members of the cells of discretised graphs ([`BatchViews`]).
///
/// # Shapes
/// - cell: `[members]` the node (cell) of the batch each member belongs to
/// - scale: `[num_nodes, 1]` `1 / (members of the cell)`
pub struct Pool {
    /// The cell of each member.
    pub cell: Tensor<1, Int>,
    /// One over the members of each cell.
    pub scale: Tensor<2>,
}

impl Pool {
    /// The mean over each cell's members of `per_member` `[members, C]`: `[cells, C]`.
    pub fn mean(&self, per_member: Tensor<2>) -> Tensor<2> {
        let [cells, _] = self.scale.dims();
        let [_, c] = per_member.dims();
        Tensor::<2>::zeros([cells, c], &per_member.device()).select_assign(
            0,
            self.cell.clone(),
            per_member,
            IndexingUpdateOp::Add,
        ) * self.scale.clone()
    }
}

/// The views of a batch as the planner reads them.
pub enum ViewInput {
    /// Camera images, `[views, 3, H, W]`, for the image encoder.
    Images(Tensor<4>),
    /// Precomputed per-view features, `[views, F]`: the encoder is skipped.
    Features(Tensor<2>),
}

impl BatchViews {
    /// The views of `samples`, when all of them carry views of one kind and shape: of their
    /// own nodes, or all of them of the cells of discretised graphs.
    fn new(samples: &[&Sample], device: &Device) -> Option<Self> {
        let first = samples.first()?;
        let pooled = first.cell_views().is_some();
        fn of_sample(s: &Sample, pooled: bool) -> Option<&NodeViews> {
            match (s.views(), s.cell_views()) {
                (Some(v), None) if !pooled => Some(v),
                (None, Some(c)) if pooled => Some(c.views()),
                _ => None,
            }
        }
        let first = of_sample(first, pooled)?;
        let (cameras, kind) = (first.cameras(), first.kind());
        let k = cameras as i64;
        let mut bytes = Vec::new();
        let mut values = Vec::new();
        let (mut rows, mut cell, mut scale) = (Vec::new(), Vec::new(), Vec::new());
        let mut rendered = 0i64;
        let of = first.target().map_or(0, |t| t.of);
        let mut one_hot = Vec::new();
        let mut nodes = 0i64;
        for s in samples {
            let v = of_sample(s, pooled)?;
            if v.cameras() != cameras || v.kind() != kind || v.target().map_or(0, |t| t.of) != of {
                return None;
            }
            if let Some(t) = v.target() {
                let mut row = vec![0.0f32; of];
                row[t.index] = 1.0;
                for _ in 0..s.graph().num_nodes() {
                    one_hot.extend_from_slice(&row);
                }
            }
            match v.data() {
                ViewData::Bytes(b) => bytes.extend_from_slice(b),
                ViewData::Values(f) => values.extend_from_slice(f),
            }
            let mut member = |node: i64, r: Option<u32>| {
                match r {
                    Some(r) => rows.extend((0..k).map(|c| (rendered + i64::from(r)) * k + c)),
                    None => rows.extend(std::iter::repeat_n(-1, cameras)),
                }
                if pooled {
                    cell.push(node);
                }
            };
            match s.cell_views() {
                None => {
                    for &r in v.rows() {
                        member(nodes, r);
                        nodes += 1;
                    }
                }
                Some(c) => {
                    for i in 0..c.cells() {
                        let m = c.members(i);
                        if m.is_empty() {
                            member(nodes, None);
                        }
                        for &r in m {
                            member(nodes, Some(r));
                        }
                        scale.push(1.0 / m.len().max(1) as f32);
                        nodes += 1;
                    }
                }
            }
            rendered += v.rendered() as i64;
        }
        let black = rendered * k;
        for r in &mut rows {
            if *r < 0 {
                *r = black;
            }
        }
        let input = match kind {
            ViewKind::Images { height, width } => {
                bytes.extend(std::iter::repeat_n(0u8, height * width * 3));
                ViewInput::Images(crate::nn::pixels(
                    &bytes,
                    black as usize + 1,
                    height,
                    width,
                    device,
                ))
            }
            ViewKind::Features { width } => {
                values.extend(std::iter::repeat_n(0.0f32, width));
                ViewInput::Features(Tensor::from_data(
                    TensorData::new(values, [black as usize + 1, width]),
                    device,
                ))
            }
        };
        let nodes = nodes as usize;
        let targets =
            (of > 0).then(|| Tensor::from_data(TensorData::new(one_hot, [nodes, of]), device));
        let members = cell.len();
        let pool = pooled.then(|| Pool {
            cell: Tensor::from_data(TensorData::new(cell, [members]), device),
            scale: Tensor::from_data(TensorData::new(scale, [nodes, 1]), device),
        });
        let n = rows.len();
        Some(Self {
            input,
            rows: Tensor::from_data(TensorData::new(rows, [n]), device),
            cameras,
            targets,
            pool,
        })
    }
}

/// How messages arriving at a node are combined (the paper sums; `docs/planners.md`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Aggregation {
    /// `Σ_j m_ij` (the paper's choice).
    #[default]
    Sum,
    /// `Σ_j m_ij / deg_i`.
    Mean,
    /// `max_j m_ij` per channel; the gradient goes to the (first) maximising edge.
    Max,
}

impl GraphBatch {
    /// Stacks samples. Messages flow along the reversed movement edges (`j → i` for the move
    /// `i → j`; the generated graphs are undirected, so this is the same edge set), plus a
    /// self-loop for any node that lacks one.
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
            for i in 0..g.num_nodes() {
                // Movement i → j; the value at j informs i, so the message is j → i. A node
                // without a self-loop gets one for the messages (the generated worlds all
                // have them), so every node hears at least itself.
                if !g.successors(i).any(|j| j == i) {
                    src.push(base + i as i64);
                    dst.push(base + i as i64);
                }
                for j in g.successors(i) {
                    src.push(base + j as i64);
                    dst.push(base + i as i64);
                }
            }
            node_offsets.push(base as usize + g.num_nodes());
        }
        let n = *node_offsets.last().expect("non-empty");
        let mut degree = vec![0f32; n];
        for &d in &dst {
            degree[d as usize] += 1.0;
        }
        let e = src.len();
        // Messages are emitted node by node, so each node's incoming edges are one run.
        let max_degree = degree.iter().fold(0f32, |m, &d| m.max(d)) as usize;
        let mut neighbourhood = vec![e as i64; n * max_degree];
        let mut filled = vec![0usize; n];
        for (k, &d) in dst.iter().enumerate() {
            let d = d as usize;
            neighbourhood[d * max_degree + filled[d]] = k as i64;
            filled[d] += 1;
        }
        let gcn_norm: Vec<f32> = src
            .iter()
            .zip(&dst)
            .map(|(&j, &i)| 1.0 / (degree[i as usize] * degree[j as usize]).sqrt())
            .collect();
        let num_labelled = mask.iter().filter(|&&m| m > 0.0).count();
        let edges = Arc::new(EdgeIndex::new(n, &src, &dst));
        Self {
            views: BatchViews::new(samples, device),
            edges,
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
            neighbourhood: Tensor::from_data(
                TensorData::new(neighbourhood, [n * max_degree]),
                device,
            ),
            max_degree,
            gcn_norm: Tensor::from_data(TensorData::new(gcn_norm, [e, 1]), device),
        }
    }

    /// The same batch with other node features (`[num_nodes, C]`) and without the views:
    /// what a visual planner hands its planner, the predicted occupancy in place of the
    /// true one. The tensors are shared, not copied.
    pub fn with_features(&self, features: Tensor<2>) -> Self {
        Self {
            positions: self.positions.clone(),
            features,
            src: self.src.clone(),
            dst: self.dst.clone(),
            degree: self.degree.clone(),
            targets: self.targets.clone(),
            actions: self.actions.clone(),
            mask: self.mask.clone(),
            num_labelled: self.num_labelled,
            node_offsets: self.node_offsets.clone(),
            neighbourhood: self.neighbourhood.clone(),
            max_degree: self.max_degree,
            gcn_norm: self.gcn_norm.clone(),
            edges: Arc::clone(&self.edges),
            views: None,
        }
    }

    /// Combines per-edge values `[num_edges, C]` at their destinations: `[num_nodes, C]`.
    pub fn aggregate(&self, per_edge: Tensor<2>, how: Aggregation) -> Tensor<2> {
        match how {
            Aggregation::Sum => self.scatter_sum(per_edge),
            Aggregation::Mean => self.scatter_sum(per_edge) / self.degree.clone(),
            Aggregation::Max => self.segment_max(per_edge),
        }
    }

    /// `Σ` of per-edge values at their destinations.
    pub fn scatter_sum(&self, per_edge: Tensor<2>) -> Tensor<2> {
        let c = per_edge.dims()[1];
        Tensor::<2>::zeros([self.num_nodes(), c], &per_edge.device()).select_assign(
            0,
            self.dst.clone(),
            per_edge,
            IndexingUpdateOp::Add,
        )
    }

    /// Per-channel maximum over each node's incoming edges, through the padded
    /// neighbourhood (padding rows hold a very negative value and never win: every node has
    /// at least its self-loop). Differentiable: the gradient flows to the maximising edge.
    pub fn segment_max(&self, per_edge: Tensor<2>) -> Tensor<2> {
        let c = per_edge.dims()[1];
        let device = per_edge.device();
        let padded = Tensor::cat(vec![per_edge, Tensor::full([1, c], -1e30, &device)], 0);
        padded
            .select(0, self.neighbourhood.clone())
            .reshape([self.num_nodes(), self.max_degree, c])
            .max_dim(1)
            .reshape([self.num_nodes(), c])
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

/// The edges of a batch as host arrays, sorted by destination, with each node's incoming
/// edges as one run `offsets[i]..offsets[i + 1]`.
#[derive(Debug)]
pub struct EdgeIndex {
    pub(crate) src: Vec<u32>,
    pub(crate) dst: Vec<u32>,
    pub(crate) offsets: Vec<usize>,
}

impl EdgeIndex {
    /// The index of the edges `src[e] → dst[e]` of a batch of `num_nodes` nodes.
    ///
    /// # Panics
    /// If `dst` is not sorted or an index is out of range (a [`GraphBatch`] builds its edges
    /// node by node, so this is an internal invariant).
    pub fn new(num_nodes: usize, src: &[i64], dst: &[i64]) -> Self {
        assert!(
            dst.windows(2).all(|w| w[0] <= w[1]),
            "edges sorted by destination"
        );
        let in_range = |&i: &i64| (0..num_nodes as i64).contains(&i);
        assert!(src.iter().all(in_range) && dst.iter().all(in_range));
        let mut offsets = vec![0usize; num_nodes + 1];
        for &d in dst {
            offsets[d as usize + 1] += 1;
        }
        for i in 0..num_nodes {
            offsets[i + 1] += offsets[i];
        }
        Self {
            src: src.iter().map(|&j| j as u32).collect(),
            dst: dst.iter().map(|&i| i as u32).collect(),
            offsets,
        }
    }

    pub(crate) fn num_nodes(&self) -> usize {
        self.offsets.len() - 1
    }

    pub(crate) fn num_edges(&self) -> usize {
        self.dst.len()
    }
}
