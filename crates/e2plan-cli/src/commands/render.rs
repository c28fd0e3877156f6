//! `e2plan render`: a picture of one maze or graph, or an ASCII maze; with `--views`, a
//! node's camera views beside its maze.

use std::path::PathBuf;

use clap::Args;
use e2plan_worlds::WorldKind;

use crate::files::{Pick, check_out, pick};
use crate::plot::{ViewsPicture, ascii_maze, draw_graph, draw_maze, draw_views, write_picture};
use crate::{CliError, CliResult};

/// `e2plan render`.
#[derive(Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub pick: Pick,
    /// Output PNG (written atomically).
    #[arg(long, required_unless_present = "ascii")]
    pub out: Option<PathBuf>,
    /// Print the maze in the terminal instead (arrows, █ walls, G goal).
    #[arg(long)]
    pub ascii: bool,
    /// A views file of the layout (`scripts/miniworld_render.py`): draw `--node`'s views
    /// beside the maze.
    #[arg(long, requires = "node", conflicts_with = "ascii")]
    pub views: Option<PathBuf>,
    /// The node whose views `--views` draws (a free node; for grid layouts `row·m + col`).
    #[arg(long, requires = "views")]
    pub node: Option<usize>,
}

fn render_views(args: &RenderArgs, views_path: &std::path::Path, node: usize) -> CliResult {
    let out = args
        .out
        .as_ref()
        .expect("clap requires --out without --ascii");
    check_out(out)?;
    let data = e2plan_worlds::Dataset::read(&args.pick.file)?;
    let split: e2plan_worlds::SplitName = args.pick.split.parse()?;
    let samples = data.split(split);
    let sample = samples.get(args.pick.index).ok_or_else(|| {
        CliError(format!(
            "--index: expected a graph index below {} (the {} split of {}), found {}",
            samples.len(),
            split.name(),
            args.pick.file.display(),
            args.pick.index
        ))
    })?;
    let mut views = e2plan_worlds::Views::open(views_path, &data)?;
    let e2plan_worlds::ViewKind::Images { height, width } = views.kind() else {
        return Err(CliError(format!(
            "--views: expected a views file of images to draw, found {} ({}): they have no picture",
            views.kind(),
            views_path.display()
        )));
    };
    let n = sample.graph().num_nodes();
    let row = (node < n)
        .then(|| views.row(split, args.pick.index, node))
        .flatten()
        .ok_or_else(|| {
            CliError(format!(
                "--node: expected a rendered (free) node of graph {} in 0..{n}, found {node}{}",
                args.pick.index,
                if node < n { ", which is a wall" } else { "" }
            ))
        })?;
    let e2plan_worlds::ViewData::Bytes(block) = views.block(split, args.pick.index)? else {
        unreachable!("a views file of images holds bytes")
    };
    let per_node = views.views_per_node() * views.kind().per_view();
    let grid_walls: Vec<bool>;
    let maze = match (data.meta.grid_size, data.walls_of(split, args.pick.index)) {
        (Some(m), _) => {
            grid_walls = sample.graph().obstacles().to_vec();
            (m, grid_walls.as_slice())
        }
        (None, Some(w)) => (data.meta.layout_maze_size().expect("a graph layout"), w),
        (None, None) => unreachable!("Views::open accepts only layouts"),
    };
    let meta = views.meta().clone();
    write_picture(out, |tmp| {
        draw_views(
            &ViewsPicture {
                sample,
                maze,
                node,
                views: &block[row * per_node..(row + 1) * per_node],
                order: &meta.view_order,
                image: (height, width),
            },
            tmp,
        )
    })?;
    say!("wrote {}", out.display());
    Ok(())
}

/// `e2plan render`.
pub fn run(args: &RenderArgs) -> CliResult {
    if let (Some(views), Some(node)) = (&args.views, args.node) {
        return render_views(args, views, node);
    }
    let picked = pick(&args.pick)?;
    let sample = picked.sample();
    let world = picked.world;
    if args.ascii {
        let m = picked.grid_size.filter(|_| world == WorldKind::GridWorld).ok_or_else(|| {
            CliError(format!(
                "{}: --ascii expected a grid-world dataset, found a {} dataset (use --out picture.png)",
                args.pick.file.display(),
                world.name()
            ))
        })?;
        say_raw!("{}", ascii_maze(sample, m));
        return Ok(());
    }
    let out = args
        .out
        .as_ref()
        .expect("clap requires --out without --ascii");
    check_out(out)?;
    let labels: Vec<Option<[f32; 2]>> = (0..sample.graph().num_nodes())
        .map(|i| sample.label(i))
        .collect();
    write_picture(out, |tmp| match (world, picked.grid_size) {
        (WorldKind::GridWorld, Some(m)) => draw_maze(sample, m, tmp),
        _ => draw_graph(sample, &labels, None, tmp),
    })?;
    say!("wrote {}", out.display());
    Ok(())
}
