//! `e2plan inspect`: counts, shapes, metadata, reachability and the label ceiling of a
//! dataset or a JSON graph.

use std::path::PathBuf;

use clap::Args;
use e2plan_worlds::metric::{Budget, evaluate};
use e2plan_worlds::npz::NpzReader;
use e2plan_worlds::{ActionField, Dataset, EvalReport, Sample, SplitName, ViewKind, WorldKind};
use serde::Serialize;

use crate::files::{Pick, is_json, pick};
use crate::{CliError, CliResult};

/// `e2plan inspect`.
#[derive(Args)]
pub struct InspectArgs {
    /// The dataset file.
    pub file: PathBuf,
    /// Seed of the rollout's random starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// A views file rendered from this layout (`scripts/miniworld_render.py`): checked
    /// against the layout and summarised.
    #[arg(long)]
    pub views: Option<PathBuf>,
}

#[derive(Serialize)]
struct ViewsSummary {
    file: PathBuf,
    layout_id: String,
    view_order: Vec<String>,
    /// `[height, width, 3]` for images, `[width]` for precomputed features.
    #[serde(skip_serializing_if = "Option::is_none")]
    image: Option<[usize; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    features: Option<usize>,
    rendered: [usize; 3],
    renderer: serde_json::Value,
}

fn summarise_views(path: &std::path::Path, data: &Dataset) -> Result<ViewsSummary, CliError> {
    let views = e2plan_worlds::Views::open(path, data)?;
    let m = views.meta();
    Ok(ViewsSummary {
        file: path.to_owned(),
        layout_id: m.layout_id.clone(),
        view_order: m.view_order.clone(),
        image: match views.kind() {
            ViewKind::Images { height, width } => Some([height, width, 3]),
            ViewKind::Features { .. } => None,
        },
        features: match views.kind() {
            ViewKind::Images { .. } => None,
            ViewKind::Features { width } => Some(width),
        },
        rendered: SplitName::ALL.map(|s| views.rendered(s)),
        renderer: m.extra.get("renderer").cloned().unwrap_or_default(),
    })
}

/// The expert's own labels as the action field the metric scores.
pub fn expert_field(world: WorldKind, s: &Sample) -> ActionField {
    match world {
        WorldKind::GridWorld => ActionField::expert_discrete(s),
        WorldKind::GraphWorld => ActionField::expert_continuous(s),
    }
}

#[derive(Serialize)]
struct SplitSummary {
    split: &'static str,
    graphs: usize,
    nodes_per_graph: f64,
    edges_per_graph: f64,
    obstacles_per_graph: f64,
    reachable_fraction: f64,
    label_ceiling: EvalReport,
}

fn summarise(
    world: WorldKind,
    name: SplitName,
    samples: &[Sample],
    seed: u64,
) -> Result<SplitSummary, CliError> {
    let n = samples.len().max(1) as f64;
    let fields: Vec<ActionField> = samples.iter().map(|s| expert_field(world, s)).collect();
    Ok(SplitSummary {
        split: name.name(),
        graphs: samples.len(),
        nodes_per_graph: samples.iter().map(|s| s.graph().num_nodes()).sum::<usize>() as f64 / n,
        edges_per_graph: samples.iter().map(|s| s.graph().num_edges()).sum::<usize>() as f64 / n,
        obstacles_per_graph: samples
            .iter()
            .map(|s| s.graph().num_obstacles())
            .sum::<usize>() as f64
            / n,
        reachable_fraction: samples.iter().map(Sample::reachable_fraction).sum::<f64>() / n,
        label_ceiling: evaluate(samples, &fields, seed, Budget::TwiceNodes)?,
    })
}

/// `e2plan inspect`.
pub fn run(args: &InspectArgs) -> CliResult {
    if is_json(&args.file) {
        return inspect_graph(args);
    }
    let dataset = Dataset::read(&args.file)?;
    let arrays = NpzReader::open(&args.file)?.infos()?;
    let world = dataset.meta.world;
    let splits: Vec<SplitSummary> = SplitName::ALL
        .iter()
        .map(|&s| summarise(world, s, dataset.split(s), args.seed))
        .collect::<Result<_, _>>()?;
    let views = match &args.views {
        Some(path) => Some(summarise_views(path, &dataset)?),
        None => None,
    };
    if args.json {
        let v = serde_json::json!({
            "file": args.file, "metadata": dataset.meta, "splits": splits, "arrays": arrays,
            "views": views,
        });
        say!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let m = &dataset.meta;
    say!("file            {}", args.file.display());
    say!(
        "format          {} v{} (written by e2plan {})",
        m.format,
        m.format_version,
        m.e2plan_version
    );
    say!(
        "world           {}{}",
        world.name(),
        m.grid_size.map(|s| format!(" {s}×{s}")).unwrap_or_default()
    );
    say!(
        "seed            {}",
        m.seed.map_or("none (imported)".into(), |s| s.to_string())
    );
    say!("action order    {}", m.action_order);
    say!("obstacle rule   {}", m.obstacle_rule.name());
    say!("generator       {}", serde_json::to_string(&m.generator)?);
    if let e2plan_worlds::dataset::Generator::MiniworldSemantic(c) = &m.generator {
        say!(
            "semantic        level {:?}, {} graphs per maze, success within {} of path length of the goal (the ceiling below counts reaching the goal node itself)",
            c.level,
            c.graphs_per_maze,
            c.success_radius
        );
    }
    if let Some(l) = &m.layout {
        say!(
            "layout          {} {} ({} draws rejected by the generator's rules)",
            l.kind.name(),
            l.layout_id,
            l.rejected
        );
    }
    say!();
    say!(
        "{:<6} {:>7} {:>7} {:>8} {:>6} {:>10}   {:>22} {:>11} {:>7}",
        "split",
        "graphs",
        "nodes",
        "edges",
        "obst",
        "reachable",
        "expert success (rand)",
        "(all start)",
        "SPL"
    );
    for s in &splits {
        if s.graphs == 0 {
            say!("{:<6} {:>7} {:>7}", s.split, 0, "–");
            continue;
        }
        let c = &s.label_ceiling;
        say!(
            "{:<6} {:>7} {:>7.1} {:>8.1} {:>6.1} {:>9.2}%   {:>21.2}% {:>10.2}% {:>7.4}",
            s.split,
            s.graphs,
            s.nodes_per_graph,
            s.edges_per_graph,
            s.obstacles_per_graph,
            100.0 * s.reachable_fraction,
            100.0 * c.success_rate,
            100.0 * c.success_rate_all_starts,
            c.spl
        );
    }
    say!();
    say!(
        "expert success = the label ceiling: the rollout of the expert's own labels (docs/worlds.md)."
    );
    say!();
    say!("{:<22} {:<6} shape", "array", "dtype");
    for a in arrays {
        say!("{:<22} {:<6} {:?}", a.name, a.dtype, a.shape);
    }
    if let Some(v) = views {
        say!();
        say!("views           {}", v.file.display());
        say!("layout_id       {} (matches the dataset)", v.layout_id);
        let each = match (v.image, v.features) {
            (Some([h, w, c]), _) => format!("{h}×{w}×{c} HWC u8"),
            (None, Some(f)) => format!("precomputed features, {f} f32 each"),
            (None, None) => unreachable!("Views::open reads one of them"),
        };
        say!(
            "per node        {} views ({}), {each}",
            v.view_order.len(),
            v.view_order.join(", "),
        );
        say!(
            "rendered nodes  {} train / {} val / {} test (wall cells and obstacle nodes have none: their missing images reveal occupancy)",
            v.rendered[0],
            v.rendered[1],
            v.rendered[2]
        );
        let r = &v.renderer;
        if !r.is_null() {
            say!(
                "renderer        {}, {} MSAA samples, miniworld {}",
                r["gl_renderer"].as_str().unwrap_or("?"),
                r["msaa_samples"],
                r["miniworld"].as_str().unwrap_or("?")
            );
        }
    }
    Ok(())
}

/// `e2plan inspect G.json`: one user graph, scored with its labels (or the expert's).
fn inspect_graph(args: &InspectArgs) -> CliResult {
    let picked = pick(&Pick {
        file: args.file.clone(),
        split: "test".into(),
        index: 0,
    })?;
    let summary = summarise(
        WorldKind::GraphWorld,
        SplitName::Test,
        std::slice::from_ref(&picked.sample),
        args.seed,
    )?;
    if args.json {
        say!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "file": args.file, "graph": summary })
            )?
        );
    } else {
        let c = &summary.label_ceiling;
        say!("file            {}", args.file.display());
        say!("nodes           {}", summary.nodes_per_graph);
        say!("edges           {}", summary.edges_per_graph);
        say!("obstacles       {}", summary.obstacles_per_graph);
        say!(
            "reachable       {:.2}% of free nodes",
            100.0 * summary.reachable_fraction
        );
        say!(
            "label rollout   {:.2}% of {} valid starts reach the goal, action agreement {:.2}%",
            100.0 * c.success_rate_all_starts,
            c.starts,
            100.0 * c.action_agreement
        );
    }
    Ok(())
}
