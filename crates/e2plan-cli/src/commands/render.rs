//! `e2plan render`: a picture of one maze or graph, or an ASCII maze.

use std::path::PathBuf;

use clap::Args;
use e2plan_worlds::WorldKind;

use crate::files::{Pick, check_out, pick};
use crate::plot::{ascii_maze, draw_graph, draw_maze, write_picture};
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
}

/// `e2plan render`.
pub fn run(args: &RenderArgs) -> CliResult {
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
