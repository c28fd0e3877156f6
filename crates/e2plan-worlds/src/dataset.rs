//! Dataset files (`docs/file-formats.md`): versioned, self-describing `.npz` archives that plain numpy
//! opens with `np.load`.
//!
//! Layout, format version 1 (`S` is `train`, `val` or `test`):
//!
//! | array | dtype | shape | meaning |
//! |---|---|---|---|
//! | `metadata` | u8 | (bytes,) | UTF-8 JSON [`Metadata`]: `json.loads(f["metadata"].tobytes())` |
//! | *Grid World* | | | |
//! | `S/maze` | u8 | (n, m, m) | 1 = wall, 0 = free, `[row, col]` |
//! | `S/goal` | i64 | (n, 2) | goal `(row, col)` |
//! | `S/values` | f32 | (n, m, m) | −distance; walls and unreachable cells −m² |
//! | `S/labels` | i8 | (n, m, m) | expert action, 4abs-cc (0 N, 1 W, 2 S, 3 E); −1 none |
//! | *Graph World* | | | |
//! | `S/node_offsets` | i64 | (n+1,) | graph `g` owns nodes `node_offsets[g]..node_offsets[g+1]` |
//! | `S/edge_offsets` | i64 | (n+1,) | and edges `edge_offsets[g]..edge_offsets[g+1]` |
//! | `S/positions` | f32 | (nodes, 2) | |
//! | `S/edges` | u32 | (edges, 2) | `[src, dst]`, local node indices, sorted, self-loops included |
//! | `S/goal` | u32 | (n,) | local goal index |
//! | `S/obstacle` | u8 | (nodes,) | 1 = obstacle |
//! | `S/values` | f32 | (nodes,) | −path length; obstacles and unreachable nodes −∞ |
//! | `S/next` | i32 | (nodes,) | expert's next node (local), −1 none — authoritative |
//! | `S/labels` | f32 | (nodes, 2) | `p_next − p_i`, NaN where none (derived from `next`, for numpy users) |

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::atomic::write_atomically;
use crate::error::{Error, Result};
use crate::expert::ObstacleRule;
use crate::graph::Graph;
use crate::graph_world::GraphWorldConfig;
use crate::grid::{GridAction, GridWorldConfig, Maze};
use crate::layout::{Layout, LayoutKind, MiniworldGraphConfig};
use crate::npz::{NpzReader, NpzWriter};
use crate::sample::Sample;
use crate::semantic::{MiniworldSemanticConfig, Object, SceneInfo};

/// The `format` field of every e2plan dataset.
pub const FORMAT_NAME: &str = "e2plan-dataset";
/// The format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// Which world a dataset holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WorldKind {
    /// Grid mazes (stored as grids, used as grid graphs).
    GridWorld,
    /// Random kNN graphs.
    GraphWorld,
}

impl WorldKind {
    /// The kebab-case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::GridWorld => "grid-world",
            Self::GraphWorld => "graph-world",
        }
    }
}

/// Where a dataset came from, with every generator parameter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Generator {
    /// e2plan's Grid World generator.
    GridWorld(GridWorldConfig),
    /// e2plan's Graph World generator.
    GraphWorld(GraphWorldConfig),
    /// e2plan's Miniworld-Graph layout generator (graphs in mazes, `docs/visual.md`).
    MiniworldGraph(MiniworldGraphConfig),
    /// e2plan's Miniworld-Semantic layout generator (semantic goals, `docs/visual.md`).
    MiniworldSemantic(MiniworldSemanticConfig),
    /// Imported from a legacy GPPN `.npz`.
    GppnImport {
        /// The source file name.
        file: String,
        /// `9-array` or `12-array`.
        layout: String,
        /// The source's action order (`news` or `4abs-cc`).
        action_order: String,
    },
}

/// Graphs per split.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SplitSizes {
    /// Training graphs.
    pub train: usize,
    /// Validation graphs.
    pub val: usize,
    /// Test graphs.
    pub test: usize,
}

impl SplitSizes {
    /// Graphs in all three splits (`None` when the count overflows).
    pub fn total(&self) -> Option<usize> {
        self.train.checked_add(self.val)?.checked_add(self.test)
    }
}

/// The metadata stored in every dataset file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Metadata {
    /// Always [`FORMAT_NAME`].
    pub format: String,
    /// [`FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// The e2plan version that wrote the file.
    pub e2plan_version: String,
    /// The world.
    pub world: WorldKind,
    /// Maze side for Grid World.
    pub grid_size: Option<usize>,
    /// The seed everything random was drawn from (`None` for imports).
    pub seed: Option<u64>,
    /// `4abs-cc` (grids) or `displacement` (graphs: labels are `p_next − p_i`).
    pub action_order: String,
    /// How the expert treated obstacles.
    pub obstacle_rule: ObstacleRule,
    /// Generator and its parameters.
    pub generator: Generator,
    /// Graphs per split.
    pub splits: SplitSizes,
    /// For the layouts of the visual tasks: which, its identifier and the generator's
    /// rejections (absent otherwise).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layout: Option<Layout>,
}

impl Metadata {
    /// Metadata for a new dataset of `world`; the format fields, the action order (implied by
    /// the world) and the split sizes are filled in here and by [`Dataset::new`].
    pub fn new(
        world: WorldKind,
        grid_size: Option<usize>,
        seed: Option<u64>,
        obstacle_rule: ObstacleRule,
        generator: Generator,
    ) -> Self {
        Self {
            format: FORMAT_NAME.into(),
            format_version: FORMAT_VERSION,
            e2plan_version: env!("CARGO_PKG_VERSION").into(),
            world,
            grid_size,
            seed,
            action_order: match world {
                WorldKind::GridWorld => "4abs-cc".into(),
                WorldKind::GraphWorld => "displacement".into(),
            },
            obstacle_rule,
            generator,
            splits: SplitSizes {
                train: 0,
                val: 0,
                test: 0,
            },
            layout: None,
        }
    }

    /// The maze side of a graph layout (whose graphs stand in `m × m` mazes).
    pub fn layout_maze_size(&self) -> Option<usize> {
        match (&self.layout, &self.generator) {
            (Some(l), Generator::MiniworldGraph(c)) if l.kind == LayoutKind::MiniworldGraph => {
                Some(c.maze_size)
            }
            (Some(l), Generator::MiniworldSemantic(c))
                if l.kind == LayoutKind::MiniworldSemantic =>
            {
                Some(c.maze_size)
            }
            _ => None,
        }
    }
}

/// The three splits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SplitName {
    /// Training split.
    Train,
    /// Validation split.
    Val,
    /// Test split.
    Test,
}

impl SplitName {
    /// All splits in file order.
    pub const ALL: [SplitName; 3] = [Self::Train, Self::Val, Self::Test];

    /// `train`, `val` or `test`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Train => "train",
            Self::Val => "val",
            Self::Test => "test",
        }
    }
}

impl std::str::FromStr for SplitName {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "train" => Ok(Self::Train),
            "val" | "valid" | "validation" => Ok(Self::Val),
            "test" => Ok(Self::Test),
            _ => Err(Error::parameter("--split", "train, val or test", s)),
        }
    }
}

/// A whole dataset in memory: metadata and three splits of labelled graphs.
#[derive(Clone, Debug, PartialEq)]
pub struct Dataset {
    /// Metadata.
    pub meta: Metadata,
    /// Training samples.
    pub train: Vec<Sample>,
    /// Validation samples.
    pub val: Vec<Sample>,
    /// Test samples.
    pub test: Vec<Sample>,
    /// For a graph layout, the walls (`m × m`, row-major) of each graph's maze, per split in
    /// [`SplitName::ALL`] order; empty otherwise.
    pub walls: [Vec<Vec<bool>>; 3],
    /// For a semantic layout, each graph's scene, target and objects, per split; empty
    /// otherwise.
    pub scenes: [Vec<SceneInfo>; 3],
}

impl Dataset {
    /// Builds a dataset, filling in the format fields and split sizes of `meta`.
    pub fn new(
        mut meta: Metadata,
        train: Vec<Sample>,
        val: Vec<Sample>,
        test: Vec<Sample>,
    ) -> Self {
        meta.format = FORMAT_NAME.into();
        meta.format_version = FORMAT_VERSION;
        meta.e2plan_version = env!("CARGO_PKG_VERSION").into();
        meta.splits = SplitSizes {
            train: train.len(),
            val: val.len(),
            test: test.len(),
        };
        Self {
            meta,
            train,
            val,
            test,
            walls: Default::default(),
            scenes: Default::default(),
        }
    }

    /// The dataset with each graph's scene, target and objects (a semantic layout).
    pub fn with_scenes(mut self, scenes: [Vec<SceneInfo>; 3]) -> Self {
        self.scenes = scenes;
        self
    }

    /// The scene of graph `index` of a split, for a semantic layout.
    pub fn scene_of(&self, split: SplitName, index: usize) -> Option<&SceneInfo> {
        self.scenes[split_index(split)].get(index)
    }

    /// The dataset with the mazes its graphs stand in (a graph layout), per split.
    pub fn with_walls(mut self, walls: [Vec<Vec<bool>>; 3]) -> Self {
        self.walls = walls;
        self
    }

    /// The maze walls of graph `index` of a split, for a graph layout.
    pub fn walls_of(&self, split: SplitName, index: usize) -> Option<&[bool]> {
        self.walls[split_index(split)].get(index).map(Vec::as_slice)
    }

    /// The samples of one split.
    pub fn split(&self, name: SplitName) -> &[Sample] {
        match name {
            SplitName::Train => &self.train,
            SplitName::Val => &self.val,
            SplitName::Test => &self.test,
        }
    }

    /// A content fingerprint: the SHA-256 (hex) of the metadata (without the version of
    /// e2plan that wrote it) and of every graph, its expert values and moves, in split order.
    /// The same data give the same fingerprint whichever file or e2plan version they come
    /// from; a run records it to refuse resuming on other data.
    pub fn fingerprint(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        h.update(b"e2plan-dataset-fingerprint-v1");
        let mut meta = self.meta.clone();
        meta.e2plan_version.clear();
        h.update(serde_json::to_vec(&meta).expect("metadata serialises"));
        let mut buf = Vec::new();
        for name in SplitName::ALL {
            let samples = self.split(name);
            h.update((samples.len() as u64).to_le_bytes());
            for s in samples {
                let g = s.graph();
                buf.clear();
                for n in [g.num_nodes(), g.num_edges(), g.goal()] {
                    buf.extend((n as u64).to_le_bytes());
                }
                buf.extend(g.positions().iter().flatten().flat_map(|p| p.to_le_bytes()));
                buf.extend(g.edges().iter().flatten().flat_map(|e| e.to_le_bytes()));
                buf.extend(g.obstacles().iter().map(|&o| u8::from(o)));
                buf.extend(s.values().iter().flat_map(|v| v.to_le_bytes()));
                buf.extend(
                    s.next()
                        .iter()
                        .flat_map(|n| n.map_or(-1i64, i64::from).to_le_bytes()),
                );
                h.update(&buf);
            }
        }
        // Written only for graph layouts, so other datasets keep their fingerprints.
        for walls in self.walls.iter().flatten() {
            h.update(walls.iter().map(|&w| u8::from(w)).collect::<Vec<u8>>());
        }
        for s in self.scenes.iter().flatten() {
            h.update(s.scene.to_le_bytes());
            h.update(s.target.to_le_bytes());
            for o in &s.objects {
                h.update(o.category.to_le_bytes());
                h.update(o.position[0].to_le_bytes());
                h.update(o.position[1].to_le_bytes());
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Writes the dataset atomically to `path`.
    ///
    /// # Errors
    /// [`Error::File`] when writing fails (an existing file is left as it was).
    pub fn write(&self, path: &Path) -> Result<()> {
        let meta = serde_json::to_vec_pretty(&self.meta).expect("metadata serialises");
        write_atomically(path, |w| {
            let mut npz = NpzWriter::new(w);
            npz.add("metadata", &[meta.len()], &meta)?;
            for name in SplitName::ALL {
                let samples = self.split(name);
                match self.meta.world {
                    WorldKind::GridWorld => {
                        let m = self.meta.grid_size.expect("grid datasets know their size");
                        write_grid_split(&mut npz, name.name(), samples, m)?;
                    }
                    WorldKind::GraphWorld => write_graph_split(&mut npz, name.name(), samples)?,
                }
                if let Some(m) = self.meta.layout_maze_size() {
                    let walls = &self.walls[split_index(name)];
                    let flat: Vec<u8> = walls.iter().flatten().map(|&w| u8::from(w)).collect();
                    npz.add(
                        &format!("{}/maze", name.name()),
                        &[walls.len(), m, m],
                        &flat,
                    )?;
                }
                if self.meta.layout.as_ref().map(|l| l.kind) == Some(LayoutKind::MiniworldSemantic)
                {
                    write_scenes(&mut npz, name.name(), &self.scenes[split_index(name)])?;
                }
            }
            npz.finish().map(|_| ())
        })
    }

    /// Reads a dataset written by [`Dataset::write`], checking every array.
    ///
    /// # Errors
    /// [`Error::File`] naming the file and the array or field that does not fit.
    pub fn read(path: &Path) -> Result<Self> {
        let mut npz = NpzReader::open(path)?;
        let meta = read_metadata(&mut npz)?;
        let mut splits = Vec::with_capacity(3);
        let mut walls: [Vec<Vec<bool>>; 3] = Default::default();
        let mut scenes: [Vec<SceneInfo>; 3] = Default::default();
        for name in SplitName::ALL {
            let samples = match meta.world {
                WorldKind::GridWorld => {
                    let m = meta.grid_size.ok_or_else(|| {
                        Error::file(path, "field `metadata.grid_size`: expected the maze side for a grid-world dataset, found null")
                    })?;
                    read_grid_split(&mut npz, name.name(), m)?
                }
                WorldKind::GraphWorld => read_graph_split(&mut npz, name.name())?,
            };
            if let Some(m) = meta.layout_maze_size() {
                let key = format!("{}/maze", name.name());
                let mm = Some(m as u64);
                let (flat, _) = npz.read::<u8>(&key, &[Some(samples.len() as u64), mm, mm])?;
                let maps: Vec<Vec<bool>> = flat
                    .chunks_exact(m * m)
                    .map(|c| c.iter().map(|&w| w != 0).collect())
                    .collect();
                for (g, (s, w)) in samples.iter().zip(&maps).enumerate() {
                    let bad = s.graph().positions().iter().enumerate().find(|&(i, p)| {
                        let (r, c) = (p[0].floor() as usize, p[1].floor() as usize);
                        r >= m || c >= m || w[r * m + c] != s.graph().is_obstacle(i)
                    });
                    if let Some((i, _)) = bad {
                        return Err(Error::file(
                            path,
                            format!(
                                "array `{key}` [{g}]: expected node {i} to be an obstacle exactly when its cell is a wall, found otherwise"
                            ),
                        ));
                    }
                }
                walls[split_index(name)] = maps;
            }
            if meta.layout.as_ref().map(|l| l.kind) == Some(LayoutKind::MiniworldSemantic) {
                scenes[split_index(name)] = read_scenes(&mut npz, name.name(), samples.len())?;
            }
            splits.push(samples);
        }
        let [train, val, test]: [Vec<Sample>; 3] = splits.try_into().expect("three splits");
        let counts = SplitSizes {
            train: train.len(),
            val: val.len(),
            test: test.len(),
        };
        if counts != meta.splits {
            return Err(Error::file(
                path,
                format!(
                    "field `metadata.splits`: expected {:?} to match the arrays, found {:?}",
                    meta.splits, counts
                ),
            ));
        }
        Ok(Self {
            meta,
            train,
            val,
            test,
            walls,
            scenes,
        })
    }
}

fn write_scenes<W: std::io::Write + std::io::Seek>(
    npz: &mut NpzWriter<W>,
    split: &str,
    scenes: &[SceneInfo],
) -> std::io::Result<()> {
    let mut offsets = vec![0i64];
    let (mut category, mut positions) = (Vec::new(), Vec::new());
    for s in scenes {
        offsets.push(offsets.last().unwrap() + s.objects.len() as i64);
        category.extend(s.objects.iter().map(|o| o.category as i32));
        positions.extend(s.objects.iter().flat_map(|o| o.position));
    }
    let scene: Vec<u32> = scenes.iter().map(|s| s.scene).collect();
    let target: Vec<u32> = scenes.iter().map(|s| s.target).collect();
    npz.add(&format!("{split}/scene"), &[scene.len()], &scene)?;
    npz.add(&format!("{split}/target"), &[target.len()], &target)?;
    npz.add(
        &format!("{split}/object_offsets"),
        &[offsets.len()],
        &offsets,
    )?;
    npz.add(
        &format!("{split}/object_category"),
        &[category.len()],
        &category,
    )?;
    npz.add(
        &format!("{split}/object_positions"),
        &[category.len(), 2],
        &positions,
    )
}

fn read_scenes(npz: &mut NpzReader, split: &str, n: usize) -> Result<Vec<SceneInfo>> {
    let path = npz.path().to_owned();
    let n64 = Some(n as u64);
    let (scene, _) = npz.read::<u32>(&format!("{split}/scene"), &[n64])?;
    let (target, _) = npz.read::<u32>(&format!("{split}/target"), &[n64])?;
    let (raw, _) = npz.read::<i64>(&format!("{split}/object_offsets"), &[Some(n as u64 + 1)])?;
    let (category, cshape) = npz.read::<i32>(&format!("{split}/object_category"), &[None])?;
    let (positions, _) = npz.read::<f32>(
        &format!("{split}/object_positions"),
        &[Some(cshape[0]), Some(2)],
    )?;
    let offsets = offsets(&path, &format!("{split}/object_offsets"), &raw, cshape[0])?;
    let names = crate::semantic::CATEGORIES.len() as i32;
    if let Some(bad) = category.iter().find(|&&c| !(0..names).contains(&c)) {
        return Err(Error::file(
            &path,
            format!(
                "array `{split}/object_category`: expected category ids in 0..{names}, found {bad}"
            ),
        ));
    }
    let mut out = Vec::with_capacity(n);
    for g in 0..n {
        let objects: Vec<Object> = (offsets[g]..offsets[g + 1])
            .map(|o| Object {
                category: category[o] as u32,
                position: [positions[2 * o], positions[2 * o + 1]],
            })
            .collect();
        if !objects.iter().any(|o| o.category == target[g]) {
            return Err(Error::file(
                &path,
                format!(
                    "array `{split}/target` [{g}]: expected a category with an object in the scene, found {}",
                    target[g]
                ),
            ));
        }
        out.push(SceneInfo {
            scene: scene[g],
            target: target[g],
            objects,
        });
    }
    Ok(out)
}

fn split_index(s: SplitName) -> usize {
    match s {
        SplitName::Train => 0,
        SplitName::Val => 1,
        SplitName::Test => 2,
    }
}

/// Reads and checks only the metadata of a dataset file.
///
/// # Errors
/// [`Error::File`] when the file is not an e2plan dataset of a supported version.
pub fn read_metadata(npz: &mut NpzReader) -> Result<Metadata> {
    let path = npz.path().to_owned();
    if !npz.contains("metadata") {
        return Err(Error::file(
            &path,
            format!(
                "expected an e2plan dataset with a `metadata` array, found arrays [{}] (a legacy GPPN file? use `e2plan import gppn`)",
                npz.names().join(", ")
            ),
        ));
    }
    let (bytes, _) = npz.read::<u8>("metadata", &[None])?;
    let meta: Metadata = serde_json::from_slice(&bytes).map_err(|e| {
        Error::file(
            &path,
            format!("array `metadata`: expected e2plan dataset JSON, {e}"),
        )
    })?;
    if meta.format != FORMAT_NAME {
        return Err(Error::file(
            &path,
            format!(
                "field `metadata.format`: expected \"{FORMAT_NAME}\", found \"{}\"",
                meta.format
            ),
        ));
    }
    if meta.format_version != FORMAT_VERSION {
        return Err(Error::file(
            &path,
            format!(
                "field `metadata.format_version`: expected {FORMAT_VERSION}, found {} (written by e2plan {})",
                meta.format_version, meta.e2plan_version
            ),
        ));
    }
    Ok(meta)
}

fn write_grid_split<W: std::io::Write + std::io::Seek>(
    npz: &mut NpzWriter<W>,
    split: &str,
    samples: &[Sample],
    m: usize,
) -> std::io::Result<()> {
    let n = samples.len();
    let mut maze = Vec::with_capacity(n * m * m);
    let mut goal = Vec::with_capacity(n * 2);
    let mut values = Vec::with_capacity(n * m * m);
    let mut labels = Vec::with_capacity(n * m * m);
    for s in samples {
        let g = s.graph();
        maze.extend(g.obstacles().iter().map(|&o| u8::from(o)));
        goal.extend([(g.goal() / m) as i64, (g.goal() % m) as i64]);
        values.extend_from_slice(s.values());
        labels.extend((0..g.num_nodes()).map(|i| s.grid_action(i).map_or(-1, |a| a as i8)));
    }
    npz.add(&format!("{split}/maze"), &[n, m, m], &maze)?;
    npz.add(&format!("{split}/goal"), &[n, 2], &goal)?;
    npz.add(&format!("{split}/values"), &[n, m, m], &values)?;
    npz.add(&format!("{split}/labels"), &[n, m, m], &labels)
}

fn read_grid_split(npz: &mut NpzReader, split: &str, m: usize) -> Result<Vec<Sample>> {
    let path = npz.path().to_owned();
    let mm = Some(m as u64);
    let (maze, shape) = npz.read::<u8>(&format!("{split}/maze"), &[None, mm, mm])?;
    let n = shape[0];
    let (goal, _) = npz.read::<i64>(&format!("{split}/goal"), &[Some(n), Some(2)])?;
    let (values, _) = npz.read::<f32>(&format!("{split}/values"), &[Some(n), mm, mm])?;
    let (labels, _) = npz.read::<i8>(&format!("{split}/labels"), &[Some(n), mm, mm])?;
    let cells = m * m;
    let mut samples = Vec::with_capacity(n as usize);
    for k in 0..n as usize {
        let at = |field: &str, msg: String| {
            Error::file(&path, format!("array `{split}/{field}` [{k}]: {msg}"))
        };
        let walls: Vec<bool> = maze[k * cells..(k + 1) * cells]
            .iter()
            .map(|&w| w != 0)
            .collect();
        let (gr, gc) = (goal[2 * k], goal[2 * k + 1]);
        if gr < 0 || gc < 0 {
            return Err(at(
                "goal",
                format!("expected a cell inside the maze, found ({gr}, {gc})"),
            ));
        }
        let maze = Maze::new(m, walls, (gr as usize, gc as usize))
            .map_err(|e| at("goal", e.to_string()))?;
        let graph = maze.to_graph();
        let mut next = Vec::with_capacity(cells);
        for (i, &l) in labels[k * cells..(k + 1) * cells].iter().enumerate() {
            next.push(match l {
                -1 => None,
                a @ 0..=3 => {
                    let (dr, dc) = GridAction::from_index(a as usize).expect("0..4").delta();
                    let (r, c) = ((i / m) as i64 + dr, (i % m) as i64 + dc);
                    if r < 0 || c < 0 || r >= m as i64 || c >= m as i64 {
                        return Err(at(
                            "labels",
                            format!(
                                "cell ({}, {}) has action {a}, which leaves the maze",
                                i / m,
                                i % m
                            ),
                        ));
                    }
                    Some((r as usize * m + c as usize) as u32)
                }
                other => {
                    return Err(at(
                        "labels",
                        format!("expected an action in 0..4 or -1, found {other}"),
                    ));
                }
            });
        }
        let v = values[k * cells..(k + 1) * cells].to_vec();
        samples.push(Sample::new(graph, v, next).map_err(|e| at("labels", e.to_string()))?);
    }
    Ok(samples)
}

fn write_graph_split<W: std::io::Write + std::io::Seek>(
    npz: &mut NpzWriter<W>,
    split: &str,
    samples: &[Sample],
) -> std::io::Result<()> {
    let n = samples.len();
    let nodes: usize = samples.iter().map(|s| s.graph().num_nodes()).sum();
    let edges: usize = samples.iter().map(|s| s.graph().num_edges()).sum();
    let mut node_offsets = vec![0i64];
    let mut edge_offsets = vec![0i64];
    let mut positions: Vec<f32> = Vec::with_capacity(nodes * 2);
    let mut edge_list: Vec<u32> = Vec::with_capacity(edges * 2);
    let mut goal = Vec::with_capacity(n);
    let mut obstacle = Vec::with_capacity(nodes);
    let mut values = Vec::with_capacity(nodes);
    let mut next = Vec::with_capacity(nodes);
    let mut labels = Vec::with_capacity(nodes * 2);
    for s in samples {
        let g = s.graph();
        node_offsets.push(node_offsets.last().unwrap() + g.num_nodes() as i64);
        edge_offsets.push(edge_offsets.last().unwrap() + g.num_edges() as i64);
        positions.extend(g.positions().iter().flatten());
        edge_list.extend(g.edges().iter().flatten());
        goal.push(g.goal() as u32);
        obstacle.extend(g.obstacles().iter().map(|&o| u8::from(o)));
        values.extend_from_slice(s.values());
        next.extend(s.next().iter().map(|x| x.map_or(-1, |j| j as i32)));
        labels.extend((0..g.num_nodes()).flat_map(|i| s.label(i).unwrap_or([f32::NAN; 2])));
    }
    npz.add(&format!("{split}/node_offsets"), &[n + 1], &node_offsets)?;
    npz.add(&format!("{split}/edge_offsets"), &[n + 1], &edge_offsets)?;
    npz.add(&format!("{split}/positions"), &[nodes, 2], &positions)?;
    npz.add(&format!("{split}/edges"), &[edges, 2], &edge_list)?;
    npz.add(&format!("{split}/goal"), &[n], &goal)?;
    npz.add(&format!("{split}/obstacle"), &[nodes], &obstacle)?;
    npz.add(&format!("{split}/values"), &[nodes], &values)?;
    npz.add(&format!("{split}/next"), &[nodes], &next)?;
    npz.add(&format!("{split}/labels"), &[nodes, 2], &labels)
}

fn offsets(path: &Path, name: &str, raw: &[i64], total: u64) -> Result<Vec<usize>> {
    let ok = raw.first() == Some(&0)
        && raw.last() == Some(&(total as i64))
        && raw.windows(2).all(|w| w[0] <= w[1]);
    if !ok {
        return Err(Error::file(
            path,
            format!(
                "array `{name}`: expected non-decreasing offsets from 0 to {total}, found {:?}…",
                &raw[..raw.len().min(4)]
            ),
        ));
    }
    Ok(raw.iter().map(|&x| x as usize).collect())
}

fn read_graph_split(npz: &mut NpzReader, split: &str) -> Result<Vec<Sample>> {
    let path = npz.path().to_owned();
    let name = |a: &str| format!("{split}/{a}");
    let (positions, pshape) = npz.read::<f32>(&name("positions"), &[None, Some(2)])?;
    let (edges, eshape) = npz.read::<u32>(&name("edges"), &[None, Some(2)])?;
    let (raw_nodes, oshape) = npz.read::<i64>(&name("node_offsets"), &[None])?;
    let n = oshape[0].checked_sub(1).ok_or_else(|| {
        Error::file(
            &path,
            format!(
                "array `{}`: expected at least one entry, found none",
                name("node_offsets")
            ),
        )
    })?;
    let (raw_edges, _) = npz.read::<i64>(&name("edge_offsets"), &[Some(n + 1)])?;
    let node_offsets = offsets(&path, &name("node_offsets"), &raw_nodes, pshape[0])?;
    let edge_offsets = offsets(&path, &name("edge_offsets"), &raw_edges, eshape[0])?;
    let total = Some(pshape[0]);
    let (goal, _) = npz.read::<u32>(&name("goal"), &[Some(n)])?;
    let (obstacle, _) = npz.read::<u8>(&name("obstacle"), &[total])?;
    let (values, _) = npz.read::<f32>(&name("values"), &[total])?;
    let (next, _) = npz.read::<i32>(&name("next"), &[total])?;
    let mut samples = Vec::with_capacity(n as usize);
    for k in 0..n as usize {
        let (a, b) = (node_offsets[k], node_offsets[k + 1]);
        let (ea, eb) = (edge_offsets[k], edge_offsets[k + 1]);
        let at = |msg: String| Error::file(&path, format!("split `{split}`, graph {k}: {msg}"));
        let pos: Vec<[f32; 2]> = positions[2 * a..2 * b]
            .chunks_exact(2)
            .map(|p| [p[0], p[1]])
            .collect();
        let e: Vec<[u32; 2]> = edges[2 * ea..2 * eb]
            .chunks_exact(2)
            .map(|p| [p[0], p[1]])
            .collect();
        let obs: Vec<bool> = obstacle[a..b].iter().map(|&o| o != 0).collect();
        let graph = Graph::new(pos, e, goal[k], obs).map_err(|e| at(e.to_string()))?;
        let nx: Vec<Option<u32>> = next[a..b]
            .iter()
            .map(|&j| (j >= 0).then_some(j as u32))
            .collect();
        if let Some(bad) = next[a..b]
            .iter()
            .find(|&&j| j < -1 || j as i64 >= (b - a) as i64)
        {
            return Err(at(format!(
                "array `next`: expected local node indices or -1, found {bad}"
            )));
        }
        samples.push(Sample::new(graph, values[a..b].to_vec(), nx).map_err(|e| at(e.to_string()))?);
    }
    Ok(samples)
}
