//! `e2plan export-graph`: one graph of a dataset as JSON.

use crate::CliResult;
use crate::files::{Pick, pick};

/// `e2plan export-graph`.
pub fn run(args: &Pick) -> CliResult {
    let picked = pick(args)?;
    let json = e2plan_worlds::GraphJson::from_sample(picked.sample());
    say!("{}", serde_json::to_string(&json)?);
    Ok(())
}
