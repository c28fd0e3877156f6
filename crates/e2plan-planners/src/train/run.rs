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
use e2plan_worlds::Dataset;
use e2plan_worlds::metric::EvalReport;
use e2plan_worlds::npz::write_atomically;
use serde::{Deserialize, Serialize};

use super::preset::Preset;
use super::{OptimizerSettings, Trainer};
use crate::backend::Backend;
use crate::inference::score;
use crate::nn::{calibration_batches, copy_batch_norm_statistics, recalibrate_batch_norm};
use crate::planners::{Planner, PlannerConfig};
use crate::{Error, Result};

/// Everything that defines a run (`config.json`). The planner, its variant and its group are
/// those of `planner`; files written before this layout also hold `model` and `variant`
/// strings, which are ignored on reading.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunConfig {
    /// The preset the hyperparameters came from.
    pub preset: Preset,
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

/// One row of `metrics.csv`: an epoch's numbers as written.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsRow {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training loss.
    pub train_loss: f32,
    /// Validation success from a random start.
    pub val_success: f64,
    /// Validation success over all valid starts.
    pub val_success_all_starts: f64,
    /// Validation SPL.
    pub val_spl: f64,
    /// Validation action agreement with the expert.
    pub val_action_agreement: f64,
    /// Wall time of the epoch.
    pub seconds: f64,
}

impl MetricsRow {
    fn parse(line: &str) -> Option<Self> {
        let f: Vec<&str> = line.split(',').collect();
        let num = |i: usize| f.get(i).and_then(|s| s.parse::<f64>().ok());
        Some(Self {
            epoch: f.first()?.parse().ok()?,
            train_loss: f.get(1)?.parse().ok()?,
            val_success: num(2)?,
            val_success_all_starts: num(3)?,
            val_spl: num(4)?,
            val_action_agreement: num(5)?,
            seconds: num(6)?,
        })
    }
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_vec_pretty(value).expect("serialisable");
    Ok(write_atomically(path, |w| w.write_all(&text))?)
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let text = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
    serde_json::from_slice(&text).map_err(|source| Error::RunFile {
        path: path.to_owned(),
        source,
    })
}

/// The version of burn this program was built with (burn-store's, which burn pins to its
/// own).
pub fn burn_version() -> String {
    SafetensorsStore::default_metadata()
        .remove("version")
        .unwrap_or_default()
}

/// Saves model weights as safetensors, atomically.
///
/// # Errors
/// [`Error::Checkpoint`] when the file cannot be written.
pub fn save_weights(model: &Planner, path: &Path) -> Result<()> {
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    model
        .save_into(&mut store)
        .map_err(|e| Error::checkpoint(path, format!("cannot save weights: {e}")))
}

/// Builds the planner of `config` on `device` and loads weights from `path`. Checkpoints
/// written before Sym-MP-VIN's policy layer became one enum name its tensors `policy.…`
/// (equivariant) or `plain_policy.…`; they are renamed to `policy.Equivariant.…` and
/// `policy.Plain.…` on loading.
///
/// # Errors
/// [`Error::Checkpoint`] for a missing or unreadable file, or tensors that do not fit the
/// planner of `config` (the first one is named, with both shapes).
pub fn load_weights(config: &PlannerConfig, path: &Path, device: &Device) -> Result<Planner> {
    if !path.is_file() {
        return Err(Error::checkpoint(
            path,
            "expected a checkpoint: no such file",
        ));
    }
    let mut model = config.init(device)?;
    // Checked here rather than by the store, so that a mismatch is one readable line.
    let mut store = SafetensorsStore::from_file(path)
        .validate(false)
        .allow_partial(true)
        .with_key_remapping(
            r"^SymMpVin\.policy\.(psi|phi)\.",
            "SymMpVin.policy.Equivariant.${1}.",
        )
        .with_key_remapping(r"^SymMpVin\.plain_policy\.", "SymMpVin.policy.Plain.");
    let result = model
        .load_from(&mut store)
        .map_err(|e| Error::checkpoint(path, format!("cannot load weights: {e}")))?;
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
        return Err(Error::checkpoint(
            path,
            format!(
                "cannot load weights: expected the tensors of the planner in config.json, found {} \
                 that do not fit (first: {first}) — a checkpoint of another configuration, or of an \
                 e2plan from before batch norms kept running statistics per value-iteration step",
                result.errors.len() + result.missing.len()
            ),
        ));
    }
    Ok(model)
}

/// A run directory.
pub struct Run {
    dir: PathBuf,
    /// Its configuration.
    pub config: RunConfig,
}

impl Run {
    /// Starts a new run in `dir` (created; it must not already hold a run).
    ///
    /// # Errors
    /// [`Error::RunExists`] for a directory with a run, [`Error::Io`] or
    /// [`Error::Worlds`] when its files cannot be written.
    pub fn create(dir: &Path, config: RunConfig) -> Result<Self> {
        if dir.join("config.json").exists() {
            return Err(Error::RunExists {
                dir: dir.to_owned(),
            });
        }
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, "create the run directory", e))?;
        write_json(&dir.join("config.json"), &config)?;
        let run_json = serde_json::json!({
            "config": config,
            "model": config.planner.name(),
            "variant": config.planner.variant_label(),
            "e2plan_version": env!("CARGO_PKG_VERSION"),
            "burn_version": burn_version(),
            "backend": config.backend.describe(),
            // The pool the CPU backend computes on (RAYON_NUM_THREADS), not the machine's cores.
            "threads": rayon::current_num_threads(),
        });
        write_json(&dir.join("run.json"), &run_json)?;
        write_atomically(&dir.join("metrics.csv"), |w| {
            writeln!(w, "{METRICS_HEADER}")
        })?;
        Ok(Self {
            dir: dir.to_owned(),
            config,
        })
    }

    /// Opens an existing run.
    ///
    /// # Errors
    /// [`Error::Io`] or [`Error::RunFile`] when its `config.json` cannot be read.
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

    /// The epochs recorded in `metrics.csv` (rows that do not parse are skipped; none for a
    /// run without the file).
    pub fn metrics(&self) -> Vec<MetricsRow> {
        std::fs::read_to_string(self.dir.join("metrics.csv"))
            .unwrap_or_default()
            .lines()
            .skip(1)
            .filter_map(MetricsRow::parse)
            .collect()
    }

    /// The saved progress, if any epoch finished.
    ///
    /// # Errors
    /// As [`Run::open`], for `state.json`.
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
        let old = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, "read", e))?;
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
        Ok(write_atomically(&path, |w| {
            w.write_all(old.as_bytes())
                .and_then(|_| w.write_all(row.as_bytes()))
        })?)
    }

    /// Drops metric rows of epochs after `epochs_done` (an epoch interrupted after its row).
    fn trim_metrics(&self, epochs_done: usize) -> Result<()> {
        let path = self.dir.join("metrics.csv");
        let old = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, "read", e))?;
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
            write_atomically(&path, |w| w.write_all(text.as_bytes()))?;
        }
        Ok(())
    }
}
