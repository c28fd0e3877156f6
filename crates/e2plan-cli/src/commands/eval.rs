//! `e2plan eval`: trained runs scored with the paper's metric, mean ± std over runs.

use std::path::PathBuf;

use clap::Args;
use e2plan_planners::burn::module::Module;
use e2plan_planners::{
    Backend, MapReport, Run, Walls, calibration_batches, map_scores, recalibrate_batch_norm,
    score_with,
};
use e2plan_worlds::{Dataset, EvalReport, SplitName};

use crate::commands::train::attach_views;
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
    /// The layout's views file, for runs of visual planners (default: the one each run was
    /// trained with).
    #[arg(long)]
    pub views: Option<PathBuf>,
    /// block (the metric of every number e2plan reports) or ignore: let the agents enter
    /// obstacle nodes, as the authors' release of the visual tasks does — for comparison
    /// only.
    #[arg(long, value_enum, default_value_t = Walls::Block)]
    pub rollout_walls: Walls,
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
    let mut data = Dataset::read(&args.data)?;
    let mut attached: Option<PathBuf> = None;
    if data.split(split).is_empty() {
        return Err(CliError(format!(
            "{}: expected graphs in the {} split to score, found none",
            args.data.display(),
            split.name()
        )));
    }
    let device = args.device.device()?;
    let mut reports = Vec::new();
    let mut maps = Vec::new();
    for dir in &args.run {
        let run = Run::open(dir)?;
        if let Some(views) = args.views.as_ref().or(run.config.views.as_ref())
            && attached.as_ref() != Some(views)
        {
            attach_views(views, &mut data)?;
            attached = Some(views.clone());
        }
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
        reports.push(score_with(
            &run.config.planner,
            &model,
            data.split(split),
            args.seed,
            &device,
            args.rollout_walls,
        )?);
        if let Some(map) = map_scores(&run.config.planner, &model, data.split(split), &device)? {
            maps.push(map);
        }
    }
    let map_field = |f: fn(&MapReport) -> f64| mean_std(&maps.iter().map(f).collect::<Vec<_>>());
    let map_rows = if maps.is_empty() {
        Vec::new()
    } else {
        vec![
            ("map_accuracy", map_field(|m| m.accuracy)),
            ("map_f1", map_field(|m| m.f1)),
            ("map_accuracy_rendered", map_field(|m| m.rendered_accuracy)),
        ]
    };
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
            .chain(&map_rows)
            .map(|(k, (m, s))| (k.to_string(), serde_json::json!({ "mean": m, "std": s })))
            .collect();
        say!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({ "runs": args.run, "split": split.name(), "rollout_walls": args.rollout_walls, "reports": reports, "maps": maps, "summary": summary })
            )?
        );
    } else {
        say!(
            "{} run(s) on the {} split of {} ({} graphs), rollout seed {}{}:",
            reports.len(),
            split.name(),
            args.data.display(),
            data.split(split).len(),
            args.seed,
            match args.rollout_walls {
                Walls::Block => "",
                Walls::Ignore =>
                    ", walls NOT blocking (--rollout-walls ignore, for comparison only)",
            }
        );
        for (k, (m, s)) in rows.into_iter().chain(map_rows.clone()) {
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
    if !map_rows.is_empty() && !args.json {
        say!(
            "  (map: walls are not rendered, so the mapper sees them as black images, which reveals them; map_accuracy_rendered counts the free, rendered nodes alone)"
        );
    }
    Ok(())
}
