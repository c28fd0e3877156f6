//! Seeded dataset generation for Grid World, Graph World and the visual layouts, parallel over both cores and
//! deterministic: every candidate draws from its own stream `(seed, world, split, index)`, so
//! the thread count never changes the result.
//!
//! Splits are generated in the order test, val, train. Grid World deduplicates mazes across
//! the whole dataset (so train is deduplicated against val and test) and rejects mazes whose
//! walls plus unreachable cells cover at least half the grid. Graph World regenerates a graph
//! (next attempt stream) whose goal no free node can reach, so every graph has a valid start.

use std::collections::HashSet;

use rayon::prelude::*;

use crate::dataset::{Dataset, Generator, Metadata, SplitName, SplitSizes, WorldKind};
use crate::error::{Error, Result};
use crate::expert::{ObstacleRule, solve, solve_labelled};
use crate::graph_world::{GraphWorldConfig, generate_graph};
use crate::grid::{GridWorldConfig, generate_maze};
use crate::layout::{
    Layout, LayoutKind, MiniworldGraphConfig, layout_id, miniworld_graph_candidate,
};
use crate::sample::Sample;
use crate::seed::{Purpose, stream};
use crate::semantic::{MiniworldSemanticConfig, SceneInfo, semantic_graph, semantic_scene};

fn split_id(s: SplitName) -> u64 {
    match s {
        SplitName::Train => 0,
        SplitName::Val => 1,
        SplitName::Test => 2,
    }
}

const GENERATION_ORDER: [SplitName; 3] = [SplitName::Test, SplitName::Val, SplitName::Train];

fn count(sizes: SplitSizes, s: SplitName) -> usize {
    match s {
        SplitName::Train => sizes.train,
        SplitName::Val => sizes.val,
        SplitName::Test => sizes.test,
    }
}

/// Generates a Grid World dataset. `progress` is called with the number of mazes accepted.
///
/// # Errors
/// [`Error::Parameter`] for a bad size; [`Error::Generation`] when the maze space is too small
/// to give that many unique mazes.
pub fn grid_world(
    config: &GridWorldConfig,
    sizes: SplitSizes,
    seed: u64,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Dataset> {
    config.validate()?;
    let m = config.size;
    let sentinel = -((m * m) as f32);
    let mut seen: HashSet<Vec<u64>> = HashSet::new();
    let mut out: [Vec<Sample>; 3] = Default::default();
    for split in GENERATION_ORDER {
        let want = count(sizes, split);
        let max_attempts = 100 * want as u64 + 10_000;
        let mut accepted = Vec::with_capacity(want);
        let mut attempt = 0u64;
        while accepted.len() < want {
            if attempt >= max_attempts {
                return Err(Error::Generation(format!(
                    "found only {} unique {m}×{m} mazes for the {} split after {attempt} attempts (asked for {want}); use a larger --size or fewer mazes",
                    accepted.len(),
                    split.name()
                )));
            }
            let batch = ((want - accepted.len()) as u64 * 5 / 4 + 16).min(max_attempts - attempt);
            let candidates: Vec<Option<(Vec<u64>, Sample)>> = (attempt..attempt + batch)
                .into_par_iter()
                .map(|a| {
                    let mut rng = stream(seed, Purpose::GridWorld, split_id(split), a);
                    let maze = generate_maze(m, &mut rng);
                    let graph = maze.to_graph();
                    let solution = solve(&graph, ObstacleRule::Symmetric, &mut rng);
                    let sample = Sample::from_expert(graph, &solution, sentinel);
                    let blocked = (0..m * m).filter(|&i| !sample.is_reachable(i)).count();
                    (2 * blocked < m * m).then(|| (layout_key(maze.walls()), sample))
                })
                .collect();
            attempt += batch;
            for (key, sample) in candidates.into_iter().flatten() {
                if accepted.len() == want {
                    break;
                }
                if seen.insert(key) {
                    accepted.push(sample);
                    progress(1);
                }
            }
        }
        out[split_id(split) as usize] = accepted;
    }
    let [train, val, test] = out;
    let meta = Metadata::new(
        WorldKind::GridWorld,
        Some(m),
        Some(seed),
        ObstacleRule::Symmetric,
        Generator::GridWorld(config.clone()),
    );
    Ok(Dataset::new(meta, train, val, test))
}

/// The 0/1 wall layout packed into bits: the deduplication key.
fn layout_key(walls: &[bool]) -> Vec<u64> {
    walls
        .chunks(64)
        .map(|c| {
            c.iter()
                .enumerate()
                .fold(0u64, |acc, (i, &w)| acc | (u64::from(w) << i))
        })
        .collect()
}

/// Draws Graph World graph `index` of a split: the first attempt whose goal some free node
/// can reach.
///
/// # Errors
/// [`Error::Parameter`] for bad parameters; [`Error::Generation`] after 1000 failed attempts
/// (e.g. absurdly sparse graphs).
pub fn graph_world_sample(
    config: &GraphWorldConfig,
    seed: u64,
    split: SplitName,
    index: usize,
) -> Result<Sample> {
    config.validate()?;
    for attempt in 0..1000 {
        let stream_id = (split_id(split) << 48) | index as u64;
        let mut rng = stream(seed, Purpose::GraphWorld, stream_id, attempt);
        let graph = generate_graph(config, &mut rng);
        let solution = solve_labelled(&graph, config.obstacle_rule, config.label_rule, &mut rng);
        let sample = Sample::from_expert(graph, &solution, f32::NEG_INFINITY);
        if !sample.valid_starts().is_empty() {
            return Ok(sample);
        }
    }
    Err(Error::Generation(format!(
        "graph {index} of the {} split: no graph with a reachable goal in 1000 attempts (N = {}, k = {})",
        split.name(),
        config.nodes,
        config.k
    )))
}

/// Generates a Graph World dataset. `progress` is called with the number of graphs done.
///
/// # Errors
/// [`Error::Parameter`] for bad parameters; [`Error::Generation`] as [`graph_world_sample`].
pub fn graph_world(
    config: &GraphWorldConfig,
    sizes: SplitSizes,
    seed: u64,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Dataset> {
    config.validate()?;
    let mut out: [Vec<Sample>; 3] = Default::default();
    for split in GENERATION_ORDER {
        let samples: Result<Vec<Sample>> = (0..count(sizes, split))
            .into_par_iter()
            .map(|i| {
                let s = graph_world_sample(config, seed, split, i);
                progress(1);
                s
            })
            .collect();
        out[split_id(split) as usize] = samples?;
    }
    let [train, val, test] = out;
    let meta = Metadata::new(
        WorldKind::GraphWorld,
        None,
        Some(seed),
        config.obstacle_rule,
        Generator::GraphWorld(config.clone()),
    );
    Ok(Dataset::new(meta, train, val, test))
}

/// Generates a Miniworld grid layout: the Grid World dataset of `config`, marked as a layout
/// with its identifier (`docs/visual.md`).
///
/// # Errors
/// As [`grid_world`].
pub fn miniworld_grid(
    config: &GridWorldConfig,
    sizes: SplitSizes,
    seed: u64,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Dataset> {
    let mut data = grid_world(config, sizes, seed, progress)?;
    data.meta.layout = Some(Layout {
        kind: LayoutKind::MiniworldGrid,
        layout_id: layout_id(&(LayoutKind::MiniworldGrid, config, seed, sizes)),
        rejected: 0,
    });
    Ok(data)
}

/// Generates a Miniworld-Graph layout: per graph a fresh maze and the graph in it, drawn
/// again (next attempt stream) while its goal reaches fewer than
/// [`MiniworldGraphConfig::min_goal_component`] of the free nodes; the metadata counts the
/// rejected draws.
///
/// # Errors
/// [`Error::Parameter`] for bad parameters; [`Error::Generation`] when 1000 draws in a row
/// are rejected.
pub fn miniworld_graph(
    config: &MiniworldGraphConfig,
    sizes: SplitSizes,
    seed: u64,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Dataset> {
    config.validate()?;
    let mut out: [Vec<Sample>; 3] = Default::default();
    let mut walls: [Vec<Vec<bool>>; 3] = Default::default();
    let mut rejected = 0u64;
    for split in GENERATION_ORDER {
        let drawn: Result<Vec<(u64, Vec<bool>, Sample)>> = (0..count(sizes, split))
            .into_par_iter()
            .map(|i| {
                let stream_id = (split_id(split) << 48) | i as u64;
                for attempt in 0..1000u64 {
                    let mut rng = stream(seed, Purpose::MiniworldGraph, stream_id, attempt);
                    if let Some((w, s)) = miniworld_graph_candidate(config, &mut rng) {
                        progress(1);
                        return Ok((attempt, w, s));
                    }
                }
                Err(Error::Generation(format!(
                    "graph {i} of the {} split: 1000 draws in a row had a goal reaching fewer than {} of the free nodes (m = {}, N = {}, k = {})",
                    split.name(),
                    config.min_goal_component,
                    config.maze_size,
                    config.nodes,
                    config.k
                )))
            })
            .collect();
        for (r, w, s) in drawn? {
            rejected += r;
            walls[split_id(split) as usize].push(w);
            out[split_id(split) as usize].push(s);
        }
    }
    let [train, val, test] = out;
    let meta = layout_metadata(
        LayoutKind::MiniworldGraph,
        Generator::MiniworldGraph(config.clone()),
        layout_id(&(LayoutKind::MiniworldGraph, config, seed, sizes)),
        seed,
        rejected,
    );
    Ok(Dataset::new(meta, train, val, test).with_walls(walls))
}

/// Generates a Miniworld-Semantic layout: `sizes` counts **mazes** ("scenes") per split, each
/// with [`MiniworldSemanticConfig::graphs_per_maze`] graphs, so train, validation and test
/// share no maze (as the paper's scene split). A maze too small for its objects, and a graph
/// whose largest component is too small or whose target no node sees, are drawn again (next
/// attempt stream) and counted in the metadata.
///
/// # Errors
/// [`Error::Parameter`] for bad parameters; [`Error::Generation`] after 1000 failed draws in
/// a row.
pub fn miniworld_semantic(
    config: &MiniworldSemanticConfig,
    sizes: SplitSizes,
    seed: u64,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Dataset> {
    config.validate()?;
    let mut out: [Vec<Sample>; 3] = Default::default();
    let mut walls: [Vec<Vec<bool>>; 3] = Default::default();
    let mut scenes: [Vec<SceneInfo>; 3] = Default::default();
    let mut rejected = 0u64;
    let failed = |what: String| {
        Error::Generation(format!(
            "{what}: 1000 draws in a row were rejected (m = {}, N = {}, k = {})",
            config.maze_size, config.nodes, config.k
        ))
    };
    for split in GENERATION_ORDER {
        type Drawn = (
            u64,
            Vec<bool>,
            Vec<(u32, Sample)>,
            Vec<crate::semantic::Object>,
        );
        let drawn: Result<Vec<Drawn>> = (0..count(sizes, split))
            .into_par_iter()
            .map(|maze| {
                let stream_id = (split_id(split) << 48) | maze as u64;
                let mut redrawn = 0u64;
                let (w, objects) = (0..1000u64)
                    .find_map(|attempt| {
                        let mut rng = stream(seed, Purpose::MiniworldSemantic, stream_id, attempt);
                        let scene = semantic_scene(config, &mut rng);
                        redrawn += u64::from(scene.is_none());
                        scene
                    })
                    .ok_or_else(|| failed(format!("maze {maze} of the {} split", split.name())))?;
                let mut graphs = Vec::with_capacity(config.graphs_per_maze);
                for g in 0..config.graphs_per_maze as u64 {
                    let graph = (0..1000u64)
                        .find_map(|attempt| {
                            let b = ((g + 1) << 32) | attempt;
                            let mut rng = stream(seed, Purpose::MiniworldSemantic, stream_id, b);
                            let graph = semantic_graph(config, &w, &objects, &mut rng);
                            redrawn += u64::from(graph.is_none());
                            graph
                        })
                        .ok_or_else(|| {
                            failed(format!(
                                "graph {g} of maze {maze} of the {} split",
                                split.name()
                            ))
                        })?;
                    graphs.push(graph);
                }
                progress(1);
                Ok((redrawn, w, graphs, objects))
            })
            .collect();
        let at = split_id(split) as usize;
        for (maze, (r, w, graphs, objects)) in drawn?.into_iter().enumerate() {
            rejected += r;
            for (target, sample) in graphs {
                walls[at].push(w.clone());
                scenes[at].push(SceneInfo {
                    scene: maze as u32,
                    target,
                    objects: objects.clone(),
                });
                out[at].push(sample);
            }
        }
    }
    let [train, val, test] = out;
    let meta = layout_metadata(
        LayoutKind::MiniworldSemantic,
        Generator::MiniworldSemantic(config.clone()),
        layout_id(&(LayoutKind::MiniworldSemantic, config, seed, sizes)),
        seed,
        rejected,
    );
    Ok(Dataset::new(meta, train, val, test)
        .with_walls(walls)
        .with_scenes(scenes))
}

/// The metadata of a graph layout: Graph World's, marked as the layout `kind`.
fn layout_metadata(
    kind: LayoutKind,
    generator: Generator,
    layout_id: String,
    seed: u64,
    rejected: u64,
) -> Metadata {
    let mut meta = Metadata::new(
        WorldKind::GraphWorld,
        None,
        Some(seed),
        ObstacleRule::Symmetric,
        generator,
    );
    meta.layout = Some(Layout {
        kind,
        layout_id,
        rejected,
    });
    meta
}
