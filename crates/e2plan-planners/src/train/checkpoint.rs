//! Checkpoints: a planner's weights as safetensors, written byte for byte the same for the
//! same weights, checked on loading (their SHA-256 when the run recorded it, and that every
//! weight is finite), and the numbering of a planner's parameters that lets an optimizer's
//! saved state find them again after a reload.

use std::path::Path;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::store::{ApplyError, ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Device, Tensor};
use e2plan_worlds::atomic::write_atomically;
use sha2::{Digest, Sha256};

use crate::planners::{Planner, PlannerConfig};
use crate::{Error, Result};

/// The first 12 characters of a checksum, for messages.
pub(crate) fn prefix(sha: &str) -> String {
    sha.chars().take(12).collect()
}

/// The SHA-256 of `bytes`, in hex.
pub(crate) fn sha256(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Gives the planner's parameters the ids `0, 1, 2, …` in the order the module visits them.
///
/// burn identifies a parameter by a random id, which an optimizer's state is keyed by; a
/// planner rebuilt from a checkpoint gets new random ids, so the saved state of its optimizer
/// would match none of them. Numbered parameters are the same ids in every process, so the
/// state saved with a checkpoint applies to the planner loaded from it.
pub(crate) fn numbered(model: Planner) -> Planner {
    struct Number(u64);
    impl ModuleMapper for Number {
        fn map_float<const D: usize>(&mut self, mut param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.id = ParamId::from(self.0);
            self.0 += 1;
            param
        }
    }
    model.map(&mut Number(0))
}

/// The planner's weights as safetensors bytes: the same bytes for the same weights (burn
/// writes the header's keys in a hash map's order; they are sorted here).
///
/// # Errors
/// [`Error::Checkpoint`] naming `path` when burn cannot serialise the weights.
pub(crate) fn weights_bytes(model: &Planner, path: &Path) -> Result<Vec<u8>> {
    let mut store = SafetensorsStore::from_bytes(None);
    model
        .save_into(&mut store)
        .map_err(|e| Error::checkpoint(path, format!("cannot save weights: {e}")))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| Error::checkpoint(path, format!("cannot save weights: {e}")))?;
    sorted_header(bytes).map_err(|e| Error::checkpoint(path, format!("cannot save weights: {e}")))
}

/// Safetensors bytes with the JSON header's keys sorted at every level, padded with spaces to
/// a multiple of 8 bytes (the format's alignment); the tensor data is unchanged.
fn sorted_header(bytes: Vec<u8>) -> std::result::Result<Vec<u8>, String> {
    fn sort(v: serde_json::Value) -> serde_json::Value {
        match v {
            serde_json::Value::Object(map) => {
                let sorted: std::collections::BTreeMap<String, serde_json::Value> =
                    map.into_iter().map(|(k, v)| (k, sort(v))).collect();
                serde_json::Value::Object(sorted.into_iter().collect())
            }
            other => other,
        }
    }
    let len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or("a truncated safetensors buffer")?;
    let header = bytes
        .get(8..8 + len)
        .ok_or("a safetensors header longer than the buffer")?;
    let value: serde_json::Value = serde_json::from_slice(header).map_err(|e| e.to_string())?;
    let mut text = serde_json::to_vec(&sort(value)).expect("JSON serialises");
    while !text.len().is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - 8 - len);
    out.extend((text.len() as u64).to_le_bytes());
    out.extend(text);
    out.extend(&bytes[8 + len..]);
    Ok(out)
}

/// Saves model weights as safetensors, atomically, with the same bytes for the same weights.
///
/// # Errors
/// [`Error::Checkpoint`] when the weights cannot be serialised, [`Error::Worlds`] when the
/// file cannot be written.
pub fn save_weights(model: &Planner, path: &Path) -> Result<()> {
    let bytes = weights_bytes(model, path)?;
    Ok(write_atomically(path, |w| {
        std::io::Write::write_all(w, &bytes)
    })?)
}

/// Builds the planner of `config` on `device` and loads weights from `path`. Checkpoints
/// written before Sym-MP-VIN's policy layer became one enum name its tensors `policy.…`
/// (equivariant) or `plain_policy.…`; they are renamed to `policy.Equivariant.…` and
/// `policy.Plain.…` on loading.
///
/// # Errors
/// [`Error::Checkpoint`] for a missing or unreadable file, tensors that do not fit the
/// planner of `config` (the first one is named, with both shapes), or a weight that is not a
/// finite number.
pub fn load_weights(config: &PlannerConfig, path: &Path, device: &Device) -> Result<Planner> {
    let bytes = std::fs::read(path).map_err(|e| {
        let problem = match e.kind() {
            std::io::ErrorKind::NotFound => "expected a checkpoint: no such file".to_owned(),
            _ => format!("cannot read the checkpoint: {e}"),
        };
        Error::checkpoint(path, problem)
    })?;
    load_weights_from(config, path, bytes, device)
}

/// [`load_weights`] on the bytes read from `path`, checked against the SHA-256 the run
/// recorded for them.
pub(crate) fn load_verified(
    config: &PlannerConfig,
    path: &Path,
    sha: &str,
    device: &Device,
) -> Result<Planner> {
    let bytes = std::fs::read(path)
        .map_err(|e| Error::checkpoint(path, format!("expected the committed checkpoint: {e}")))?;
    let found = sha256(&bytes);
    if found != sha {
        return Err(Error::checkpoint(
            path,
            format!(
                "expected the checkpoint the run committed (SHA-256 {}…), found other bytes ({}…): the file was changed or damaged",
                prefix(sha),
                prefix(&found)
            ),
        ));
    }
    load_weights_from(config, path, bytes, device)
}

fn load_weights_from(
    config: &PlannerConfig,
    path: &Path,
    bytes: Vec<u8>,
    device: &Device,
) -> Result<Planner> {
    let mut model = config.init(device)?;
    // Checked here rather than by the store, so that a mismatch is one readable line.
    let mut store = SafetensorsStore::from_bytes(Some(bytes))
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
    if let Some(name) = first_non_finite(&model) {
        return Err(Error::checkpoint(
            path,
            format!(
                "cannot load weights: expected finite numbers, found NaN or infinity in {name} (a damaged checkpoint)"
            ),
        ));
    }
    Ok(model)
}

/// The path of the first float tensor of `module` holding a NaN or an infinity.
fn first_non_finite<M: Module>(module: &M) -> Option<String> {
    struct Finite {
        path: Vec<String>,
        first: Option<String>,
    }
    impl ModuleVisitor for Finite {
        fn enter_module(&mut self, name: &str, _container_type: &str) {
            self.path.push(name.to_owned());
        }
        fn exit_module(&mut self, _name: &str, _container_type: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.first.is_some() {
                return;
            }
            let finite = param.val().into_data().iter::<f32>().all(|x| x.is_finite());
            if !finite {
                self.first = Some(self.path.join("."));
            }
        }
    }
    let mut v = Finite {
        path: Vec::new(),
        first: None,
    };
    module.visit(&mut v);
    v.first
}
