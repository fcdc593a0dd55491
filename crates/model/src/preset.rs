//! Model presets: the TOML `[model]` table of `configs/mini.toml` and
//! `configs/paper.toml`, resolved into the module configurations.
//!
//! A preset names only free choices; widths that follow from another part (the
//! anchor width is the backbone width, the pruning input is the vision width) are
//! derived here, so a preset cannot contradict itself.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::anchor::AnchorConfig;
use crate::backbone::BackboneConfig;
use crate::context::ContextConfig;
use crate::error::ModelError;
use crate::planner::PlannerConfig;
use crate::pruning::PruningConfig;
use crate::scorer::ScorerConfig;
use crate::selector::{LoraConfig, SelectorConfig};
use crate::vision::VisionConfig;

/// The `[model]` table of a preset file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelPreset {
    /// Preset name, for logs and run directories.
    pub name: String,
    /// Action-chunk horizon `H`; must match the labels' horizon.
    pub horizon: usize,
    /// Action width `d_a` of the dataset.
    pub action_dim: usize,
    /// State width `d_s` of the dataset.
    pub state_dim: usize,
    /// Width of the datasets' `observation.environment_state` (simulator state), read only
    /// by the pretraining's auxiliary target and the privileged probe; 0 when the datasets
    /// record none.
    pub environment_dim: usize,
    /// Cameras per observation.
    pub cameras: usize,
    /// Backbone layers `ℓ_m` of the shallow context pass.
    pub context_layers: usize,
    /// SigLIP tower.
    pub vision: VisionConfig,
    /// Gemma backbone.
    pub backbone: BackboneConfig,
    /// Anchor MLP and history attention.
    pub anchor: AnchorPreset,
    /// Coordinate module.
    pub pruning: PruningPreset,
    /// Scoring head.
    pub scorer: ScorerPreset,
    /// LoRA on the context layers.
    pub lora: LoraConfig,
    /// Command generation.
    pub planner: PlannerPreset,
}

/// Free choices of the anchor module.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AnchorPreset {
    /// Hidden width of `MLP_anchor`.
    pub d_hidden: usize,
    /// History attention heads.
    pub num_heads: usize,
}

/// Free choices of the pruning module.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PruningPreset {
    /// Tokens kept per camera `K`.
    pub tokens: usize,
    /// Learned queries.
    pub queries: usize,
    /// Coordinate-context width.
    pub width: usize,
    /// Cross-attention heads.
    pub num_heads: usize,
}

/// Free choices of the scoring head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScorerPreset {
    /// Scoring width `d_r`.
    pub d_model: usize,
    /// Transformer layers.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// Feed-forward width.
    pub d_ff: usize,
}

/// Free choices of command generation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannerPreset {
    /// Most tokens generated for one command.
    pub max_command_tokens: usize,
    /// Bins per state dimension when the state is written into the prompt.
    pub state_bins: usize,
}

#[derive(Deserialize)]
struct PresetFile {
    model: toml::Value,
}

impl ModelPreset {
    /// Reads the `[model]` table of `path`, rejecting unknown keys (with the nearest
    /// valid name) and values that cannot build a model. Other tables are left to
    /// their own readers.
    pub fn from_file(path: &Path) -> Result<Self, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        Self::from_toml_str(&text, path)
    }

    /// As [`ModelPreset::from_file`], from text; `path` only names the source in errors.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ModelError> {
        let config_error = |message: String| ModelError::Config { path: path.to_owned(), message };
        let file: PresetFile = toml::from_str(text).map_err(|e| config_error(e.message().to_owned()))?;
        // Key names are checked against the schema first, so a misspelt key is reported
        // as itself rather than as the required key it failed to provide.
        let schema = toml::Value::try_from(Self::paper()).expect("a preset serialises");
        if let Some((key, nearest)) = unknown_key(&file.model, &schema, "model") {
            let hint = nearest.map(|n| format!("; did you mean `{n}`?")).unwrap_or_default();
            return Err(config_error(format!("unknown key `{key}`{hint}")));
        }
        if let Some((key, _)) = unknown_key(&schema, &file.model, "model") {
            return Err(config_error(format!("missing key `{key}`")));
        }
        let preset: Self = file
            .model
            .try_into()
            .map_err(|e: toml::de::Error| config_error(format!("[model]: {}", e.message())))?;
        preset.validate(path)?;
        Ok(preset)
    }

    /// The paper's preset (supplement Table 5), as `configs/paper.toml` writes it.
    pub fn paper() -> Self {
        Self {
            name: "paper".into(),
            horizon: 50,
            action_dim: 7,
            state_dim: 8,
            environment_dim: 0,
            cameras: 2,
            context_layers: 8,
            vision: VisionConfig::new(),
            backbone: BackboneConfig::new(),
            anchor: AnchorPreset { d_hidden: 2048, num_heads: 8 },
            pruning: PruningPreset { tokens: 32, queries: 4, width: 512, num_heads: 8 },
            scorer: ScorerPreset { d_model: 1024, num_layers: 2, num_heads: 8, d_ff: 4096 },
            lora: LoraConfig::new(),
            planner: PlannerPreset { max_command_tokens: 32, state_bins: 256 },
        }
    }

    fn validate(&self, path: &Path) -> Result<(), ModelError> {
        let invalid = |field: &str, message: String| {
            Err(ModelError::Invalid { path: path.to_owned(), field: format!("model.{field}"), message })
        };
        let b = &self.backbone;
        let v = &self.vision;
        if self.horizon == 0 {
            return invalid("horizon", "must be at least 1".into());
        }
        if self.cameras == 0 {
            return invalid("cameras", "must be at least 1".into());
        }
        for (field, value) in [
            ("vision.num_attention_heads", v.num_attention_heads),
            ("backbone.num_attention_heads", b.num_attention_heads),
            ("backbone.num_key_value_heads", b.num_key_value_heads),
            ("pruning.queries", self.pruning.queries),
            ("pruning.width", self.pruning.width),
            ("scorer.d_model", self.scorer.d_model),
            ("scorer.num_layers", self.scorer.num_layers),
        ] {
            if value == 0 {
                return invalid(field, "must be at least 1".into());
            }
        }
        if v.patch_size == 0 || v.image_size % v.patch_size != 0 {
            return invalid(
                "vision.image_size",
                format!("{} is not a multiple of the patch size {}", v.image_size, v.patch_size),
            );
        }
        if v.hidden_size % v.num_attention_heads != 0 {
            return invalid(
                "vision.num_attention_heads",
                format!("{} does not divide the width {}", v.num_attention_heads, v.hidden_size),
            );
        }
        if b.num_attention_heads % b.num_key_value_heads != 0 {
            return invalid(
                "backbone.num_key_value_heads",
                format!("{} does not divide {} query heads", b.num_key_value_heads, b.num_attention_heads),
            );
        }
        if b.head_dim % 2 != 0 {
            return invalid("backbone.head_dim", "must be even for the rotary embedding".into());
        }
        if !(1..=b.num_hidden_layers).contains(&self.context_layers) {
            return invalid(
                "context_layers",
                format!("{} is outside 1..={}", self.context_layers, b.num_hidden_layers),
            );
        }
        if b.num_hidden_layers < 2 {
            return invalid(
                "backbone.num_hidden_layers",
                "the anchor reads the penultimate layer, so at least 2".into(),
            );
        }
        for (field, width, heads) in [
            ("anchor.num_heads", b.hidden_size, self.anchor.num_heads),
            ("pruning.num_heads", self.pruning.width, self.pruning.num_heads),
            ("scorer.num_heads", self.scorer.d_model, self.scorer.num_heads),
        ] {
            if heads == 0 || width % heads != 0 {
                return invalid(field, format!("{heads} does not divide the width {width}"));
            }
        }
        if self.pruning.tokens == 0 || self.lora.rank == 0 || self.planner.state_bins < 2 {
            return invalid(
                "pruning.tokens / lora.rank / planner.state_bins",
                "must be positive (bins ≥ 2)".into(),
            );
        }
        Ok(())
    }

    /// The selector's module configuration.
    pub fn selector_config(&self) -> SelectorConfig {
        let d = self.backbone.hidden_size;
        SelectorConfig::new(
            self.vision.clone(),
            AnchorConfig::new(d, self.anchor.d_hidden).with_num_heads(self.anchor.num_heads),
            PruningConfig::new(d, self.vision.hidden_size, d, self.vision.grid_side())
                .with_tokens(self.pruning.tokens)
                .with_queries(self.pruning.queries)
                .with_width(self.pruning.width)
                .with_num_heads(self.pruning.num_heads),
            ContextConfig::new(self.backbone.clone(), self.state_dim).with_layers(self.context_layers),
            ScorerConfig::new(d, self.action_dim, self.horizon)
                .with_d_model(self.scorer.d_model)
                .with_num_layers(self.scorer.num_layers)
                .with_num_heads(self.scorer.num_heads)
                .with_d_ff(self.scorer.d_ff),
            self.lora.clone(),
            self.cameras,
        )
    }

    /// The planner's module configuration.
    pub fn planner_config(&self) -> PlannerConfig {
        PlannerConfig::new(self.vision.clone(), self.backbone.clone())
            .with_max_command_tokens(self.planner.max_command_tokens)
            .with_state_bins(self.planner.state_bins)
    }
}

/// The first key of `given` that `known` lacks, as a dotted path, with the nearest
/// sibling name when one is close.
pub fn unknown_key(
    given: &toml::Value,
    known: &toml::Value,
    prefix: &str,
) -> Option<(String, Option<String>)> {
    let (toml::Value::Table(given), toml::Value::Table(known)) = (given, known) else {
        return None;
    };
    for (key, value) in given {
        let path = format!("{prefix}.{key}");
        match known.get(key) {
            None => {
                let nearest = known
                    .keys()
                    .map(|k| (edit_distance(k, key), k))
                    .filter(|(distance, k)| *distance <= 2.max(k.len() / 3))
                    .min()
                    .map(|(_, k)| format!("{prefix}.{k}"));
                return Some((path, nearest));
            }
            Some(inner) => {
                if let Some(found) = unknown_key(value, inner, &path) {
                    return Some(found);
                }
            }
        }
    }
    None
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut previous = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let substitution = previous + usize::from(ca != cb);
            previous = row[j + 1];
            row[j + 1] = substitution.min(row[j] + 1).min(previous + 1);
        }
    }
    row[b.len()]
}
