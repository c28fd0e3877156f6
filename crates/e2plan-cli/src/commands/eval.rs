//! `e2plan eval`: trained runs scored with the paper's metric, mean ± std over runs.

use std::path::PathBuf;

use clap::Args;
use e2plan_planners::burn::module::Module;
use e2plan_planners::{Backend, Run, calibration_batches, recalibrate_batch_norm, score};
use e2plan_worlds::{Dataset, EvalReport, SplitName};

use crate::{CliError, CliResult};

/// `e2plan eval`.
#[derive(Args)]
pub struct EvalArgs {
    /// Run directories (several: mean ± std over them, e.g. one per seed).
    #[arg(long, required = true)]
    pub run: Vec<PathBuf>,
    /// The dataset file.
    #[arg(long)]
    pub data: PathBuf,
    /// train, val or test.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Seed of the rollout starts.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// cpu (burn-flex) or wgpu (a GPU; needs a build with `--features wgpu`).
    #[arg(long, value_enum, default_value_t = Backend::Cpu)]
    pub device: Backend,
    /// Precise batch norm: re-estimate each run's batch-norm statistics with this many
    /// training-mode passes over batches of the dataset's training split before scoring
    /// (0 = off: the statistics saved with the checkpoint).
    #[arg(long, default_value_t = 0)]
    pub precise_bn: usize,
    /// Score the last checkpoint instead of the best one.
    #[arg(long)]
    pub last: bool,
}

fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (mean, var.sqrt())
}

/// `e2plan eval`.
pub fn run(args: &EvalArgs) -> CliResult {
    let split: SplitName = args.split.parse()?;
    let data = Dataset::read(&args.data)?;
    if data.split(split).is_empty() {
        return Err(CliError(format!(
            "{}: expected graphs in the {} split to score, found none",
            args.data.display(),
            split.name()
        )));
    }
    let device = args.device.device()?;
    let mut reports = Vec::new();
    for dir in &args.run {
        let run = Run::open(dir)?;
        let mut model = if args.last {
            run.last_model(&device)?
        } else {
            run.best_model(&device)?
        };
        if args.precise_bn > 0 {
            let cfg = &run.config;
            let train = cfg.planner.prepare(&data.train, cfg.seed)?;
            let batches = calibration_batches(&train, cfg.optimizer.batch_size, cfg.seed, 0);
            let training = args.device.training_device()?;
            model = recalibrate_batch_norm(&model, &batches, args.precise_bn, &training)
                .valid()
                .fork(&device);
        }
        reports.push(score(
            &run.config.planner,
            &model,
            data.split(split),
            args.seed,
            &device,
        )?);
    }
    let field = |f: fn(&EvalReport) -> f64| mean_std(&reports.iter().map(f).collect::<Vec<_>>());
    let rows = [
        ("success_rate", field(|r| r.success_rate)),
        (
            "success_rate_all_starts",
            field(|r| r.success_rate_all_starts),
        ),
        ("spl", field(|r| r.spl)),
        ("action_agreement", field(|r| r.action_agreement)),
    ];
    if args.json {
        let summary: serde_json::Map<String, serde_json::Value> = rows
            .iter()
            .map(|(k, (m, s))| (k.to_string(), serde_json::json!({ "mean": m, "std": s })))
            .collect();
        say!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "runs": args.run, "split": split.name(), "reports": reports, "summary": summary })
            )?
        );
    } else {
        say!(
            "{} run(s) on the {} split of {} ({} graphs), rollout seed {}:",
            reports.len(),
            split.name(),
            args.data.display(),
            data.split(split).len(),
            args.seed
        );
        for (k, (m, s)) in rows {
            let pct = k != "spl";
            let scale = if pct { 100.0 } else { 1.0 };
            say!(
                "  {k:<25} {:.2} ± {:.2}{}",
                scale * m,
                scale * s,
                if pct { " %" } else { "" }
            );
        }
    }
    Ok(())
}
