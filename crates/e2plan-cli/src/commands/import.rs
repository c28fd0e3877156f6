//! `e2plan import gppn`: a legacy GPPN maze file into e2plan's format.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use e2plan_worlds::gppn::GppnActionOrder;

use super::generate::summary;
use crate::files::{check_out, same_file};
use crate::{CliError, CliResult};

/// `e2plan import gppn`.
#[derive(Args)]
pub struct GppnArgs {
    /// The legacy GPPN .npz file.
    pub file: PathBuf,
    /// Output dataset file.
    #[arg(long)]
    pub out: PathBuf,
    /// The file's policy action order: auto (detect from the labels), news or 4abs-cc.
    #[arg(long, default_value = "auto")]
    pub action_order: String,
    /// Print a JSON summary instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `e2plan import gppn`.
pub fn run(args: &GppnArgs) -> CliResult {
    let started = Instant::now();
    let order: GppnActionOrder = args.action_order.parse()?;
    check_out(&args.out)?;
    if same_file(&args.file, &args.out) {
        return Err(CliError(format!(
            "{}: expected an output other than the input file, found the input itself",
            args.out.display()
        )));
    }
    let imp = e2plan_worlds::gppn::import_gppn(&args.file, order)?;
    imp.dataset.write(&args.out)?;
    if args.json {
        let v = serde_json::json!({
            "out": args.out, "layout": imp.layout, "action_order": imp.action_order.name(),
            "optimal_label_fraction": imp.optimal_fraction, "metadata": imp.dataset.meta,
        });
        say!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        say!(
            "{}: GPPN {} layout, action order {}, {:.2} % of labels are shortest-path moves",
            args.file.display(),
            imp.layout,
            imp.action_order.name(),
            100.0 * imp.optimal_fraction
        );
        summary(
            &imp.dataset,
            &args.out,
            started.elapsed().as_secs_f64(),
            false,
        )?;
    }
    Ok(())
}
