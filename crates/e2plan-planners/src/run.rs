//! A training run on disk: configuration, checkpoints, metrics and resumption.
//!
//! `RUN_DIR/` holds
//! - `config.json` — the full [`RunConfig`] (model hyperparameters, optimizer, seed, data);
//! - `run.json` — the config plus crate versions, backend and thread count;
//! - `metrics.csv` — one row per finished epoch;
//! - `last.safetensors`, `last-optimizer.bpk`, `state.json` — the latest finished epoch;
//! - `best.safetensors` — the checkpoint with the best validation success so far;
//! - `test.json` — the best checkpoint's test metrics, at the end.
//!
//! Every file is written atomically (temporary file + rename), so a run killed at any moment
//! resumes from its last finished epoch with nothing lost.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::store::{ApplyError, ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use e2plan_worlds::metric::{Budget, EvalReport, evaluate};
use e2plan_worlds::npz::write_atomically;
use e2plan_worlds::{Dataset, Sample};
use serde::{Deserialize, Serialize};

use crate::backend::Backend;
use crate::planner::{Planner, PlannerConfig};
use crate::train::{
    OptimizerSettings, Trainer, calibration_batches, copy_batch_norm_statistics, predict,
    recalibrate_batch_norm,
};
use crate::{Error, Result};

/// Everything that defines a run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunConfig {
    /// Model family (`mp-vin`, `gcn-vin`, `gat-vin`, `vin`).
    pub model: String,
    /// Paper variant (`no-sym` or `r2` for MP-VIN; `-` for the others).
    pub variant: String,
    /// Preset name the hyperparameters came from.
    pub preset: String,
    /// The planner's hyperparameters.
    pub planner: PlannerConfig,
    /// The optimizer's hyperparameters.
    pub optimizer: OptimizerSettings,
    /// Epochs to train.
    pub epochs: usize,
    /// Seed of initialisation, batching and rollout starts.
    pub seed: u64,
    /// The dataset trained on.
    pub data: PathBuf,
    /// The device trained on (runs written before this field train on the CPU).
    #[serde(default)]
    pub backend: Backend,
    /// Precise batch norm: before each validation, re-estimate the batch-norm statistics with
    /// this many training-mode passes over training batches (0 = off, the running averages
    /// of training; runs written before this field have it off).
    #[serde(default)]
    pub precise_bn: usize,
}

/// Progress of a run, saved after every epoch.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs finished.
    pub epochs_done: usize,
    /// Best validation success so far (random start).
    pub best_val_success: f64,
    /// The epoch that reached it (1-based; 0 = none yet).
    pub best_epoch: usize,
}

/// One epoch's numbers, as appended to `metrics.csv`.
#[derive(Clone, Debug, Serialize)]
pub struct EpochMetrics {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss.
    pub train_loss: f32,
    /// Validation metrics.
    pub val: EvalReport,
    /// Wall time of the epoch (training and validation).
    pub seconds: f64,
}

const METRICS_HEADER: &str =
    "epoch,train_loss,val_success,val_success_all_starts,val_spl,val_action_agreement,seconds";

fn io_err(path: &Path, what: &str, e: impl std::fmt::Display) -> Error {
    Error::Run(format!("{}: {what}: {e}", path.display()))
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_vec_pretty(value).expect("serialisable");
    write_atomically(path, |w| w.write_all(&text)).map_err(|e| Error::Run(e.to_string()))
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read(path).map_err(|e| io_err(path, "cannot read", e))?;
    serde_json::from_slice(&text).map_err(|e| io_err(path, "not a valid e2plan run file", e))
}

/// Saves model weights as safetensors, atomically.
pub fn save_weights(model: &Planner, path: &Path) -> Result<()> {
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    model
        .save_into(&mut store)
        .map_err(|e| io_err(path, "cannot save weights", e))
}

/// Builds the planner of `config` on `device` and loads weights from `path`.
pub fn load_weights(config: &PlannerConfig, path: &Path, device: &Device) -> Result<Planner> {
    if !path.is_file() {
        return Err(io_err(path, "expected a checkpoint", "no such file"));
    }
    let mut model = config.init(device)?;
    // Checked here rather than by the store, so that a mismatch is one readable line.
    let mut store = SafetensorsStore::from_file(path)
        .validate(false)
        .allow_partial(true);
    let result = model
        .load_from(&mut store)
        .map_err(|e| io_err(path, "cannot load weights", e))?;
    let first = result
        .errors
        .first()
        .map(|e| match e {
            ApplyError::ShapeMismatch {
                path,
                expected,
                found,
            } => format!(
                "{path} is {:?} in the checkpoint, the planner has {:?}",
                found.as_slice(),
                expected.as_slice()
            ),
            other => other.to_string(),
        })
        .or_else(|| {
            result
                .missing
                .first()
                .map(|(p, _)| format!("{p} is not in the checkpoint"))
        });
    if let Some(first) = first {
        return Err(Error::Run(format!(
            "{}: cannot load weights: expected the tensors of the planner in config.json, found {} \
             that do not fit (first: {first}) — a checkpoint of another configuration, or of an \
             e2plan from before batch norms kept running statistics per value-iteration step",
            path.display(),
            result.errors.len() + result.missing.len()
        )));
    }
    Ok(model)
}

/// The metrics of a model on samples (inference mode), always by rollouts on the samples'
/// own graphs (for VIN on graphs: through the discretisation, SPEC §4.2).
pub fn score(
    config: &PlannerConfig,
    model: &Planner,
    samples: &[Sample],
    seed: u64,
    device: &Device,
) -> Result<EvalReport> {
    let inputs = config.prepare(samples, seed)?;
    let fields = predict(model, config.head(), &inputs, 32, device);
    let fields = config.fields_on(samples, fields);
    evaluate(samples, &fields, seed, Budget::TwiceNodes).map_err(|e| Error::Run(e.to_string()))
}

/// A run directory.
pub struct Run {
    dir: PathBuf,
    /// Its configuration.
    pub config: RunConfig,
}

impl Run {
    /// Starts a new run in `dir` (created; it must not already hold a run).
    pub fn create(dir: &Path, config: RunConfig) -> Result<Self> {
        if dir.join("config.json").exists() {
            return Err(Error::Run(format!(
                "{}: expected a new run directory, found an existing run (use --resume {} to continue it)",
                dir.display(),
                dir.display()
            )));
        }
        std::fs::create_dir_all(dir)
            .map_err(|e| io_err(dir, "cannot create the run directory", e))?;
        write_json(&dir.join("config.json"), &config)?;
        let run_json = serde_json::json!({
            "config": config,
            "e2plan_version": env!("CARGO_PKG_VERSION"),
            "burn_version": "0.22.1",
            "backend": config.backend.describe(),
            // The pool the CPU backend computes on (RAYON_NUM_THREADS), not the machine's cores.
            "threads": rayon::current_num_threads(),
        });
        write_json(&dir.join("run.json"), &run_json)?;
        write_atomically(&dir.join("metrics.csv"), |w| {
            writeln!(w, "{METRICS_HEADER}")
        })
        .map_err(|e| Error::Run(e.to_string()))?;
        Ok(Self {
            dir: dir.to_owned(),
            config,
        })
    }

    /// Opens an existing run.
    pub fn open(dir: &Path) -> Result<Self> {
        let config = read_json(&dir.join("config.json"))?;
        Ok(Self {
            dir: dir.to_owned(),
            config,
        })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The saved progress, if any epoch finished.
    pub fn state(&self) -> Result<Option<RunState>> {
        let p = self.dir.join("state.json");
        if p.exists() {
            read_json(&p).map(Some)
        } else {
            Ok(None)
        }
    }

    /// The best checkpoint's planner, for inference.
    pub fn best_model(&self, device: &Device) -> Result<Planner> {
        load_weights(
            &self.config.planner,
            &self.dir.join("best.safetensors"),
            device,
        )
    }

    /// The last checkpoint's planner, for inference.
    pub fn last_model(&self, device: &Device) -> Result<Planner> {
        load_weights(
            &self.config.planner,
            &self.dir.join("last.safetensors"),
            device,
        )
    }

    /// Trains (or continues training) until `config.epochs`, validating every epoch, keeping
    /// the best checkpoint by validation success, and testing it at the end. `on_epoch` is
    /// called after each epoch; `on_step` after each batch with the running loss.
    pub fn train(
        &self,
        data: &Dataset,
        on_epoch: &mut dyn FnMut(&EpochMetrics),
        on_step: &dyn Fn(usize, usize, f32),
    ) -> Result<EvalReport> {
        let device = self.config.backend.training_device()?;
        device.seed(self.config.seed);
        let cfg = &self.config;
        let head = cfg.planner.head();
        let train = cfg.planner.prepare(&data.train, cfg.seed)?;
        let state = self.state()?;
        let (model, mut state) = match state {
            Some(s) => (
                load_weights(&cfg.planner, &self.dir.join("last.safetensors"), &device)?,
                s,
            ),
            None => (
                cfg.planner.init(&device)?,
                RunState {
                    epochs_done: 0,
                    best_val_success: -1.0,
                    best_epoch: 0,
                },
            ),
        };
        self.trim_metrics(state.epochs_done)?;
        let mut trainer = Trainer::new(model, cfg.optimizer.clone(), head);
        let optim_path = self.dir.join("last-optimizer.bpk");
        if state.epochs_done > 0 && optim_path.exists() {
            trainer.load_optimizer(&optim_path)?;
        }
        let eval_device = self.config.backend.device()?;
        for epoch in state.epochs_done + 1..=cfg.epochs {
            let started = Instant::now();
            let loss =
                trainer.epoch_with(&train, cfg.seed, epoch as u64, &device, &|b, n, l| {
                    on_step(b, n, l)
                })?;
            if cfg.precise_bn > 0 {
                let batches =
                    calibration_batches(&train, cfg.optimizer.batch_size, cfg.seed, epoch as u64);
                // Only the running statistics change: the trained module itself is kept.
                let mut precise =
                    recalibrate_batch_norm(&trainer.model, &batches, cfg.precise_bn, &device);
                copy_batch_norm_statistics(&mut trainer.model, &mut precise);
            }
            let model = trainer.model.clone();
            let val = score(
                &cfg.planner,
                &model.valid(),
                &data.val,
                cfg.seed,
                &eval_device,
            )?;
            let m = EpochMetrics {
                epoch,
                train_loss: loss,
                val,
                seconds: started.elapsed().as_secs_f64(),
            };
            self.append_metrics(&m)?;
            if m.val.success_rate > state.best_val_success {
                state.best_val_success = m.val.success_rate;
                state.best_epoch = epoch;
                save_weights(&model, &self.dir.join("best.safetensors"))?;
            }
            save_weights(&model, &self.dir.join("last.safetensors"))?;
            trainer.save_optimizer(&optim_path)?;
            state.epochs_done = epoch;
            write_json(&self.dir.join("state.json"), &state)?;
            on_epoch(&m);
        }
        let best = self.best_model(&eval_device)?;
        let test = score(&cfg.planner, &best, &data.test, cfg.seed, &eval_device)?;
        write_json(
            &self.dir.join("test.json"),
            &serde_json::json!({ "best_epoch": state.best_epoch, "test": test }),
        )?;
        Ok(test)
    }

    fn append_metrics(&self, m: &EpochMetrics) -> Result<()> {
        let path = self.dir.join("metrics.csv");
        let old = std::fs::read_to_string(&path).map_err(|e| io_err(&path, "cannot read", e))?;
        let row = format!(
            "{},{},{},{},{},{},{:.3}\n",
            m.epoch,
            m.train_loss,
            m.val.success_rate,
            m.val.success_rate_all_starts,
            m.val.spl,
            m.val.action_agreement,
            m.seconds
        );
        write_atomically(&path, |w| {
            w.write_all(old.as_bytes())
                .and_then(|_| w.write_all(row.as_bytes()))
        })
        .map_err(|e| Error::Run(e.to_string()))
    }

    /// Drops metric rows of epochs after `epochs_done` (an epoch interrupted after its row).
    fn trim_metrics(&self, epochs_done: usize) -> Result<()> {
        let path = self.dir.join("metrics.csv");
        let old = std::fs::read_to_string(&path).map_err(|e| io_err(&path, "cannot read", e))?;
        let kept: Vec<&str> = old
            .lines()
            .filter(|l| {
                l.starts_with("epoch")
                    || l.split(',')
                        .next()
                        .and_then(|e| e.parse::<usize>().ok())
                        .is_some_and(|e| e <= epochs_done)
            })
            .collect();
        let text = kept.join("\n") + "\n";
        if text != old {
            write_atomically(&path, |w| w.write_all(text.as_bytes()))
                .map_err(|e| Error::Run(e.to_string()))?;
        }
        Ok(())
    }
}
