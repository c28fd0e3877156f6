//! Views files (`docs/file-formats.md`, "Views files"): the camera images of every free node
//! of a layout, as `scripts/miniworld_render.py` writes them, read graph by graph so that a
//! trainer inflates only what a batch needs.
//!
//! | array | dtype | shape | meaning |
//! |---|---|---|---|
//! | `metadata` | u8 | (bytes,) | UTF-8 JSON [`ViewsMeta`] |
//! | `S/view_index` | i32 | `(graphs, m, m)` (grid layouts) or `(nodes of S,)` (graph layouts) | the node's row in its graph's block of views, −1 where nothing was rendered |
//! | `S/views/GGGGGG` | u8 | `(rendered nodes of graph G, K, H, W, C)` | the K views of each rendered node, HWC |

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
    /// Image size and layout.
    pub image: ImageSpec,
    /// Everything else the renderer recorded.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// A views file opened against its layout: every index and every block's shape checked.
pub struct Views {
    reader: NpzReader,
    meta: ViewsMeta,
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
        if meta.view_order.is_empty() || meta.image.layout != "HWC" {
            return Err(fail(format!(
                "field `metadata.view_order` / `metadata.image.layout`: expected at least one view and HWC images, found {} views and {}",
                meta.view_order.len(),
                meta.image.layout
            )));
        }
        let block = [
            meta.view_order.len() as u64,
            meta.image.height as u64,
            meta.image.width as u64,
            meta.image.channels as u64,
        ];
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
                let name = views_name(split, g);
                let info = reader.info(&name)?;
                let mut want = vec![u64::from(next)];
                want.extend(block);
                if !info.dtype.ends_with("u1") || info.shape != want {
                    return Err(fail(format!(
                        "array `{name}`: expected u8 {want:?}, found {} {:?}",
                        info.dtype, info.shape
                    )));
                }
                rows[split_index(split)].push(graph_rows);
                at += n;
            }
        }
        Ok(Self { reader, meta, rows })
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

    /// Bytes of one view (`H · W · C`).
    pub fn view_bytes(&self) -> usize {
        self.meta.image.height * self.meta.image.width * self.meta.image.channels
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

    /// Graph `g`'s block: `(rendered nodes, K, H, W, C)` u8, inflated from the file.
    ///
    /// # Errors
    /// [`Error::File`] when the block is missing or damaged.
    pub fn block(&mut self, split: SplitName, g: usize) -> Result<Vec<u8>> {
        let name = views_name(split, g);
        let (data, _) = self
            .reader
            .read::<u8>(&name, &[None, None, None, None, None])?;
        Ok(data)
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
        let (k, h, w) = (
            self.views_per_node(),
            self.meta.image.height,
            self.meta.image.width,
        );
        if self.meta.image.channels != 3 {
            return Err(Error::file(
                &self.path(),
                format!(
                    "field `metadata.image.channels`: expected 3 (RGB), found {}",
                    self.meta.image.channels
                ),
            ));
        }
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
                let mut views = NodeViews::new(k, h, w, rows[g].clone(), block)?;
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
/// `K` views of `H × W` RGB bytes (HWC) per rendered node, in node order.
#[derive(Clone, Debug, PartialEq)]
pub struct NodeViews {
    cameras: usize,
    height: usize,
    width: usize,
    rows: Vec<Option<u32>>,
    block: Vec<u8>,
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
        let want = next as usize * cameras * height * width * 3;
        if cameras == 0 || block.len() != want {
            return Err(Error::parameter(
                "block",
                format!("{want} bytes ({next} nodes × {cameras} views × {height}×{width}×3)"),
                block.len(),
            ));
        }
        Ok(Self {
            cameras,
            height,
            width,
            rows,
            block,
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

    /// `(height, width)` of every image.
    pub fn image_size(&self) -> (usize, usize) {
        (self.height, self.width)
    }

    /// Per node, its row among the rendered nodes (`None`: not rendered).
    pub fn rows(&self) -> &[Option<u32>] {
        &self.rows
    }

    /// Rendered nodes.
    pub fn rendered(&self) -> usize {
        self.rows.iter().filter(|r| r.is_some()).count()
    }

    /// All the images, `(rendered, K, H, W, 3)` bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.block
    }

    /// Node `i`'s `K` views (`K · H · W · 3` bytes), `None` when it was not rendered.
    pub fn node(&self, i: usize) -> Option<&[u8]> {
        let per = self.cameras * self.height * self.width * 3;
        let r = self.rows.get(i).copied().flatten()? as usize;
        Some(&self.block[r * per..(r + 1) * per])
    }

    /// The views with every node's cameras turned by `steps` camera steps: what view `k`
    /// saw, view `k + steps` sees (mod `K`) — the views of the world turned by
    /// `steps · 360°/K` counter-clockwise.
    pub fn shifted(&self, steps: usize) -> Self {
        let k = self.cameras;
        let view = self.height * self.width * 3;
        let mut block = vec![0u8; self.block.len()];
        for (node, out) in self
            .block
            .chunks_exact(k * view)
            .zip(block.chunks_exact_mut(k * view))
        {
            for v in 0..k {
                let to = (v + steps) % k;
                out[to * view..(to + 1) * view].copy_from_slice(&node[v * view..(v + 1) * view]);
            }
        }
        Self {
            block,
            ..self.clone()
        }
    }
}

/// The array of graph `g`'s block.
pub fn views_name(split: SplitName, g: usize) -> String {
    format!("{}/views/{g:06}", split.name())
}

/// Writes a views file for the layout `data` (atomically): the index of every split (the
/// free nodes in node order), and graph by graph the block `block(split, graph, rendered)`
/// returns, `rendered × K × H × W × C` bytes. The renderer is `scripts/miniworld_render.py`;
/// this is the same format for views made elsewhere (another simulator, synthetic images).
///
/// # Errors
/// [`Error::Parameter`] when `data` is not a layout, `meta` names another layout, or a block
/// has the wrong length; [`Error::File`] when writing fails.
pub fn write(
    path: &Path,
    data: &Dataset,
    meta: &ViewsMeta,
    mut block: impl FnMut(SplitName, usize, usize) -> Vec<u8>,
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
    let per_node =
        meta.view_order.len() * meta.image.height * meta.image.width * meta.image.channels;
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
            let bytes = block(split, g, rendered);
            if bytes.len() != rendered * per_node {
                return Err(Error::parameter(
                    "block",
                    format!(
                        "{} bytes for graph {g} of {}",
                        rendered * per_node,
                        split.name()
                    ),
                    bytes.len(),
                ));
            }
            blocks.push((rendered, bytes));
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
    let image = [
        meta.view_order.len(),
        meta.image.height,
        meta.image.width,
        meta.image.channels,
    ];
    write_atomically(path, |w| {
        let mut npz = NpzWriter::new(w);
        npz.add("metadata", &[json.len()], &json)?;
        for (split, shape, index, blocks) in &splits {
            npz.add(&format!("{}/view_index", split.name()), shape, index)?;
            for (g, (rendered, bytes)) in blocks.iter().enumerate() {
                let mut dims = vec![*rendered];
                dims.extend(image);
                npz.add(&views_name(*split, g), &dims, bytes)?;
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
            image: ImageSpec {
                height,
                width,
                channels: 3,
                layout: "HWC".into(),
            },
            extra,
        }
    }
}
