//! A trained policy as one portable folder: what every runtime path (the closed loop, the
//! offline evaluation, the policy server) loads, with nothing outside it named.
//!
//! ```text
//! POLICY/
//!   policy.json            format version, cameras in order, image size, horizon, widths,
//!                          objective, how the weights are stored, provenance
//!   model.toml             the resolved `[model]` preset
//!   tokenizer.json         the planner's tokenizer
//!   norm_stats.json        state and action statistics of the whole training mix
//!                          (openpi's `assets/<robot>/norm_stats.json` layout)
//!   planner.safetensors    the planner (hard-linked from its checkpoint where possible)
//!   selector.safetensors   the selector's own tensors (heads, LoRA factors; the vision
//!                          tower too where the selector trained it), or with `merged`
//!                          the whole selector with LoRA folded in
//! ```
//!
//! The folder is written into a hidden sibling and renamed into place, so a folder with a
//! `policy.json` is complete. Loading refuses an unknown format version, a missing file
//! and a tensor of the wrong shape with an error naming the file.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use sparkvla_data::files::{Siblings, publish};
use sparkvla_data::loader::ChunkSource;
use sparkvla_data::stats::{NORM_STATS, NormStats};

use crate::error::ModelError;
use crate::planner::Planner;
use crate::preset::ModelPreset;
use crate::selector::{Selector, SelectorObjective};
use crate::tokenizer::CommandTokenizer;
use crate::weights::{
    export_merged, load_merged, load_module, load_selector_weights, save_module, save_selector_weights,
};

/// The bundle's description.
pub const POLICY_JSON: &str = "policy.json";
/// The resolved model preset.
pub const MODEL_TOML: &str = "model.toml";
/// The planner's tokenizer.
pub const TOKENIZER_JSON: &str = "tokenizer.json";
/// The planner's weights.
pub const PLANNER_WEIGHTS: &str = "planner.safetensors";
/// The selector's weights.
pub const SELECTOR_WEIGHTS: &str = "selector.safetensors";
/// The layout version this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Every file of a bundle, `policy.json` last.
pub const FILES: [&str; 6] =
    [MODEL_TOML, TOKENIZER_JSON, NORM_STATS, PLANNER_WEIGHTS, SELECTOR_WEIGHTS, POLICY_JSON];
/// The source revision of this build, recorded in the bundles it writes.
pub const BUILD_REVISION: &str = env!("SPARKVLA_GIT_REVISION");

/// How `planner.safetensors` holds the planner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PlannerWeights {
    /// Every tensor, no adapters.
    Full,
    /// The base weights and the planner phase's LoRA factors (merged on load).
    Lora,
}

/// How `selector.safetensors` holds the selector.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SelectorWeights {
    /// The selector's own tensors; the vision tower and the context layers' base are the
    /// planner's.
    Trainable,
    /// As `trainable`, plus the vision tower the selector phase trained.
    TrainableWithVision,
    /// The whole selector with its LoRA folded into the context layers.
    Merged,
}

/// `policy.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyManifest {
    /// Layout version ([`FORMAT_VERSION`]).
    pub format_version: u32,
    /// The model preset's name.
    pub preset: String,
    /// What the selector's scores were trained for.
    pub objective: SelectorObjective,
    /// The stop term's weight `λ_stop` in the loss it trained on: what an offline
    /// evaluation reports the loss with (absent from bundles that predate the field).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda_stop: Option<f64>,
    /// The chunks it was scored on in training (recorded, the executor's proposals, or
    /// mixed): what an offline evaluation scores it on (absent from bundles that predate
    /// the field).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chunk: Option<ChunkSource>,
    /// Camera feature keys in the order the model takes them.
    pub cameras: Vec<String>,
    /// Side of the square images the vision tower takes.
    pub image_size: usize,
    /// Chunk horizon `H`.
    pub horizon: usize,
    /// State width.
    pub state_dim: usize,
    /// Action width.
    pub action_dim: usize,
    /// How the planner is stored.
    pub planner_weights: PlannerWeights,
    /// How the selector is stored.
    pub selector_weights: SelectorWeights,
    /// Hash of the label configuration the selector trained on.
    pub labels_hash: String,
    /// Source revision of the build that trained it (`unknown` outside a git checkout).
    pub git_revision: String,
    /// The checkpoint it was made from, as it was named then (provenance only).
    pub source_checkpoint: String,
    /// That checkpoint's optimizer step.
    pub step: u64,
}

/// What a bundle is made of, for [`write_bundle`].
#[derive(Debug)]
pub struct BundleContents<'a> {
    /// `policy.json` (its widths must match `preset`).
    pub manifest: PolicyManifest,
    /// The resolved preset.
    pub preset: &'a ModelPreset,
    /// The tokenizer.
    pub tokenizer: &'a CommandTokenizer,
    /// The training mix's statistics.
    pub stats: &'a NormStats,
    /// The planner.
    pub planner: BundlePlanner<'a>,
    /// The selector as trained (with its LoRA adapters).
    pub selector: &'a Selector,
}

/// Where a bundle's planner comes from.
#[derive(Debug)]
pub enum BundlePlanner<'a> {
    /// A planner checkpoint's weights file, linked or copied as it is
    /// (`manifest.planner_weights` says how it stores the planner).
    File(&'a Path),
    /// A planner in memory, adapters merged, written in full (`planner_weights = full`).
    Module(&'a Planner),
}

/// Writes a bundle at `out`, replacing one that is there: into a hidden sibling, renamed
/// into place at the end.
pub fn write_bundle(out: &Path, contents: &BundleContents<'_>) -> Result<(), ModelError> {
    check_widths(&contents.manifest, contents.preset, out)?;
    staged(out, |dir| fill(dir, contents))
}

/// Copies the bundle in `from` to `out` (hard links where possible), checking its format
/// first; the copy appears whole or not at all.
pub fn copy_bundle(from: &Path, out: &Path) -> Result<(), ModelError> {
    PolicyBundle::read_manifest(from)?;
    staged(out, |dir| {
        for name in FILES {
            let source = from.join(name);
            if !source.is_file() {
                return Err(ModelError::Bundle {
                    path: source,
                    message: "missing from the policy bundle".into(),
                });
            }
            link_or_copy(&source, &dir.join(name))?;
        }
        Ok(())
    })
}

/// Runs `fill` on a hidden sibling of `out` and renames it into place.
fn staged(out: &Path, fill: impl FnOnce(&Path) -> Result<(), ModelError>) -> Result<(), ModelError> {
    // Only a bundle (its files and nothing else) or an empty folder is replaced; refused
    // here, with the bundle's own message, before `publish` looks.
    let replaceable = std::fs::read_dir(out)
        .is_ok_and(|entries| entries.flatten().all(|e| FILES.contains(&&*e.file_name().to_string_lossy())));
    if out.exists() && !replaceable {
        return Err(ModelError::Bundle {
            path: out.to_owned(),
            message: "exists and is not a policy bundle; refusing to replace it".into(),
        });
    }
    publish(out, Siblings::Hidden, |_| true, fill)
}

fn fill(dir: &Path, contents: &BundleContents<'_>) -> Result<(), ModelError> {
    let manifest = &contents.manifest;
    let model =
        toml::to_string(&PresetTable { model: contents.preset.clone() }).expect("a preset serialises");
    write_text(&dir.join(MODEL_TOML), &model)?;
    contents.tokenizer.save(&dir.join(TOKENIZER_JSON))?;
    contents.stats.write(&dir.join(NORM_STATS))?;
    let planner = dir.join(PLANNER_WEIGHTS);
    match (&contents.planner, manifest.planner_weights) {
        (BundlePlanner::File(file), _) => link_or_copy(file, &planner)?,
        (BundlePlanner::Module(module), PlannerWeights::Full) => save_module(*module, &planner)?,
        (BundlePlanner::Module(_), PlannerWeights::Lora) => {
            return Err(ModelError::Bundle {
                path: dir.join(POLICY_JSON),
                message: "`planner_weights = lora` needs the planner checkpoint's file".into(),
            });
        }
    }
    let selector = dir.join(SELECTOR_WEIGHTS);
    match manifest.selector_weights {
        SelectorWeights::Merged => export_merged(contents.selector, &selector)?,
        own => {
            save_selector_weights(contents.selector, &selector, own == SelectorWeights::TrainableWithVision)?
        }
    }
    // Last: a folder with a policy.json has every other file.
    let json = serde_json::to_string_pretty(manifest).expect("the manifest serialises");
    write_text(&dir.join(POLICY_JSON), &(json + "\n"))
}

/// A loaded bundle: the models on a device, with their tokenizer and normaliser.
#[derive(Debug)]
pub struct PolicyBundle {
    /// The folder it was loaded from.
    pub dir: PathBuf,
    /// `policy.json`.
    pub manifest: PolicyManifest,
    /// The model preset.
    pub preset: ModelPreset,
    /// The planner's tokenizer.
    pub tokenizer: CommandTokenizer,
    /// The training mix's statistics.
    pub stats: NormStats,
    /// The planner, adapters merged.
    pub planner: Planner,
    /// The selector built on it.
    pub selector: Selector,
}

impl PolicyBundle {
    /// Whether `dir` holds a bundle (its `policy.json`).
    pub fn is_bundle(dir: &Path) -> bool {
        dir.join(POLICY_JSON).is_file()
    }

    /// Reads `policy.json` alone, refusing another format version first.
    pub fn read_manifest(dir: &Path) -> Result<PolicyManifest, ModelError> {
        let path = dir.join(POLICY_JSON);
        let bundle_error = |message: String| ModelError::Bundle { path: path.clone(), message };
        let text = std::fs::read_to_string(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => {
                bundle_error("missing: not a policy bundle (write one with `sparkvla export`)".into())
            }
            _ => ModelError::io(&path, e),
        })?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| bundle_error(e.to_string()))?;
        match value.get("format_version").and_then(serde_json::Value::as_u64) {
            Some(v) if v == u64::from(FORMAT_VERSION) => {}
            Some(v) => {
                return Err(bundle_error(format!(
                    "format version {v}; this build reads version {FORMAT_VERSION}"
                )));
            }
            None => return Err(bundle_error("no `format_version`".into())),
        }
        serde_json::from_value(value).map_err(|e| bundle_error(e.to_string()))
    }

    /// Loads the bundle in `dir` on `device`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let manifest = Self::read_manifest(dir)?;
        let required = |name: &str| -> Result<PathBuf, ModelError> {
            let path = dir.join(name);
            if path.is_file() {
                Ok(path)
            } else {
                Err(ModelError::Bundle { path, message: "missing from the policy bundle".into() })
            }
        };
        let model_toml = required(MODEL_TOML)?;
        let preset = ModelPreset::from_file(&model_toml)?;
        check_widths(&manifest, &preset, dir)?;
        let tokenizer = CommandTokenizer::from_file(&required(TOKENIZER_JSON)?)?;
        let stats = NormStats::read(&required(NORM_STATS)?)?;
        let mut planner = preset.planner_config().init(device);
        if manifest.planner_weights == PlannerWeights::Lora {
            planner = planner.with_lora(&preset.lora);
        }
        load_module(&mut planner, &required(PLANNER_WEIGHTS)?)?;
        let planner = planner.materialize();
        let selector_file = required(SELECTOR_WEIGHTS)?;
        let config = preset.selector_config();
        let selector = match manifest.selector_weights {
            SelectorWeights::Merged => {
                let mut selector = Selector::from_planner(&config, &planner, device);
                load_merged(&mut selector, &selector_file)?;
                selector
            }
            own => {
                let mut selector = Selector::from_planner(&config, &planner, device).with_lora(&config.lora);
                load_selector_weights(
                    &mut selector,
                    &selector_file,
                    own == SelectorWeights::TrainableWithVision,
                )?;
                selector
            }
        };
        Ok(Self { dir: dir.to_owned(), manifest, preset, tokenizer, stats, planner, selector })
    }
}

impl PolicyBundle {
    /// Writes this policy at `out` with the selector's LoRA folded into its context layers
    /// and the planner in full: one file per model, for runtimes without adapter code.
    pub fn write_merged(&self, out: &Path) -> Result<(), ModelError> {
        let mut manifest = self.manifest.clone();
        manifest.selector_weights = SelectorWeights::Merged;
        manifest.planner_weights = PlannerWeights::Full;
        let contents = BundleContents {
            manifest,
            preset: &self.preset,
            tokenizer: &self.tokenizer,
            stats: &self.stats,
            planner: BundlePlanner::Module(&self.planner),
            selector: &self.selector,
        };
        write_bundle(out, &contents)
    }
}

#[derive(Serialize)]
struct PresetTable {
    model: ModelPreset,
}

/// `policy.json`'s widths must be the preset's: the manifest is what a client reads.
fn check_widths(manifest: &PolicyManifest, preset: &ModelPreset, dir: &Path) -> Result<(), ModelError> {
    let pairs = [
        ("image_size", manifest.image_size, preset.vision.image_size),
        ("horizon", manifest.horizon, preset.horizon),
        ("state_dim", manifest.state_dim, preset.state_dim),
        ("action_dim", manifest.action_dim, preset.action_dim),
        ("cameras", manifest.cameras.len(), preset.cameras),
    ];
    for (key, listed, model) in pairs {
        if listed != model {
            return Err(ModelError::Bundle {
                path: dir.join(POLICY_JSON),
                message: format!("`{key}` is {listed}, the model in {MODEL_TOML} has {model}"),
            });
        }
    }
    Ok(())
}

fn write_text(path: &Path, text: &str) -> Result<(), ModelError> {
    std::fs::write(path, text).map_err(|e| ModelError::io(path, e))
}

/// A hard link where the file system allows one (a planner of gigabytes costs nothing per
/// checkpoint), a copy otherwise.
fn link_or_copy(from: &Path, to: &Path) -> Result<(), ModelError> {
    if std::fs::hard_link(from, to).is_ok() {
        return Ok(());
    }
    std::fs::copy(from, to).map(|_| ()).map_err(|e| ModelError::io(from, e))
}

/// A short, stable hash of `text` (FNV-1a, 64 bits, hex): names a configuration in a
/// manifest without a cryptographic dependency.
pub fn fingerprint(text: &str) -> String {
    let hash = text
        .bytes()
        .fold(0xcbf2_9ce4_8422_2325_u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3));
    format!("{hash:016x}")
}
