//! A training run on disk: configuration, checkpoints, metrics and resumption
//! (`docs/file-formats.md`, *Run directories*, which also states what survives which crash).
//!
//! `RUN/` holds
//! - `config.json` — the full [`RunConfig`], written once;
//! - `run.json` — the config plus the model and variant names, versions, backend and threads;
//! - `metrics.csv` — one row per finished epoch;
//! - `epochs/NNNN/` — the weights (`model.safetensors`) and optimizer state (`optimizer.bpk`)
//!   of epoch `NNNN`: the last finished epoch and the best one by validation success are kept;
//! - `state.json` — the commit: which epoch is the last and which the best, with the SHA-256 of
//!   their files;
//! - `test.json` — the best checkpoint's test metrics, at the end;
//! - `.lock` — held by the one process training the run.
//!
//! **An epoch is one commit.** Its files are written under the epoch's own directory first,
//! and `state.json` is replaced last: a run stopped at any moment — a kill, a full disk —
//! resumes from the last epoch whose `state.json` was written, exactly as if it had not
//! stopped (the same losses to the last digit on one thread), and nothing another epoch wrote
//! is mistaken for it. Every file is written to a temporary file and renamed.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use std::fs::{self, File};

use burn::module::Module;
use burn::store::SafetensorsStore;
use burn::tensor::Device;
use e2plan_worlds::Dataset;
use e2plan_worlds::atomic::{remove_stale_temporaries, write_atomically};
use e2plan_worlds::metric::EvalReport;
use serde::{Deserialize, Serialize};

use super::checkpoint::{load_verified, load_weights, prefix, sha256, weights_bytes};
use super::preset::Preset;
use super::{OptimizerSettings, Trainer};
use crate::backend::Backend;
use crate::inference::{map_scores, score};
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
    /// Its [`Dataset::fingerprint`]: training on data with another one is refused (absent in
    /// runs written before it was recorded, which are not checked).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_fingerprint: Option<String>,
    /// The device trained on (runs written before this field train on the CPU).
    #[serde(default)]
    pub backend: Backend,
    /// Precise batch norm: before each validation, re-estimate the batch-norm statistics with
    /// this many training-mode passes over training batches (0 = off, the running averages
    /// of training; runs written before this field have it off).
    #[serde(default)]
    pub precise_bn: usize,
    /// The views file of the layout trained on (a visual planner's images; absent for the
    /// others).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub views: Option<PathBuf>,
}

/// Progress of a run (`state.json`), replaced after every epoch: the commit of that epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Epochs finished.
    pub epochs_done: usize,
    /// Best validation success so far (random start).
    pub best_val_success: f64,
    /// The epoch that reached it (1-based; 0 = none yet).
    pub best_epoch: usize,
    /// The last finished epoch's files (absent in runs written before epoch directories,
    /// whose last checkpoint is `last.safetensors`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last: Option<Checkpoint>,
    /// The best epoch's files (absent in runs written before epoch directories, whose best
    /// checkpoint is `best.safetensors`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best: Option<Checkpoint>,
}

/// One committed epoch's files under `epochs/NNNN/`, with the SHA-256 of each.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Checkpoint {
    /// The epoch (1-based).
    pub epoch: usize,
    /// SHA-256 of `model.safetensors`.
    pub model_sha256: String,
    /// SHA-256 of `optimizer.bpk`.
    pub optimizer_sha256: String,
}

impl Checkpoint {
    /// `epochs/NNNN`, relative to the run directory.
    pub fn dir(epoch: usize) -> PathBuf {
        Path::new("epochs").join(format!("{epoch:04}"))
    }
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

/// A run directory.
pub struct Run {
    dir: PathBuf,
    /// Its configuration.
    pub config: RunConfig,
    /// The writer's lock, once taken ([`Run::create`], [`Run::train`]).
    lock: std::sync::OnceLock<File>,
}

/// Files that only a run directory holds: their presence without `config.json` is a damaged
/// run, not a new directory.
const RUN_FILES: [&str; 7] = [
    "state.json",
    "metrics.csv",
    "epochs",
    "test.json",
    "last.safetensors",
    "best.safetensors",
    "last-optimizer.bpk",
];

impl Run {
    /// Starts a new run in `dir` (created if needed), holding its writer's lock.
    ///
    /// # Errors
    /// [`Error::Setting`] for zero epochs (checked before anything is written);
    /// [`Error::RunExists`] for a directory with a run; [`Error::RunDamaged`] for one that
    /// holds a run's files but no `config.json`; [`Error::Locked`] while another process
    /// writes it; [`Error::Io`] or [`Error::Worlds`] when its files cannot be written.
    pub fn create(dir: &Path, config: RunConfig) -> Result<Self> {
        if config.epochs == 0 {
            return Err(Error::setting("epochs", "at least one epoch", 0));
        }
        if dir.join("config.json").exists() {
            return Err(Error::RunExists {
                dir: dir.to_owned(),
            });
        }
        fs::create_dir_all(dir).map_err(|e| Error::io(dir, "create the run directory", e))?;
        let run = Self {
            dir: dir.to_owned(),
            config,
            lock: std::sync::OnceLock::new(),
        };
        run.take_lock()?;
        // Checked again under the lock: another process may have created the run meanwhile.
        if dir.join("config.json").exists() {
            return Err(Error::RunExists {
                dir: dir.to_owned(),
            });
        }
        if let Some(file) = RUN_FILES.iter().find(|f| dir.join(f).exists()) {
            return Err(Error::RunDamaged {
                dir: dir.to_owned(),
                found: (*file).to_owned(),
            });
        }
        remove_stale_temporaries(dir);
        write_json(&dir.join("config.json"), &run.config)?;
        let config = &run.config;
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
        Ok(run)
    }

    /// Opens an existing run for reading (training it takes its lock).
    ///
    /// # Errors
    /// [`Error::Io`] or [`Error::RunFile`] when its `config.json` cannot be read.
    pub fn open(dir: &Path) -> Result<Self> {
        let config = read_json(&dir.join("config.json"))?;
        Ok(Self {
            dir: dir.to_owned(),
            config,
            lock: std::sync::OnceLock::new(),
        })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Takes the writer's lock (`.lock`, an advisory lock of the operating system, released
    /// when the process ends, however it ends), once.
    fn take_lock(&self) -> Result<()> {
        if self.lock.get().is_some() {
            return Ok(());
        }
        let path = self.dir.join(".lock");
        let file = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| Error::io(&path, "open the run's lock", e))?;
        match file.try_lock() {
            Ok(()) => {
                let _ = self.lock.set(file);
                Ok(())
            }
            Err(std::fs::TryLockError::WouldBlock) => Err(Error::Locked {
                dir: self.dir.clone(),
            }),
            Err(std::fs::TryLockError::Error(e)) => Err(Error::io(&path, "lock the run", e)),
        }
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
    ///
    /// # Errors
    /// [`Error::Checkpoint`] when the run has none yet, or its file was damaged or does not
    /// fit `config.json`.
    pub fn best_model(&self, device: &Device) -> Result<Planner> {
        self.model(device, |s| s.best.as_ref(), "best.safetensors")
    }

    /// The last checkpoint's planner, for inference.
    ///
    /// # Errors
    /// As [`Run::best_model`].
    pub fn last_model(&self, device: &Device) -> Result<Planner> {
        self.model(device, |s| s.last.as_ref(), "last.safetensors")
    }

    /// The planner of the checkpoint `pick` names in `state.json`, or of the run's `legacy`
    /// file in a run written before epoch directories. A writer may remove an epoch it has
    /// superseded just after `state.json` is read: then it is read again, once.
    fn model(
        &self,
        device: &Device,
        pick: fn(&RunState) -> Option<&Checkpoint>,
        legacy: &str,
    ) -> Result<Planner> {
        let load = || -> Result<Planner> {
            let state = self.state()?;
            match state.as_ref().and_then(pick) {
                Some(ck) => {
                    let path = self
                        .dir
                        .join(Checkpoint::dir(ck.epoch))
                        .join("model.safetensors");
                    load_verified(&self.config.planner, &path, &ck.model_sha256, device)
                }
                None => load_weights(&self.config.planner, &self.dir.join(legacy), device),
            }
        };
        load().or_else(|_| load())
    }

    /// Trains (or continues training) until `config.epochs`, validating every epoch, keeping
    /// the best checkpoint by validation success, and testing it at the end. `on_epoch` is
    /// called after each epoch; `on_step` after each batch with the running loss.
    ///
    /// # Errors
    /// [`Error::Locked`] while another process trains the run; [`Error::DataMismatch`] for
    /// data other than the run's; the errors of loading, training and writing.
    pub fn train(
        &self,
        data: &Dataset,
        on_epoch: &mut dyn FnMut(&EpochMetrics),
        on_step: &dyn Fn(usize, usize, f32),
    ) -> Result<EvalReport> {
        self.take_lock()?;
        remove_stale_temporaries(&self.dir);
        let cfg = &self.config;
        if let Some(expected) = &cfg.data_fingerprint {
            let found = data.fingerprint();
            if &found != expected {
                return Err(Error::DataMismatch {
                    dir: self.dir.clone(),
                    expected: expected.clone(),
                    found,
                });
            }
        }
        let device = cfg.backend.training_device()?;
        device.seed(cfg.seed);
        let head = cfg.planner.head();
        let train = cfg.planner.prepare(&data.train, cfg.seed)?;
        let mut state = self.state()?.unwrap_or(RunState {
            epochs_done: 0,
            best_val_success: -1.0,
            best_epoch: 0,
            last: None,
            best: None,
        });
        let mut trainer = match (&state.last, state.epochs_done) {
            (Some(ck), _) => {
                let epoch_dir = self.dir.join(Checkpoint::dir(ck.epoch));
                let model = load_verified(
                    &cfg.planner,
                    &epoch_dir.join("model.safetensors"),
                    &ck.model_sha256,
                    &device,
                )?;
                let mut trainer = Trainer::new(model, cfg.optimizer.clone(), head);
                let path = epoch_dir.join("optimizer.bpk");
                let bytes = read_verified(&path, &ck.optimizer_sha256)?;
                trainer.load_optimizer_bytes(&path, bytes)?;
                trainer
            }
            // A run written before epoch directories: its optimizer state is keyed by the
            // random parameter ids of the process that wrote it and cannot be matched, so it
            // continues with a fresh optimizer state.
            (None, done) if done > 0 => {
                let model =
                    load_weights(&cfg.planner, &self.dir.join("last.safetensors"), &device)?;
                Trainer::new(model, cfg.optimizer.clone(), head)
            }
            (None, _) => Trainer::new(cfg.planner.init(&device)?, cfg.optimizer.clone(), head),
        };
        self.remove_uncommitted_epochs(&state)?;
        self.trim_metrics(state.epochs_done)?;
        let eval_device = cfg.backend.device()?;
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
            let checkpoint = self.write_epoch(epoch, &trainer)?;
            state.epochs_done = epoch;
            state.last = Some(checkpoint.clone());
            if m.val.success_rate > state.best_val_success {
                state.best_val_success = m.val.success_rate;
                state.best_epoch = epoch;
                state.best = Some(checkpoint);
            }
            // The commit: until this rename the run is at the previous epoch.
            write_json(&self.dir.join("state.json"), &state)?;
            sync_dir(&self.dir);
            self.remove_uncommitted_epochs(&state)?;
            on_epoch(&m);
        }
        let best = self.best_model(&eval_device)?;
        let test = score(&cfg.planner, &best, &data.test, cfg.seed, &eval_device)?;
        let mut summary = serde_json::json!({ "best_epoch": state.best_epoch, "test": test });
        if let Some(map) = map_scores(&cfg.planner, &best, &data.test, &eval_device)? {
            summary["map"] = serde_json::to_value(map).expect("numbers serialise");
        }
        write_json(&self.dir.join("test.json"), &summary)?;
        Ok(test)
    }

    /// Writes epoch `epoch`'s weights and optimizer state into `epochs/NNNN/` (replacing
    /// whatever an earlier, uncommitted attempt left there) and returns their checksums.
    fn write_epoch(&self, epoch: usize, trainer: &Trainer) -> Result<Checkpoint> {
        let dir = self.dir.join(Checkpoint::dir(epoch));
        if dir.exists() {
            fs::remove_dir_all(&dir)
                .map_err(|e| Error::io(&dir, "remove an uncommitted epoch", e))?;
        }
        fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, "create the epoch's directory", e))?;
        let model_path = dir.join("model.safetensors");
        let model = weights_bytes(&trainer.model, &model_path)?;
        write_atomically(&model_path, |w| w.write_all(&model))?;
        let optimizer_path = dir.join("optimizer.bpk");
        let optimizer = trainer.optimizer_bytes(&optimizer_path)?;
        write_atomically(&optimizer_path, |w| w.write_all(&optimizer))?;
        sync_dir(&dir);
        Ok(Checkpoint {
            epoch,
            model_sha256: sha256(&model),
            optimizer_sha256: sha256(&optimizer),
        })
    }

    /// Removes the epoch directories `state` does not name (superseded, or written by an
    /// attempt that stopped before its commit), and the files of a run written before epoch
    /// directories once `state` no longer needs them.
    fn remove_uncommitted_epochs(&self, state: &RunState) -> Result<()> {
        let keep: Vec<usize> = [&state.last, &state.best]
            .iter()
            .filter_map(|c| c.as_ref().map(|c| c.epoch))
            .collect();
        let epochs = self.dir.join("epochs");
        if let Ok(entries) = fs::read_dir(&epochs) {
            for entry in entries.flatten() {
                let name = entry.file_name();
                let committed = name
                    .to_str()
                    .and_then(|n| n.parse::<usize>().ok())
                    .is_some_and(|e| keep.contains(&e));
                if !committed {
                    let path = entry.path();
                    fs::remove_dir_all(&path)
                        .or_else(|_| fs::remove_file(&path))
                        .map_err(|e| Error::io(&path, "remove an uncommitted epoch", e))?;
                }
            }
        }
        let mut legacy = Vec::new();
        if state.last.is_some() {
            legacy.extend(["last.safetensors", "last-optimizer.bpk"]);
        }
        if state.best.is_some() {
            legacy.push("best.safetensors");
        }
        for name in legacy {
            let _ = fs::remove_file(self.dir.join(name));
        }
        Ok(())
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

    /// Drops metric rows of epochs after `epochs_done` (an epoch interrupted after its row),
    /// and writes the header of a file that a stopped [`Run::create`] never wrote.
    fn trim_metrics(&self, epochs_done: usize) -> Result<()> {
        let path = self.dir.join("metrics.csv");
        let old = match std::fs::read_to_string(&path) {
            Ok(text) => text,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(Error::io(&path, "read", e)),
        };
        let rows = old.lines().filter(|l| {
            l.split(',')
                .next()
                .and_then(|e| e.parse::<usize>().ok())
                .is_some_and(|e| e <= epochs_done)
        });
        let kept: Vec<&str> = std::iter::once(METRICS_HEADER).chain(rows).collect();
        let text = kept.join("\n") + "\n";
        if text != old {
            write_atomically(&path, |w| w.write_all(text.as_bytes()))?;
        }
        Ok(())
    }
}

/// The bytes of `path`, checked against the SHA-256 its run recorded.
fn read_verified(path: &Path, sha: &str) -> Result<Vec<u8>> {
    let bytes = fs::read(path)
        .map_err(|e| Error::checkpoint(path, format!("expected the committed file: {e}")))?;
    let found = sha256(&bytes);
    if found != sha {
        return Err(Error::checkpoint(
            path,
            format!(
                "expected the file the run committed (SHA-256 {}…), found other bytes ({}…): the file was changed or damaged",
                prefix(sha),
                prefix(&found)
            ),
        ));
    }
    Ok(bytes)
}

/// Makes a directory's entries durable (renames into it survive a power loss); best effort.
fn sync_dir(dir: &Path) {
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}
