//! Views files (`docs/file-formats.md`, "Views files"): the camera images of every free node
//! of a layout, as `scripts/miniworld_render.py` writes them, read graph by graph so that a
//! trainer inflates only what a batch needs.
//!
//! | array | dtype | shape | meaning |
//! |---|---|---|---|
//! | `metadata` | u8 | (bytes,) | UTF-8 JSON [`ViewsMeta`] |
//! | `S/view_index` | i32 | `(graphs, m, m)` (grid layouts) or `(nodes of S,)` (graph layouts) | the node's row in its graph's block of views, −1 where nothing was rendered |
//! | `S/views/GGGGGG` | u8 | `(rendered nodes of graph G, K, H, W, C)` | the K views of each rendered node, HWC |
//! | `S/features/GGGGGG` | f32 | `(rendered nodes of graph G, K, F)` | instead of the images: a feature vector per view, computed elsewhere (the encoder is skipped) |

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomically;
use crate::dataset::{Dataset, Generator, SplitName, WorldKind};
use crate::error::{Error, Result};
use crate::npz::{NpzReader, NpzWriter};
use crate::semantic::{PILLARS, SemanticLevel};

/// The `format` field of every views file.
pub const VIEWS_FORMAT: &str = "e2plan-views";
/// The format version this build reads.
pub const VIEWS_FORMAT_VERSION: u32 = 1;

/// The image part of a views file's metadata.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageSpec {
    /// Rows of pixels.
    pub height: usize,
    /// Columns of pixels.
    pub width: usize,
    /// Channels (3).
    pub channels: usize,
    /// Always `HWC`.
    pub layout: String,
}

/// The features part of a views file's metadata: every view one vector of `width` float32
/// values, computed outside e2plan (another simulator's encoder, say).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpec {
    /// Values per view.
    pub width: usize,
}

/// What a views file holds for every view of a node.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ViewKind {
    /// An RGB image of `height × width` pixels, HWC bytes: e2plan's image encoder reads it.
    Images {
        /// Rows of pixels.
        height: usize,
        /// Columns of pixels.
        width: usize,
    },
    /// A feature vector of `width` float32 values: the mapper reads it, no encoder.
    Features {
        /// Values per view.
        width: usize,
    },
}

impl ViewKind {
    /// The values (bytes or floats) of one view.
    pub fn per_view(self) -> usize {
        match self {
            Self::Images { height, width } => height * width * 3,
            Self::Features { width } => width,
        }
    }
}

impl std::fmt::Display for ViewKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Images { height, width } => write!(f, "images of {height}×{width} pixels"),
            Self::Features { width } => write!(f, "feature vectors of {width} values"),
        }
    }
}

/// The metadata of a views file (the renderer records more: camera, scene, renderer; they are
/// kept as they are in `extra`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ViewsMeta {
    /// Always [`VIEWS_FORMAT`].
    pub format: String,
    /// [`VIEWS_FORMAT_VERSION`].
    pub format_version: u32,
    /// The `layout_id` of the layout the views were rendered from.
    pub layout_id: String,
    /// The cameras of a node, counter-clockwise from north (`N, W, S, E` for Miniworld): a
    /// turn of the world by `360°/K` moves what view `k` saw to view `k + 1`.
    pub view_order: Vec<String>,
    /// Image size and layout: a file of images (absent in a file of features).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<ImageSpec>,
    /// The feature vectors' width: a file of precomputed per-view features (absent in a
    /// file of images).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FeatureSpec>,
    /// Everything else the renderer recorded.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// A views file opened against its layout: every index and every block's shape checked.
pub struct Views {
    reader: NpzReader,
    meta: ViewsMeta,
    kind: ViewKind,
    /// Per split, per graph, each node's row in the graph's block (`None`: not rendered).
    rows: [Vec<Vec<Option<u32>>>; 3],
}

fn split_index(s: SplitName) -> usize {
    match s {
        SplitName::Train => 0,
        SplitName::Val => 1,
        SplitName::Test => 2,
    }
}

impl Views {
    /// Opens `path` and checks it against the layout `data` it was rendered from: the
    /// format, the layout's identifier, each split's index (shape, rendered exactly where a
    /// node is free, rows `0, 1, …` in node order) and the shape of every graph's block.
    ///
    /// # Errors
    /// [`Error::File`] in one line naming the file and the field or array.
    pub fn open(path: &Path, data: &Dataset) -> Result<Self> {
        let mut reader = NpzReader::open(path)?;
        let fail = |msg: String| Error::file(path, msg);
        let Some(layout) = &data.meta.layout else {
            return Err(fail(
                "expected the views of a layout dataset (`e2plan generate miniworld-…`), but the dataset is not one".into(),
            ));
        };
        if !reader.contains("metadata") {
            return Err(fail(
                "expected an e2plan views file with a `metadata` array, found none".into(),
            ));
        }
        let (bytes, _) = reader.read::<u8>("metadata", &[None])?;
        let meta: ViewsMeta = serde_json::from_slice(&bytes)
            .map_err(|e| fail(format!("array `metadata`: expected views JSON, {e}")))?;
        if meta.format != VIEWS_FORMAT || meta.format_version != VIEWS_FORMAT_VERSION {
            return Err(fail(format!(
                "field `metadata.format`: expected \"{VIEWS_FORMAT}\" version {VIEWS_FORMAT_VERSION}, found \"{}\" version {}",
                meta.format, meta.format_version
            )));
        }
        if meta.layout_id != layout.layout_id {
            return Err(fail(format!(
                "field `metadata.layout_id`: expected {} (the dataset's layout), found {}: these views were rendered from another layout",
                layout.layout_id, meta.layout_id
            )));
        }
        if meta.view_order.is_empty() {
            return Err(fail(
                "field `metadata.view_order`: expected at least one view, found none".into(),
            ));
        }
        let kind = meta.kind().map_err(fail)?;
        let k = meta.view_order.len() as u64;
        let (block, dtype): (Vec<u64>, &str) = match kind {
            ViewKind::Images { height, width } => (vec![k, height as u64, width as u64, 3], "u8"),
            ViewKind::Features { width } => (vec![k, width as u64], "f32"),
        };
        let mut rows: [Vec<Vec<Option<u32>>>; 3] = Default::default();
        for split in SplitName::ALL {
            let samples = data.split(split);
            let key = format!("{}/view_index", split.name());
            let shape: Vec<Option<u64>> = match (data.meta.world, data.meta.grid_size) {
                (WorldKind::GridWorld, Some(m)) => {
                    vec![Some(samples.len() as u64), Some(m as u64), Some(m as u64)]
                }
                _ => vec![Some(
                    samples.iter().map(|s| s.graph().num_nodes() as u64).sum(),
                )],
            };
            let (index, _) = reader.read::<i32>(&key, &shape)?;
            let mut at = 0;
            for (g, s) in samples.iter().enumerate() {
                let n = s.graph().num_nodes();
                let mut graph_rows = Vec::with_capacity(n);
                let mut next = 0u32;
                for (i, &row) in index[at..at + n].iter().enumerate() {
                    let free = !s.graph().is_obstacle(i);
                    let expected = if free { i64::from(next) } else { -1 };
                    if i64::from(row) != expected {
                        return Err(fail(format!(
                            "array `{key}`: graph {g}, node {i} ({}): expected {expected}, found {row} (rendered exactly the free nodes, in node order)",
                            if free { "free" } else { "a wall" }
                        )));
                    }
                    graph_rows.push(free.then_some(next));
                    next += u32::from(free);
                }
                let name = block_name(kind, split, g);
                if !reader.contains(&name) {
                    return Err(fail(format!(
                        "array `{name}`: expected the {kind} of graph {g} of {}, found no such array",
                        split.name()
                    )));
                }
                let info = reader.info(&name)?;
                let mut want = vec![u64::from(next)];
                want.extend(&block);
                let right_type = match kind {
                    ViewKind::Images { .. } => info.dtype.ends_with("u1"),
                    ViewKind::Features { .. } => info.dtype.ends_with("f4"),
                };
                if !right_type || info.shape != want {
                    return Err(fail(format!(
                        "array `{name}`: expected {dtype} {want:?}, found {} {:?}",
                        info.dtype, info.shape
                    )));
                }
                rows[split_index(split)].push(graph_rows);
                at += n;
            }
        }
        Ok(Self {
            reader,
            meta,
            kind,
            rows,
        })
    }

    /// The metadata.
    pub fn meta(&self) -> &ViewsMeta {
        &self.meta
    }

    /// The file.
    pub fn path(&self) -> PathBuf {
        self.reader.path().to_owned()
    }

    /// Cameras per node.
    pub fn views_per_node(&self) -> usize {
        self.meta.view_order.len()
    }

    /// What every view is: an image or a feature vector.
    pub fn kind(&self) -> ViewKind {
        self.kind
    }

    /// Node `i` of graph `g`'s row in the graph's block, `None` where it was not rendered.
    pub fn row(&self, split: SplitName, g: usize, i: usize) -> Option<usize> {
        self.rows[split_index(split)]
            .get(g)
            .and_then(|r| r.get(i).copied().flatten())
            .map(|r| r as usize)
    }

    /// Rendered nodes of a split.
    pub fn rendered(&self, split: SplitName) -> usize {
        self.rows[split_index(split)]
            .iter()
            .flatten()
            .filter(|r| r.is_some())
            .count()
    }

    /// Graph `g`'s block, inflated from the file: `(rendered nodes, K, H, W, C)` bytes in a
    /// file of images, `(rendered nodes, K, F)` floats in a file of features.
    ///
    /// # Errors
    /// [`Error::File`] when the block is missing or damaged.
    pub fn block(&mut self, split: SplitName, g: usize) -> Result<ViewData> {
        let name = block_name(self.kind, split, g);
        Ok(match self.kind {
            ViewKind::Images { .. } => ViewData::Bytes(
                self.reader
                    .read::<u8>(&name, &[None, None, None, None, None])?
                    .0,
            ),
            ViewKind::Features { .. } => {
                ViewData::Values(self.reader.read::<f32>(&name, &[None, None, None])?.0)
            }
        })
    }
}

/// The array of graph `g`'s block in a views file of `kind`.
fn block_name(kind: ViewKind, split: SplitName, g: usize) -> String {
    match kind {
        ViewKind::Images { .. } => views_name(split, g),
        ViewKind::Features { .. } => features_name(split, g),
    }
}

/// A graph's views as they are stored: image bytes, or feature values.
#[derive(Clone, Debug, PartialEq)]
pub enum ViewData {
    /// `(rendered, K, H, W, 3)` bytes.
    Bytes(Vec<u8>),
    /// `(rendered, K, F)` float32 values.
    Values(Vec<f32>),
}

impl ViewData {
    fn len(&self) -> usize {
        match self {
            Self::Bytes(b) => b.len(),
            Self::Values(v) => v.len(),
        }
    }
}

impl Views {
    /// Reads every graph's block and attaches it to the graph's sample in `data` (the layout
    /// this file was opened against), so that batches of those samples carry their images.
    ///
    /// # Errors
    /// [`Error::File`] when a block is missing or damaged; [`Error::Parameter`] when `data`
    /// is not the dataset the file was opened against (another number of graphs or nodes).
    pub fn attach(&mut self, data: &mut Dataset) -> Result<()> {
        let (k, kind) = (self.views_per_node(), self.kind);
        let targets = level_b_targets(data)?;
        for split in SplitName::ALL {
            let samples = match split {
                SplitName::Train => &mut data.train,
                SplitName::Val => &mut data.val,
                SplitName::Test => &mut data.test,
            };
            let rows = self.rows[split_index(split)].clone();
            if rows.len() != samples.len() {
                return Err(Error::parameter(
                    "dataset",
                    format!(
                        "{} graphs in {} (the views' layout)",
                        rows.len(),
                        split.name()
                    ),
                    samples.len(),
                ));
            }
            for (g, sample) in samples.iter_mut().enumerate() {
                let block = self.block(split, g)?;
                let mut views = NodeViews::of(k, kind, rows[g].clone(), block)?;
                if let Some(&target) = targets[split_index(split)].get(g) {
                    views = views.with_target(target)?;
                }
                sample.set_views(Arc::new(views)).map_err(|e| {
                    Error::file(&self.path(), format!("{} graph {g}: {e}", split.name()))
                })?;
            }
        }
        Ok(())
    }
}

/// Per split, the target of every graph of a level-b semantic dataset (empty otherwise).
fn level_b_targets(data: &Dataset) -> Result<[Vec<Target>; 3]> {
    let mut targets: [Vec<Target>; 3] = Default::default();
    let Generator::MiniworldSemantic(c) = &data.meta.generator else {
        return Ok(targets);
    };
    if c.level != SemanticLevel::B {
        return Ok(targets);
    }
    for split in SplitName::ALL {
        for g in 0..data.split(split).len() {
            let scene = data.scene_of(split, g).ok_or_else(|| {
                Error::parameter(
                    "scenes",
                    format!("the scene of {} graph {g} (a level-b target)", split.name()),
                    "none",
                )
            })?;
            let index = PILLARS
                .iter()
                .position(|&p| p == scene.target)
                .ok_or_else(|| {
                    Error::parameter(
                        "target",
                        format!("one of the target categories {PILLARS:?}"),
                        scene.target,
                    )
                })?;
            targets[split_index(split)].push(Target {
                index,
                of: PILLARS.len(),
            });
        }
    }
    Ok(targets)
}

/// The camera views of one graph's nodes in memory, as a [`crate::Sample`] carries them:
/// `K` views per rendered node, in node order — RGB images of `H × W` bytes (HWC), or
/// precomputed feature vectors.
#[derive(Clone, Debug, PartialEq)]
pub struct NodeViews {
    cameras: usize,
    kind: ViewKind,
    rows: Vec<Option<u32>>,
    data: ViewData,
    target: Option<Target>,
}

/// The target category a semantic graph of level b names (given to every node as a
/// one-hot beside its views): its index among the `of` categories that can be targets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Target {
    /// The index of the category among the possible targets.
    pub index: usize,
    /// How many categories can be targets (the one-hot's length).
    pub of: usize,
}

impl NodeViews {
    /// Views of `cameras` cameras of `height × width` pixels: per node its row in `block`
    /// (`None`: not rendered), `block` the `(rendered, K, H, W, 3)` bytes.
    ///
    /// # Errors
    /// [`Error::Parameter`] when the rows are not `0, 1, …` over the rendered nodes or
    /// `block` has another length.
    pub fn new(
        cameras: usize,
        height: usize,
        width: usize,
        rows: Vec<Option<u32>>,
        block: Vec<u8>,
    ) -> Result<Self> {
        Self::of(
            cameras,
            ViewKind::Images { height, width },
            rows,
            ViewData::Bytes(block),
        )
    }

    /// Precomputed views of `cameras` cameras, each a vector of `width` values: per node its
    /// row in `values` (`None`: not rendered), `values` the `(rendered, K, width)` floats.
    ///
    /// # Errors
    /// As [`NodeViews::new`].
    pub fn features(
        cameras: usize,
        width: usize,
        rows: Vec<Option<u32>>,
        values: Vec<f32>,
    ) -> Result<Self> {
        Self::of(
            cameras,
            ViewKind::Features { width },
            rows,
            ViewData::Values(values),
        )
    }

    /// Views of `kind`: [`NodeViews::new`] or [`NodeViews::features`].
    ///
    /// # Errors
    /// As [`NodeViews::new`], and when `data` is not what `kind` stores.
    pub fn of(
        cameras: usize,
        kind: ViewKind,
        rows: Vec<Option<u32>>,
        data: ViewData,
    ) -> Result<Self> {
        let mut next = 0u32;
        for (i, r) in rows.iter().enumerate() {
            if let Some(r) = *r {
                if r != next {
                    return Err(Error::parameter(
                        "rows",
                        format!("row {next} at node {i} (rendered nodes in node order)"),
                        r,
                    ));
                }
                next += 1;
            }
        }
        let want = next as usize * cameras * kind.per_view();
        let what = match kind {
            ViewKind::Images { height, width } => {
                format!("{want} bytes ({next} nodes × {cameras} views × {height}×{width}×3)")
            }
            ViewKind::Features { width } => {
                format!("{want} values ({next} nodes × {cameras} views × {width})")
            }
        };
        let stored = matches!(
            (kind, &data),
            (ViewKind::Images { .. }, ViewData::Bytes(_))
                | (ViewKind::Features { .. }, ViewData::Values(_))
        );
        if cameras == 0 || kind.per_view() == 0 || !stored || data.len() != want {
            return Err(Error::parameter("block", what, data.len()));
        }
        Ok(Self {
            cameras,
            kind,
            rows,
            data,
            target: None,
        })
    }

    /// The same views with the target category the task names (semantic level b).
    ///
    /// # Errors
    /// [`Error::Parameter`] unless `index < of`.
    pub fn with_target(mut self, target: Target) -> Result<Self> {
        if target.index >= target.of {
            return Err(Error::parameter(
                "target",
                format!("an index below {}", target.of),
                target.index,
            ));
        }
        self.target = Some(target);
        Ok(self)
    }

    /// The target category the task names, for semantic level b.
    pub fn target(&self) -> Option<Target> {
        self.target
    }

    /// Cameras per node.
    pub fn cameras(&self) -> usize {
        self.cameras
    }

    /// What every view is: an image of some size, or a feature vector of some width.
    pub fn kind(&self) -> ViewKind {
        self.kind
    }

    /// Per node, its row among the rendered nodes (`None`: not rendered).
    pub fn rows(&self) -> &[Option<u32>] {
        &self.rows
    }

    /// Rendered nodes.
    pub fn rendered(&self) -> usize {
        self.rows.iter().filter(|r| r.is_some()).count()
    }

    /// Every view as stored: `(rendered, K, H, W, 3)` bytes or `(rendered, K, F)` floats.
    pub fn data(&self) -> &ViewData {
        &self.data
    }

    /// Node `i`'s `K` images (`K · H · W · 3` bytes); `None` when it was not rendered or
    /// the views are feature vectors.
    pub fn node(&self, i: usize) -> Option<&[u8]> {
        let ViewData::Bytes(block) = &self.data else {
            return None;
        };
        let per = self.cameras * self.kind.per_view();
        let r = self.rows.get(i).copied().flatten()? as usize;
        Some(&block[r * per..(r + 1) * per])
    }

    /// The views with every node's cameras turned by `steps` camera steps: what view `k`
    /// saw, view `k + steps` sees (mod `K`) — the views of the world turned by
    /// `steps · 360°/K` counter-clockwise.
    pub fn shifted(&self, steps: usize) -> Self {
        fn turn<T: Copy + Default>(values: &[T], k: usize, view: usize, steps: usize) -> Vec<T> {
            let mut out = vec![T::default(); values.len()];
            for (node, to_node) in values
                .chunks_exact(k * view)
                .zip(out.chunks_exact_mut(k * view))
            {
                for v in 0..k {
                    let to = (v + steps) % k;
                    to_node[to * view..(to + 1) * view]
                        .copy_from_slice(&node[v * view..(v + 1) * view]);
                }
            }
            out
        }
        let (k, view) = (self.cameras, self.kind.per_view());
        Self {
            data: match &self.data {
                ViewData::Bytes(b) => ViewData::Bytes(turn(b, k, view, steps)),
                ViewData::Values(v) => ViewData::Values(turn(v, k, view, steps)),
            },
            ..self.clone()
        }
    }
}

/// The views the grid cells of a discretised graph see (VIN and SymVIN on Miniworld-Graph,
/// `docs/visual.md`): the graph's own [`NodeViews`], and per cell the rows (in their block)
/// of the rendered nodes that fall in it. The grid mapper averages the features of a cell's
/// nodes; a cell without a rendered node — a wall cell, or a cell no node fell in — sees the
/// black image, like an unrendered node.
#[derive(Clone, Debug, PartialEq)]
pub struct CellViews {
    views: Arc<NodeViews>,
    members: Vec<Vec<u32>>,
}

impl CellViews {
    /// Per cell, the block rows of `views` it sees.
    ///
    /// # Errors
    /// [`Error::Parameter`] when a row is not one of the rendered nodes, or a row is seen
    /// by two cells (a node lies in one cell).
    pub fn new(views: Arc<NodeViews>, members: Vec<Vec<u32>>) -> Result<Self> {
        let rendered = views.rendered();
        let mut seen = vec![false; rendered];
        for (c, rows) in members.iter().enumerate() {
            for &r in rows {
                let r = r as usize;
                if r >= rendered || std::mem::replace(&mut seen[r], true) {
                    return Err(Error::parameter(
                        "members",
                        format!("rows below {rendered}, each in one cell"),
                        format!("row {r} in cell {c}"),
                    ));
                }
            }
        }
        Ok(Self { views, members })
    }

    /// The graph's views.
    pub fn views(&self) -> &NodeViews {
        &self.views
    }

    /// Cells.
    pub fn cells(&self) -> usize {
        self.members.len()
    }

    /// The block rows of the rendered nodes in cell `c` (empty: it sees the black image).
    pub fn members(&self, c: usize) -> &[u32] {
        &self.members[c]
    }
}

/// The array of graph `g`'s images.
pub fn views_name(split: SplitName, g: usize) -> String {
    format!("{}/views/{g:06}", split.name())
}

/// The array of graph `g`'s feature vectors (a views file of precomputed features).
pub fn features_name(split: SplitName, g: usize) -> String {
    format!("{}/features/{g:06}", split.name())
}

/// Writes a views file of images for the layout `data` (atomically): the index of every
/// split (the free nodes in node order), and graph by graph the block `block(split, graph,
/// rendered)` returns, `rendered × K × H × W × C` bytes. The renderer is
/// `scripts/miniworld_render.py`; this is the same format for views made elsewhere (another
/// simulator, synthetic images).
///
/// # Errors
/// [`Error::Parameter`] when `data` is not a layout, `meta` names another layout or is not
/// a file of images, or a block has the wrong length; [`Error::File`] when writing fails.
pub fn write(
    path: &Path,
    data: &Dataset,
    meta: &ViewsMeta,
    block: impl FnMut(SplitName, usize, usize) -> Vec<u8>,
) -> Result<()> {
    write_blocks(path, data, meta, true, block)
}

/// Writes a views file of precomputed features (`meta` from [`ViewsMeta::of_features`]):
/// as [`write`], every block `rendered × K × F` float32 values.
///
/// # Errors
/// As [`write`], `meta` a file of features.
pub fn write_features(
    path: &Path,
    data: &Dataset,
    meta: &ViewsMeta,
    block: impl FnMut(SplitName, usize, usize) -> Vec<f32>,
) -> Result<()> {
    write_blocks(path, data, meta, false, block)
}

fn write_blocks<T: npyz::AutoSerialize + Copy>(
    path: &Path,
    data: &Dataset,
    meta: &ViewsMeta,
    images: bool,
    mut block: impl FnMut(SplitName, usize, usize) -> Vec<T>,
) -> Result<()> {
    let Some(layout) = &data.meta.layout else {
        return Err(Error::parameter(
            "dataset",
            "a layout dataset (`e2plan generate miniworld-…`)",
            data.meta.world.name(),
        ));
    };
    if meta.layout_id != layout.layout_id {
        return Err(Error::parameter(
            "layout_id",
            format!("the dataset's {}", layout.layout_id),
            &meta.layout_id,
        ));
    }
    let kind = meta
        .kind()
        .map_err(|e| Error::parameter("metadata", "images or features", e))?;
    if images != matches!(kind, ViewKind::Images { .. }) {
        return Err(Error::parameter(
            "metadata",
            if images { "images" } else { "features" },
            kind,
        ));
    }
    let k = meta.view_order.len();
    let per_node = k * kind.per_view();
    let mut splits = Vec::new();
    for split in SplitName::ALL {
        let mut index: Vec<i32> = Vec::new();
        let mut blocks = Vec::new();
        for (g, s) in data.split(split).iter().enumerate() {
            let mut next = 0i32;
            for i in 0..s.graph().num_nodes() {
                if s.graph().is_obstacle(i) {
                    index.push(-1);
                } else {
                    index.push(next);
                    next += 1;
                }
            }
            let rendered = next as usize;
            let values = block(split, g, rendered);
            if values.len() != rendered * per_node {
                return Err(Error::parameter(
                    "block",
                    format!(
                        "{} values for graph {g} of {}",
                        rendered * per_node,
                        split.name()
                    ),
                    values.len(),
                ));
            }
            blocks.push((rendered, values));
        }
        let shape = match data.meta.grid_size {
            Some(m) if data.meta.world == WorldKind::GridWorld => {
                vec![data.split(split).len(), m, m]
            }
            _ => vec![index.len()],
        };
        splits.push((split, shape, index, blocks));
    }
    let json = serde_json::to_vec(meta).expect("metadata serialises");
    let view: Vec<usize> = match kind {
        ViewKind::Images { height, width } => vec![k, height, width, 3],
        ViewKind::Features { width } => vec![k, width],
    };
    write_atomically(path, |w| {
        let mut npz = NpzWriter::new(w);
        npz.add("metadata", &[json.len()], &json)?;
        for (split, shape, index, blocks) in &splits {
            npz.add(&format!("{}/view_index", split.name()), shape, index)?;
            for (g, (rendered, values)) in blocks.iter().enumerate() {
                let mut dims = vec![*rendered];
                dims.extend(&view);
                npz.add(&block_name(kind, *split, g), &dims, values)?;
            }
        }
        npz.finish().map(|_| ())
    })
}

impl ViewsMeta {
    /// The metadata of views of `layout_id` in Miniworld's conventions (`N, W, S, E`,
    /// `height × width` RGB), with `renderer` recorded as given.
    pub fn new(layout_id: &str, height: usize, width: usize, renderer: &str) -> Self {
        let mut extra = serde_json::Map::new();
        extra.insert(
            "renderer".into(),
            serde_json::json!({ "gl_renderer": renderer }),
        );
        Self {
            format: VIEWS_FORMAT.into(),
            format_version: VIEWS_FORMAT_VERSION,
            layout_id: layout_id.into(),
            view_order: ["N", "W", "S", "E"].map(String::from).to_vec(),
            image: Some(ImageSpec {
                height,
                width,
                channels: 3,
                layout: "HWC".into(),
            }),
            features: None,
            extra,
        }
    }

    /// The metadata of precomputed features of `layout_id`: `cameras` views per node
    /// counter-clockwise from north, each a vector of `width` values, computed by `source`
    /// (recorded as given).
    pub fn of_features(layout_id: &str, cameras: usize, width: usize, source: &str) -> Self {
        let mut extra = serde_json::Map::new();
        extra.insert("features_source".into(), serde_json::json!(source));
        Self {
            format: VIEWS_FORMAT.into(),
            format_version: VIEWS_FORMAT_VERSION,
            layout_id: layout_id.into(),
            view_order: (0..cameras)
                .map(|k| format!("{}°", k * 360 / cameras.max(1)))
                .collect(),
            image: None,
            features: Some(FeatureSpec { width }),
            extra,
        }
    }

    /// What the file holds per view: exactly one of `image` (HWC RGB) and `features`.
    ///
    /// # Errors
    /// A one-line message naming the field.
    pub fn kind(&self) -> std::result::Result<ViewKind, String> {
        match (&self.image, &self.features) {
            (Some(i), None) if i.layout == "HWC" && i.channels == 3 && i.height * i.width > 0 => {
                Ok(ViewKind::Images {
                    height: i.height,
                    width: i.width,
                })
            }
            (Some(i), None) => Err(format!(
                "field `metadata.image`: expected non-empty HWC images of 3 channels (RGB), found {}×{} {} of {} channels",
                i.height, i.width, i.layout, i.channels
            )),
            (None, Some(f)) if f.width > 0 => Ok(ViewKind::Features { width: f.width }),
            (None, Some(_)) => Err(
                "field `metadata.features.width`: expected at least one value per view, found 0"
                    .into(),
            ),
            (Some(_), Some(_)) => Err(
                "fields `metadata.image` and `metadata.features`: expected one of them (images or precomputed features), found both"
                    .into(),
            ),
            (None, None) => Err(
                "fields `metadata.image` and `metadata.features`: expected one of them (images or precomputed features), found neither"
                    .into(),
            ),
        }
    }
}
