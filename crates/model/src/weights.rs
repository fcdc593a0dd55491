//! Loading pretrained weights from HF, PaliGemma and LeRobot π0.5 safetensors, and
//! saving / loading the selector's trainable weights.
//!
//! Module field names mirror the HF module trees, so each source layout differs
//! from ours only by a key prefix. The remapping table, tried in order, for the
//! first prefix under which the part's marker key exists:
//!
//! | part | marker key | prefixes (HF SigLIP / Gemma · PaliGemma hub · PaliGemma ≥ 4.52 · π0.5) |
//! |---|---|---|
//! | vision | `embeddings.patch_embedding.weight` | `vision_model.` · `vision_tower.vision_model.` · `model.vision_tower.vision_model.` · `paligemma_with_expert.paligemma.model.vision_tower.vision_model.` |
//! | backbone | `layers.0.self_attn.q_proj.weight` | `` · `model.` · `language_model.model.` · `model.language_model.` · `paligemma_with_expert.paligemma.model.language_model.` |
//! | projector | `linear.weight` | `multi_modal_projector.` · `model.multi_modal_projector.` · `paligemma_with_expert.paligemma.model.multi_modal_projector.` |
//!
//! PyTorch `Linear` weights are `[out, in]` and are transposed on load; LayerNorm
//! `weight`/`bias` become burn's `gamma`/`beta`. A module that holds only some of
//! the checkpoint's layers (the context pass) loads just those. Tied LM heads need
//! nothing: the planner reuses `embed_tokens`.

use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, Param};
use burn::store::{ModuleSnapshot, ModuleStore, PyTorchToBurnAdapter, SafetensorsStore};
use burn::tensor::{FloatDType, Tensor};

use crate::backbone::Backbone;
use crate::error::ModelError;
use crate::planner::{Planner, Projector};
use crate::selector::Selector;
use crate::vision::Vision;

/// A part of the model with its own prefix in checkpoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// SigLIP tower.
    Vision,
    /// Gemma decoder.
    Backbone,
    /// PaliGemma's vision-to-text projector.
    Projector,
}

impl Part {
    /// The key that identifies this part under a prefix.
    pub fn marker(self) -> &'static str {
        match self {
            Part::Vision => "embeddings.patch_embedding.weight",
            Part::Backbone => "layers.0.self_attn.q_proj.weight",
            Part::Projector => "linear.weight",
        }
    }

    /// Known prefixes, most specific first.
    pub fn prefixes(self) -> &'static [&'static str] {
        match self {
            Part::Vision => &[
                "paligemma_with_expert.paligemma.model.vision_tower.vision_model.",
                "model.vision_tower.vision_model.",
                "vision_tower.vision_model.",
                "vision_model.",
            ],
            Part::Backbone => &[
                "paligemma_with_expert.paligemma.model.language_model.",
                "model.language_model.",
                "language_model.model.",
                "model.",
                "",
            ],
            Part::Projector => &[
                "paligemma_with_expert.paligemma.model.multi_modal_projector.",
                "model.multi_modal_projector.",
                "multi_modal_projector.",
            ],
        }
    }
}

/// What one load applied and left out.
#[derive(Clone, Debug, Default)]
pub struct LoadReport {
    /// The checkpoint.
    pub path: PathBuf,
    /// Prefix the part was found under.
    pub prefix: String,
    /// Module paths that received a tensor.
    pub applied: Vec<String>,
    /// Checkpoint keys under the part's prefix that the module has no place for
    /// (e.g. layers beyond those it holds), in the checkpoint's naming.
    pub unused: Vec<String>,
}

/// Finds the prefix of `part` among `keys`.
pub fn find_prefix(part: Part, keys: &[String]) -> Option<&'static str> {
    part.prefixes().iter().copied().find(|prefix| {
        let marker = format!("{prefix}{}", part.marker());
        keys.iter().any(|k| *k == marker)
    })
}

fn checkpoint_error(path: &Path, message: impl ToString) -> ModelError {
    ModelError::Checkpoint { path: path.to_owned(), message: message.to_string() }
}

/// Loads one part into `module`, which keeps its own float dtype. Every tensor the
/// module holds must be present with the right shape.
pub fn load_part<M: ModuleSnapshot>(
    module: &mut M,
    part: Part,
    path: &Path,
) -> Result<LoadReport, ModelError> {
    let keys = checkpoint_keys(path)?;
    let prefix = find_prefix(part, &keys).ok_or_else(|| {
        checkpoint_error(
            path,
            format!("no {part:?} weights: no key ends in `{}` under a known prefix", part.marker()),
        )
    })?;
    let dtype = float_dtype(module);
    let mut store = SafetensorsStore::from_file(path)
        .with_from_adapter(PyTorchToBurnAdapter)
        .allow_partial(true)
        // Errors are collected in the result and reported below, key by key.
        .validate(false);
    if !prefix.is_empty() {
        store = store.with_key_remapping(format!("^{}", escape(prefix)), "");
    }
    if let Some(head) = tied_head_fallback(part, prefix, &keys) {
        store = store.with_key_remapping(format!("^{}$", escape(head)), "embed_tokens.weight");
    }
    let result = module.load_from(&mut store).map_err(|e| checkpoint_error(path, e))?;
    if let Some(error) = result.errors.first() {
        return Err(match error {
            burn::store::ApplyError::ShapeMismatch { path: key, expected, found } => ModelError::Shape {
                path: path.to_owned(),
                key: format!("{prefix}{key}"),
                expected: expected.to_vec(),
                found: found.to_vec(),
            },
            other => checkpoint_error(path, format!("{other} ({} error(s) in all)", result.errors.len())),
        });
    }
    if !result.missing.is_empty() {
        return Err(ModelError::Missing {
            path: path.to_owned(),
            missing: result.missing.iter().map(|(key, _)| format!("{prefix}{key}")).collect(),
        });
    }
    // Keys outside the prefix belong to other parts; only ours count as unused.
    let unused = result
        .unused
        .iter()
        .filter(|key| prefix.is_empty() || keys.iter().any(|k| k.strip_prefix(prefix) == Some(key.as_str())))
        .map(|key| format!("{prefix}{key}"))
        .collect();
    *module = cast_floats(module.clone(), dtype);
    Ok(LoadReport { path: path.to_owned(), prefix: prefix.to_owned(), applied: result.applied, unused })
}

fn escape(key: &str) -> String {
    key.replace('.', r"\.")
}

/// The keys of a safetensors file.
pub fn checkpoint_keys(path: &Path) -> Result<Vec<String>, ModelError> {
    if !path.is_file() {
        return Err(ModelError::io(path, std::io::Error::from(std::io::ErrorKind::NotFound)));
    }
    SafetensorsStore::from_file(path).keys().map_err(|e| checkpoint_error(path, e))
}

/// Some π0.5 exports keep the tied table only as `lm_head.weight`; the embedding is
/// then read from there.
fn tied_head_fallback<'k>(part: Part, prefix: &str, keys: &'k [String]) -> Option<&'k str> {
    let embedding = format!("{prefix}embed_tokens.weight");
    if part != Part::Backbone || keys.contains(&embedding) {
        return None;
    }
    keys.iter().map(String::as_str).filter(|k| k.ends_with("lm_head.weight")).min_by_key(|k| k.len())
}

/// Loads the SigLIP tower.
pub fn load_vision(vision: &mut Vision, path: &Path) -> Result<LoadReport, ModelError> {
    load_part(vision, Part::Vision, path)
}

/// Loads the Gemma decoder (only the layers `backbone` holds).
pub fn load_backbone(backbone: &mut Backbone, path: &Path) -> Result<LoadReport, ModelError> {
    load_part(backbone, Part::Backbone, path)
}

/// Loads the projector.
pub fn load_projector(projector: &mut Projector, path: &Path) -> Result<LoadReport, ModelError> {
    load_part(projector, Part::Projector, path)
}

/// What loading a whole planner used.
#[derive(Clone, Debug)]
pub struct PlannerLoadReport {
    /// Vision tower, projector and backbone, in that order.
    pub parts: [LoadReport; 3],
    /// Checkpoint keys outside every part's prefix (e.g. π0.5's action expert, a tied
    /// `lm_head.weight`), left untouched.
    pub unclaimed: Vec<String>,
}

/// Loads a whole planner from a PaliGemma or π0.5 checkpoint.
pub fn load_planner(planner: &mut Planner, path: &Path) -> Result<PlannerLoadReport, ModelError> {
    let parts = [
        load_vision(&mut planner.vision_tower, path)?,
        load_projector(&mut planner.multi_modal_projector, path)?,
        load_backbone(&mut planner.language_model, path)?,
    ];
    // A planner is never partial: layers beyond the configured ones would silently
    // move the penultimate layer the anchor reads.
    if let Some(key) = parts.iter().flat_map(|part| &part.unused).next() {
        return Err(checkpoint_error(
            path,
            format!(
                "`{key}` has no place in the configured planner (is the preset's depth or width that of the checkpoint?)"
            ),
        ));
    }
    let unclaimed = checkpoint_keys(path)?
        .into_iter()
        .filter(|key| !parts.iter().any(|part| !part.prefix.is_empty() && key.starts_with(&part.prefix)))
        .collect();
    Ok(PlannerLoadReport { parts, unclaimed })
}

/// The dtype of the module's first float parameter (the run's float type), if any.
fn float_dtype<M: Module>(module: &M) -> Option<FloatDType> {
    struct First(Option<FloatDType>);
    impl burn::module::ModuleVisitor for First {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if self.0.is_none() {
                self.0 = Some(param.val().dtype().into());
            }
        }
    }
    let mut first = First(None);
    module.visit(&mut first);
    first.0
}

/// Casts every float parameter to `dtype` (checkpoints keep their own dtype on load).
pub fn cast_floats<M: Module>(module: M, dtype: Option<FloatDType>) -> M {
    struct Cast(FloatDType);
    impl ModuleMapper for Cast {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let dtype = self.0;
            param.map(|t| if FloatDType::from(t.dtype()) == dtype { t } else { t.cast(dtype) })
        }
    }
    match dtype {
        Some(dtype) => module.map(&mut Cast(dtype)),
        None => module,
    }
}

/// Whether a selector module path belongs to a trainable part: everything except
/// the vision tower and the context backbone's base weights (LoRA factors count).
pub fn is_trainable(path: &str) -> bool {
    ["anchor.", "pruning.", "scorer.", "context.state_mlp."].iter().any(|p| path.starts_with(p))
        || path.contains(".lora.")
}

fn trainable_filter(path: &str, _container: &str) -> bool {
    is_trainable(path)
}

/// Writes the trainable selector weights (and LoRA factors) as safetensors.
pub fn save_trainable(selector: &Selector, path: &Path) -> Result<(), ModelError> {
    let mut store = SafetensorsStore::from_file(path).with_predicate(trainable_filter).overwrite(true);
    selector.save_into(&mut store).map_err(|e| checkpoint_error(path, e))
}

/// Reads weights written by [`save_trainable`]; every trainable tensor must be there.
pub fn load_trainable(selector: &mut Selector, path: &Path) -> Result<LoadReport, ModelError> {
    let store = SafetensorsStore::from_file(path).with_predicate(trainable_filter).allow_partial(true);
    apply_store(selector, store, path, is_trainable)
}

/// Whether a selector module path is stored when the selector phase trained the vision
/// tower: the trainable parts and the tower.
pub fn is_trainable_or_vision(path: &str) -> bool {
    is_trainable(path) || path.starts_with("vision.")
}

fn trainable_or_vision_filter(path: &str, _container: &str) -> bool {
    is_trainable_or_vision(path)
}

/// Writes the selector's own tensors: the trainable ones, and the vision tower with
/// `with_vision` (a selector phase that trained it; otherwise it is the planner's).
pub fn save_selector_weights(selector: &Selector, path: &Path, with_vision: bool) -> Result<(), ModelError> {
    if !with_vision {
        return save_trainable(selector, path);
    }
    let mut store =
        SafetensorsStore::from_file(path).with_predicate(trainable_or_vision_filter).overwrite(true);
    selector.save_into(&mut store).map_err(|e| checkpoint_error(path, e))
}

/// Reads weights written by [`save_selector_weights`] with the same `with_vision`.
pub fn load_selector_weights(
    selector: &mut Selector,
    path: &Path,
    with_vision: bool,
) -> Result<LoadReport, ModelError> {
    if !with_vision {
        return load_trainable(selector, path);
    }
    let store =
        SafetensorsStore::from_file(path).with_predicate(trainable_or_vision_filter).allow_partial(true);
    apply_store(selector, store, path, is_trainable_or_vision)
}

/// Writes every tensor of `module` (LoRA factors included) under its own module
/// paths, in burn's layout: the format of training checkpoints.
pub fn save_module<M: ModuleSnapshot>(module: &M, path: &Path) -> Result<(), ModelError> {
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    module.save_into(&mut store).map_err(|e| checkpoint_error(path, e))
}

/// Reads a file written by [`save_module`] into a module of the same structure;
/// every tensor must be there and every tensor of the file must find its place.
pub fn load_module<M: ModuleSnapshot + Clone>(module: &mut M, path: &Path) -> Result<LoadReport, ModelError> {
    apply_store(module, SafetensorsStore::from_file(path), path, |_| true)
}

/// Applies `store` to `module`; every module path that `required` selects must be filled.
fn apply_store<M: ModuleSnapshot + Clone>(
    module: &mut M,
    store: SafetensorsStore,
    path: &Path,
    required: fn(&str) -> bool,
) -> Result<LoadReport, ModelError> {
    if !path.is_file() {
        return Err(ModelError::io(path, std::io::Error::from(std::io::ErrorKind::NotFound)));
    }
    let mut store = store.validate(false);
    let dtype = float_dtype(module);
    let result = module.load_from(&mut store).map_err(|e| checkpoint_error(path, e))?;
    if let Some(error) = result.errors.first() {
        return Err(checkpoint_error(path, format!("{error} ({} error(s) in all)", result.errors.len())));
    }
    // A tensor without a place means the module differs from the one saved, e.g.
    // LoRA factors offered to a module without adapters: refuse rather than drop them.
    if let Some(key) = result.unused.first() {
        return Err(checkpoint_error(
            path,
            format!(
                "`{key}` has no place in this model ({} such tensor(s); were adapters attached with `with_lora`?)",
                result.unused.len()
            ),
        ));
    }
    *module = cast_floats(module.clone(), dtype);
    let missing: Vec<String> = result.missing.into_iter().map(|(k, _)| k).filter(|k| required(k)).collect();
    if !missing.is_empty() {
        return Err(ModelError::Missing { path: path.to_owned(), missing });
    }
    Ok(LoadReport {
        path: path.to_owned(),
        prefix: String::new(),
        applied: result.applied,
        unused: result.unused,
    })
}

/// Writes the whole selector with its LoRA adapters merged into the context
/// layers (`W + α/r · A B`), for deployment without adapter code.
pub fn export_merged(selector: &Selector, path: &Path) -> Result<(), ModelError> {
    let merged = selector.clone().materialize();
    let mut store = SafetensorsStore::from_file(path).overwrite(true);
    merged.save_into(&mut store).map_err(|e| checkpoint_error(path, e))
}

/// Reads a file written by [`export_merged`] into a selector without adapters.
pub fn load_merged(selector: &mut Selector, path: &Path) -> Result<LoadReport, ModelError> {
    apply_store(selector, SafetensorsStore::from_file(path), path, |_| true)
}
