//! The run configuration: one TOML file with `[model]` (read by the model crate's
//! preset), `[data]` and `[train]`. Every key is required, unknown keys are rejected
//! with the nearest valid name, `--set key=value` overrides any key, and values are
//! checked before any compute. The resolved file is saved as `RUN/config.toml`.

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use sparkvla_model::ModelPreset;
use sparkvla_model::device::DeviceKind;
use sparkvla_model::preset::unknown_key;
pub use sparkvla_model::selector::{SelectorObjective, SelectorVision};

use sparkvla_data::loader::ChunkSource;

use crate::error::{Result, TrainError};

/// A whole run configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    /// The model preset (`[model]`).
    pub model: ModelPreset,
    /// Where the labels come from (`[data]`).
    pub data: DataConfig,
    /// Phases and optimisation (`[train]`).
    pub train: TrainConfig,
}

/// `[data]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DataConfig {
    /// Training labels (`sparkvla labels build --out DIR`); the datasets are the ones
    /// their manifest names.
    pub labels: PathBuf,
    /// Held-out labels for validation during training; empty for none.
    pub validation: PathBuf,
    /// Share of demonstration samples in each batch (supplement: 0.3).
    pub demo_fraction: f64,
    /// Episodes of decoded data the loader keeps in memory.
    pub episode_cache: usize,
}

/// A training phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    /// Action-chunk regression through the planner's vision tower and backbone (the
    /// mini stand-in for VLA pretraining); the planner phase starts from it.
    Pretrain,
    /// Next-token cross-entropy on the subtask command.
    Planner,
    /// The stop-aware ranking loss, on top of a frozen planner.
    Selector,
}

impl Phase {
    /// The phase's name, also its directory in the run.
    pub fn name(self) -> &'static str {
        match self {
            Self::Pretrain => "pretrain",
            Self::Planner => "planner",
            Self::Selector => "selector",
        }
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Floating-point format of the training compute.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 weights, gradients and optimizer state.
    F32,
    /// bf16 compute with f32 master weights: refused, burn 0.22 has no mixed-precision
    /// training (no autocast, no master copies), and pure bf16 AdamW loses small updates.
    Bf16,
}

/// `[train]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Phases run in order; a selector phase after a planner phase starts from it.
    pub phases: Vec<Phase>,
    /// Run directory: `config.toml`, `tokenizer.json`, and a directory per phase.
    pub run_dir: PathBuf,
    /// Devices: one name (`flex`, `libtorch`, `cuda:0`) or several CUDA devices for
    /// data-parallel training.
    pub devices: Vec<String>,
    /// Compute precision; only `f32` trains in this version (see [`Precision::Bf16`]).
    pub precision: Precision,
    /// Seed of the sampler, of fresh weights and of the validation subset.
    pub seed: u64,
    /// Optimizer steps between checkpoints (the last step is always saved).
    pub checkpoint_every: u64,
    /// Optimizer steps between validations; 0 for none (the last step is always validated).
    pub validate_every: u64,
    /// Held-out samples used by each validation (spread evenly over the labels).
    pub validation_samples: usize,
    /// Parts each device's micro-batch is split into, their forward and backward passes
    /// run at once on threads of their own ([`crate::micro_batch`]); 0 = one per core
    /// (rayon's thread count) on `flex`, one on libtorch and CUDA.
    pub micro_batch_parts: usize,
    /// The pretraining phase.
    pub pretrain: PretrainPhase,
    /// The planner phase.
    pub planner: PlannerPhase,
    /// The selector phase.
    pub selector: SelectorPhase,
}

/// Optimisation settings shared by both phases.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Optimization {
    /// Optimizer steps.
    pub steps: u64,
    /// Global batch: samples per optimizer step, over every device and accumulation.
    pub batch: usize,
    /// Micro-batches accumulated per optimizer step.
    pub accumulation: usize,
    /// Linear warm-up steps from 0 to the peak learning rates.
    pub warmup: u64,
    /// Learning-rate shape after the warm-up.
    pub schedule: ScheduleKind,
    /// AdamW decoupled weight decay (PyTorch's default for AdamW: 0.01).
    pub weight_decay: f64,
    /// Global gradient-norm clip over every trainable tensor; 0 disables it.
    pub clip_norm: f64,
}

/// Learning-rate shape after the warm-up.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScheduleKind {
    /// The peak rate until the end.
    Constant,
    /// Half a cosine from the peak to zero at the last step.
    Cosine,
}

/// What the planner phase trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlannerMode {
    /// Every planner weight.
    Full,
    /// LoRA adapters on the decoder's projections (`model.lora`); the rest frozen.
    Lora,
}

/// `[train.pretrain]`: the planner's vision tower, projector and backbone regress the
/// next actions of the current command's recorded chunk from `[images; state; c_k]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PretrainPhase {
    /// Optimisation.
    #[serde(flatten)]
    pub optimization: Optimization,
    /// Peak learning rate.
    pub lr: f64,
    /// Actions predicted from each observation (at most `model.horizon`).
    pub actions: usize,
    /// Weight of the auxiliary regression of the recorded simulator state
    /// (`observation.environment_state`, `model.environment_dim` wide) beside the action
    /// loss; 0 turns it off.
    pub environment_weight: f64,
}

/// `[train.planner]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannerPhase {
    /// Optimisation.
    #[serde(flatten)]
    pub optimization: Optimization,
    /// Peak learning rate.
    pub lr: f64,
    /// Full fine-tuning or LoRA.
    pub mode: PlannerMode,
    /// `scratch` for fresh weights, or a PaliGemma / π0.5 safetensors file.
    pub init: String,
    /// `word-level` to build a tokenizer from the labels' texts, or a `tokenizer.json`.
    pub tokenizer: String,
    /// Training augmentation: the onset frames the planner reads are translated by up to
    /// this many pixels along each axis, per camera, drawn per sample and epoch; 0 turns
    /// it off. Validation and the loop read the frames as recorded.
    pub image_shift: u32,
    /// Training augmentation: std of Gaussian noise on the normalised onset state the
    /// planner reads (a state bin is 2 / `model.planner.state_bins` wide); 0 turns it off.
    pub state_noise: f64,
    /// Weight of the auxiliary regression of the simulator state at the segment's onset
    /// from the state that predicts the command's first word, beside the cross-entropy;
    /// 0 turns it off.
    pub environment_weight: f64,
    /// Share of the training rows that ask a scene question instead of the onset's command
    /// ([`crate::questions`]); 0 turns them off.
    pub question_share: f64,
    /// The scene-question file (regions and answers) the question rows are built from; empty
    /// when `question_share` is 0.
    pub scene_questions: PathBuf,
}

/// `[train.selector]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectorPhase {
    /// Optimisation.
    #[serde(flatten)]
    pub optimization: Optimization,
    /// Peak learning rates by parameter group.
    pub lr: SelectorRates,
    /// `λ_stop` of `L = L_rank + λ_stop L_stop`.
    pub lambda_stop: f64,
    /// Planner checkpoint the selector starts from; empty for this run's planner phase.
    pub planner: PathBuf,
    /// Whether the selector phase keeps the planner's vision tower frozen (the paper's
    /// choice, on pretrained SigLIP weights) or trains it at the heads' rate.
    pub vision: SelectorVision,
    /// What the phase trains the scores for.
    pub objective: SelectorObjective,
    /// Train the privileged probe instead of the policy: the same selector with the
    /// recorded simulator state as one more context token. It bounds what the features
    /// could reach; `eval sim` refuses it.
    pub privileged: bool,
    /// The chunk each sample is scored on: the recorded actions, what the executor
    /// proposed at that frame for the sample's command (datasets that record proposals),
    /// or one of the two per sample and epoch.
    pub chunk: ChunkSource,
}

/// Peak learning rates of the selector's parameter groups (supplement: 3e-5, 3e-4, 1e-4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectorRates {
    /// LoRA factors of the context layers.
    pub lora: f64,
    /// Scoring and projection heads: scorer, anchor MLP and history attention,
    /// `MLP_s`, `W_v`.
    pub heads: f64,
    /// Coordinate module: queries, cross-attention and `MLP_coord`.
    pub coordinates: f64,
}

/// Keys the schema gained after runs had been saved without them, each with the value
/// (TOML) that does what the code did before the key existed.
pub const KEYS_ADDED_LATER: &[(&str, &str)] = &[
    ("train.pretrain.environment_weight", "0.0"),
    ("train.selector.privileged", "false"),
    ("train.selector.chunk", "\"recorded\""),
    ("train.micro_batch_parts", "1"),
    ("train.planner.image_shift", "0"),
    ("train.planner.state_noise", "0.0"),
    ("train.planner.environment_weight", "0.0"),
    ("train.planner.question_share", "0.0"),
    ("train.planner.scene_questions", "\"\""),
];

impl RunConfig {
    /// Reads `path`, applies `overrides` (`key=value`, TOML values; bare words are
    /// strings) and checks everything that can be checked without data.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        Self::from_toml_str(&text, path, overrides)
    }

    /// Reads a run directory's saved `config.toml` as [`RunConfig::load`] does, except that
    /// a key added to the schema after the run was written, and so absent from it, takes
    /// the value that keeps what that run did ([`KEYS_ADDED_LATER`]). A configuration a user
    /// writes is still held to every key.
    pub fn load_saved(path: &Path, overrides: &[String]) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        let mut value: toml::Value =
            toml::from_str(&text).map_err(|e| TrainError::config(path, e.message().to_owned()))?;
        for (key, before) in KEYS_ADDED_LATER {
            let (tables, leaf) = key.rsplit_once('.').expect("a dotted key");
            let mut table = value.as_table_mut();
            for name in tables.split('.') {
                table = table.and_then(|t| t.get_mut(name)).and_then(toml::Value::as_table_mut);
            }
            // A table absent altogether is left for the strict check to name.
            if let Some(table) = table
                && !table.contains_key(leaf)
            {
                let parsed: toml::Table = toml::from_str(&format!("value = {before}")).expect("a TOML value");
                table.insert(leaf.to_owned(), parsed["value"].clone());
            }
        }
        Self::from_toml_str(&toml::to_string(&value).expect("a parsed value serialises"), path, overrides)
    }

    /// As [`RunConfig::load`], from text; `path` names the source in errors.
    pub fn from_toml_str(text: &str, path: &Path, overrides: &[String]) -> Result<Self> {
        let error = |message: String| TrainError::config(path, message);
        let mut value: toml::Value = toml::from_str(text).map_err(|e| error(e.message().to_owned()))?;
        let schema = toml::Value::try_from(Self::schema()).expect("the schema serialises");
        for assignment in overrides {
            apply_override(&mut value, &schema, assignment).map_err(error)?;
        }
        let top = value.as_table().ok_or_else(|| error("not a table".into()))?;
        // `[model]` keys are the preset's to check; here only the other tables.
        let rest = toml::Value::Table(
            top.iter().filter(|(k, _)| *k != "model").map(|(k, v)| (k.clone(), v.clone())).collect(),
        );
        let rest_schema = toml::Value::Table(
            schema
                .as_table()
                .expect("table")
                .iter()
                .filter(|(k, _)| *k != "model")
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        );
        if let Some((key, nearest)) = unknown_key(&rest, &rest_schema, "") {
            let hint = nearest
                .map(|n| format!("; did you mean `{}`?", n.trim_start_matches('.')))
                .unwrap_or_default();
            return Err(error(format!("unknown key `{}`{hint}", key.trim_start_matches('.'))));
        }
        if let Some((key, _)) = unknown_key(&rest_schema, &rest, "") {
            return Err(error(format!("missing key `{}`", key.trim_start_matches('.'))));
        }
        let text = toml::to_string(&value).expect("a parsed value serialises");
        let model = ModelPreset::from_toml_str(&text, path)?;
        let data: DataConfig = section(&rest, "data").map_err(error)?;
        let train: TrainConfig = section(&rest, "train").map_err(error)?;
        let config = Self { model, data, train };
        config.validate(path)?;
        Ok(config)
    }

    /// The configuration as TOML, as saved into the run directory.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a run configuration serialises")
    }

    /// The run's devices, parsed.
    pub fn devices(&self) -> Result<Vec<DeviceKind>> {
        self.train
            .devices
            .iter()
            .map(|name| {
                DeviceKind::from_str(name).map_err(|e| TrainError::config("train.devices", e.to_string()))
            })
            .collect()
    }

    /// Directory of one phase in the run.
    pub fn phase_dir(&self, phase: Phase) -> PathBuf {
        self.train.run_dir.join(phase.name())
    }

    /// Optimisation settings of `phase`.
    pub fn optimization(&self, phase: Phase) -> &Optimization {
        match phase {
            Phase::Pretrain => &self.train.pretrain.optimization,
            Phase::Planner => &self.train.planner.optimization,
            Phase::Selector => &self.train.selector.optimization,
        }
    }

    /// A complete configuration naming every key, for key checking.
    fn schema() -> Self {
        let optimization = Optimization {
            steps: 1,
            batch: 1,
            accumulation: 1,
            warmup: 0,
            schedule: ScheduleKind::Constant,
            weight_decay: 0.01,
            clip_norm: 1.0,
        };
        Self {
            model: ModelPreset::paper(),
            data: DataConfig {
                labels: "labels".into(),
                validation: PathBuf::new(),
                demo_fraction: 0.3,
                episode_cache: 256,
            },
            train: TrainConfig {
                phases: vec![Phase::Planner, Phase::Selector],
                run_dir: "runs".into(),
                devices: vec!["flex".into()],
                precision: Precision::F32,
                seed: 7,
                checkpoint_every: 1,
                validate_every: 1,
                validation_samples: 1,
                micro_batch_parts: 0,
                pretrain: PretrainPhase {
                    optimization: optimization.clone(),
                    lr: 1e-3,
                    actions: 1,
                    environment_weight: 0.0,
                },
                planner: PlannerPhase {
                    optimization: optimization.clone(),
                    lr: 1e-4,
                    mode: PlannerMode::Full,
                    init: "scratch".into(),
                    tokenizer: "word-level".into(),
                    image_shift: 0,
                    state_noise: 0.0,
                    environment_weight: 0.0,
                    question_share: 0.0,
                    scene_questions: PathBuf::new(),
                },
                selector: SelectorPhase {
                    optimization,
                    lr: SelectorRates { lora: 3e-5, heads: 3e-4, coordinates: 1e-4 },
                    lambda_stop: 1.0,
                    planner: PathBuf::new(),
                    vision: SelectorVision::Frozen,
                    objective: SelectorObjective::Unified,
                    privileged: false,
                    chunk: ChunkSource::Recorded,
                },
            },
        }
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let invalid =
            |field: &str, message: String| Err(TrainError::config(path, format!("`{field}` {message}")));
        let environment_weight = |field: &str, weight: f64| {
            if !(weight >= 0.0 && weight.is_finite()) {
                return invalid(field, format!("{weight} must be ≥ 0"));
            }
            if weight > 0.0 && self.model.environment_dim == 0 {
                return invalid(
                    field,
                    "is positive but `model.environment_dim` is 0: there is no simulator state to regress"
                        .into(),
                );
            }
            Ok(())
        };
        let train = &self.train;
        if train.phases.is_empty() {
            return invalid(
                "train.phases",
                "names no phase (expected pretrain, planner and/or selector)".into(),
            );
        }
        // Consecutive phases of pretrain → planner → selector: each starts from the one before.
        let order = [Phase::Pretrain, Phase::Planner, Phase::Selector];
        let contiguous = order.windows(train.phases.len()).any(|w| w == train.phases.as_slice());
        if !contiguous {
            return invalid(
                "train.phases",
                "must be consecutive phases of [\"pretrain\", \"planner\", \"selector\"] in that order"
                    .into(),
            );
        }
        if train.precision == Precision::Bf16 {
            return invalid(
                "train.precision",
                "bf16 needs f32 master weights, which burn 0.22 does not keep; use \"f32\"".into(),
            );
        }
        if train.devices.is_empty() {
            return invalid("train.devices", "names no device".into());
        }
        let devices = self.devices().map_err(|e| TrainError::config(path, e.to_string()))?;
        if devices.len() > 1 && devices.iter().any(|d| !matches!(d, DeviceKind::Cuda(_))) {
            return invalid(
                "train.devices",
                "lists several devices: data-parallel training runs on CUDA devices only (cuda:0,cuda:1,…)"
                    .into(),
            );
        }
        if train.checkpoint_every == 0 {
            return invalid("train.checkpoint_every", "must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&self.data.demo_fraction) {
            return invalid("data.demo_fraction", "must be in [0, 1]".into());
        }
        for &phase in &train.phases {
            let o = self.optimization(phase);
            let field = |name: &str| format!("train.{phase}.{name}");
            if o.steps == 0 {
                return invalid(&field("steps"), "must be at least 1".into());
            }
            if o.accumulation == 0 {
                return invalid(&field("accumulation"), "must be at least 1".into());
            }
            let shards = o.accumulation * devices.len();
            if o.batch == 0 || o.batch % shards != 0 {
                return invalid(
                    &field("batch"),
                    format!("{} must be a positive multiple of accumulation × devices = {shards}", o.batch),
                );
            }
            if o.warmup > o.steps {
                return invalid(&field("warmup"), format!("{} exceeds the {} steps", o.warmup, o.steps));
            }
            if !(o.weight_decay >= 0.0) {
                return invalid(&field("weight_decay"), "must be ≥ 0".into());
            }
            if !(o.clip_norm >= 0.0) {
                return invalid(&field("clip_norm"), "must be ≥ 0 (0 disables clipping)".into());
            }
        }
        let positive = |field: &str, value: f64| {
            if value > 0.0 && value.is_finite() {
                Ok(())
            } else {
                invalid(field, format!("{value} must be positive"))
            }
        };
        if train.phases.contains(&Phase::Pretrain) {
            positive("train.pretrain.lr", train.pretrain.lr)?;
            let actions = train.pretrain.actions;
            if actions == 0 || actions > self.model.horizon {
                return invalid(
                    "train.pretrain.actions",
                    format!("{actions} is outside 1..={} (model.horizon)", self.model.horizon),
                );
            }
            environment_weight("train.pretrain.environment_weight", train.pretrain.environment_weight)?;
        }
        if train.phases.contains(&Phase::Planner) {
            positive("train.planner.lr", train.planner.lr)?;
            if train.planner.mode == PlannerMode::Lora && self.model.lora.rank == 0 {
                return invalid("train.planner.mode", "is lora but `model.lora.rank` is 0".into());
            }
            let (shift, side) = (train.planner.image_shift as usize, self.model.vision.image_size);
            if 2 * shift >= side {
                return invalid(
                    "train.planner.image_shift",
                    format!(
                        "{shift} px moves a {side}² frame (model.vision.image_size) by half its side or more"
                    ),
                );
            }
            let noise = train.planner.state_noise;
            if !(noise >= 0.0 && noise.is_finite()) {
                return invalid("train.planner.state_noise", format!("{noise} must be ≥ 0"));
            }
            environment_weight("train.planner.environment_weight", train.planner.environment_weight)?;
            let share = train.planner.question_share;
            if !(0.0..1.0).contains(&share) {
                return invalid("train.planner.question_share", format!("{share} is outside [0, 1)"));
            }
            if share > 0.0 {
                if self.model.environment_dim == 0 {
                    return invalid(
                        "train.planner.question_share",
                        "is positive but `model.environment_dim` is 0: questions are answered from the simulator state"
                            .into(),
                    );
                }
                if train.planner.scene_questions.as_os_str().is_empty() {
                    return invalid(
                        "train.planner.scene_questions",
                        "is empty, but `train.planner.question_share` asks for scene questions".into(),
                    );
                }
                crate::questions::SceneQuestions::load(&train.planner.scene_questions)?;
            }
        }
        if train.phases.contains(&Phase::Selector) {
            let s = &train.selector;
            positive("train.selector.lr.lora", s.lr.lora)?;
            positive("train.selector.lr.heads", s.lr.heads)?;
            positive("train.selector.lr.coordinates", s.lr.coordinates)?;
            if !(s.lambda_stop >= 0.0) {
                return invalid("train.selector.lambda_stop", "must be ≥ 0".into());
            }
            if s.privileged && self.model.environment_dim == 0 {
                return invalid(
                    "train.selector.privileged",
                    "is true but `model.environment_dim` is 0: the probe reads the simulator state".into(),
                );
            }
            if self.model.lora.rank == 0 {
                return invalid("model.lora.rank", "is 0: the selector phase trains LoRA adapters".into());
            }
            if self.model.context_layers < 1
                || self.model.context_layers > self.model.backbone.num_hidden_layers
            {
                return invalid(
                    "model.context_layers",
                    format!(
                        "{} is outside 1..={} backbone layers",
                        self.model.context_layers, self.model.backbone.num_hidden_layers
                    ),
                );
            }
            if !train.phases.contains(&Phase::Planner) {
                if s.planner.as_os_str().is_empty() {
                    return invalid(
                        "train.selector.planner",
                        "is empty, but the run has no planner phase to start the selector from".into(),
                    );
                }
                if !s.planner.exists() {
                    return invalid(
                        "train.selector.planner",
                        format!(
                            "{} does not exist (a planner checkpoint directory or run)",
                            s.planner.display()
                        ),
                    );
                }
            }
        }
        if self.model.backbone.num_hidden_layers < 2 {
            return invalid(
                "model.backbone.num_hidden_layers",
                "must be at least 2: the anchor is the penultimate layer".into(),
            );
        }
        Ok(())
    }
}

/// The top-level table `name` of `value` (present: keys were checked) as `T`.
fn section<T: serde::de::DeserializeOwned>(value: &toml::Value, name: &str) -> Result<T, String> {
    value
        .get(name)
        .cloned()
        .expect("checked against the schema")
        .try_into()
        .map_err(|e: toml::de::Error| format!("[{name}]: {}", e.message()))
}

/// Applies one `key=value` override to `value`; the key must exist in `schema`.
fn apply_override(value: &mut toml::Value, schema: &toml::Value, assignment: &str) -> Result<(), String> {
    let (key, raw) =
        assignment.split_once('=').ok_or_else(|| format!("--set `{assignment}`: expected key=value"))?;
    let key = key.trim();
    let raw = raw.trim();
    let parsed = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
    let parts: Vec<&str> = key.split('.').collect();
    let (mut here, mut known) = (value, schema);
    for (i, part) in parts.iter().enumerate() {
        let prefix = parts[..i].join(".");
        let known_table =
            known.as_table().ok_or_else(|| format!("--set `{key}`: `{prefix}` is not a table"))?;
        let Some(next_known) = known_table.get(*part) else {
            let probe =
                toml::Value::Table(toml::Table::from_iter([(part.to_string(), toml::Value::Boolean(true))]));
            let nearest = unknown_key(&probe, known, &prefix).and_then(|(_, n)| n);
            let hint = nearest
                .map(|n| format!("; did you mean `{}`?", n.trim_start_matches('.')))
                .unwrap_or_default();
            return Err(format!("--set: unknown key `{key}`{hint}"));
        };
        let table = here.as_table_mut().ok_or_else(|| format!("--set `{key}`: `{prefix}` is not a table"))?;
        if i + 1 == parts.len() {
            // Paths stay strings even when they look like numbers; integers may stand
            // for floats; any other mismatch is named here, with the key.
            let parsed = match (next_known, parsed) {
                (toml::Value::String(_), v) if !v.is_str() => toml::Value::String(raw.to_owned()),
                (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(i as f64),
                (known, v) if known.same_type(&v) => v,
                (known, _) => {
                    return Err(format!("--set `{key}`: expected {}, got `{raw}`", known.type_str()));
                }
            };
            table.insert(part.to_string(), parsed);
            return Ok(());
        }
        here = table.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        known = next_known;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mini() -> String {
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml"))
            .unwrap()
    }

    fn load(overrides: &[&str]) -> Result<RunConfig> {
        let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        RunConfig::from_toml_str(&mini(), Path::new("mini.toml"), &overrides)
    }

    #[test]
    fn the_mini_config_loads_and_round_trips() {
        let config = load(&[]).unwrap();
        let again = RunConfig::from_toml_str(&config.to_toml(), Path::new("config.toml"), &[]).unwrap();
        assert_eq!(config, again);
    }

    #[test]
    fn overrides_reach_nested_keys() {
        let config =
            load(&["train.selector.steps=170", "train.selector.lr.heads=0.001", "train.run_dir=runs/x"])
                .unwrap();
        assert_eq!(config.train.selector.optimization.steps, 170);
        assert_eq!(config.train.selector.lr.heads, 0.001);
        assert_eq!(config.train.run_dir, PathBuf::from("runs/x"));
    }

    #[test]
    fn an_override_of_the_wrong_type_names_its_key() {
        let message = load(&["train.selector.steps=abc"]).unwrap_err().to_string();
        assert!(message.contains("train.selector.steps") && message.contains("integer"), "{message}");
        assert_eq!(load(&["train.selector.lambda_stop=2"]).unwrap().train.selector.lambda_stop, 2.0);
    }

    #[test]
    fn unknown_keys_name_the_nearest_one() {
        let message = load(&["train.selector.step=7"]).unwrap_err().to_string();
        assert!(
            message.contains("`train.selector.step`") && message.contains("train.selector.steps"),
            "{message}"
        );
        let text = mini().replace("[train.selector]", "[train.selector]\nlamda_stop = 2.0");
        let message = RunConfig::from_toml_str(&text, Path::new("mini.toml"), &[]).unwrap_err().to_string();
        assert!(message.contains("train.selector.lambda_stop"), "{message}");
    }

    #[test]
    fn a_saved_run_without_a_key_added_later_loads_as_it_ran_and_a_users_file_does_not() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("config.toml");
        let mut older = mini();
        for line in
            ["image_shift = 0\n", "state_noise = 0.0\n", "micro_batch_parts = 0\n", "chunk = \"recorded\"\n"]
        {
            assert!(older.contains(line), "{line}");
            older = older.replacen(line, "", 1);
        }
        std::fs::write(&path, &older).unwrap();
        let saved = RunConfig::load_saved(&path, &[]).unwrap();
        assert_eq!((saved.train.planner.image_shift, saved.train.planner.state_noise), (0, 0.0));
        assert_eq!((saved.train.micro_batch_parts, saved.train.selector.chunk), (1, ChunkSource::Recorded));
        let message = RunConfig::load(&path, &[]).unwrap_err().to_string();
        assert!(message.contains("missing key"), "{message}");
        // Overrides apply on top, and a key the list does not name is still required.
        let resumed = RunConfig::load_saved(&path, &["train.planner.image_shift=2".into()]).unwrap();
        assert_eq!(resumed.train.planner.image_shift, 2);
        std::fs::write(&path, older.replacen("lambda_stop = ", "# lambda_stop = ", 1)).unwrap();
        let message = RunConfig::load_saved(&path, &[]).unwrap_err().to_string();
        assert!(message.contains("missing key `train.selector.lambda_stop`"), "{message}");
    }

    #[test]
    fn bad_values_are_caught_before_compute() {
        for (set, field) in [
            ("train.selector.batch=0", "train.selector.batch"),
            ("train.phases=[\"selector\", \"planner\"]", "train.phases"),
            ("train.phases=[\"planner\", \"selector\", \"planner\"]", "train.phases"),
            ("train.precision=bf16", "train.precision"),
            ("train.devices=[\"flex\", \"flex\"]", "train.devices"),
            ("train.planner.warmup=100000", "train.planner.warmup"),
            ("train.phases=[\"pretrain\", \"selector\"]", "train.phases"),
            ("train.pretrain.actions=0", "train.pretrain.actions"),
            ("train.pretrain.actions=51", "train.pretrain.actions"),
            ("train.pretrain.environment_weight=-1", "train.pretrain.environment_weight"),
            ("train.planner.image_shift=32", "train.planner.image_shift"),
            ("train.planner.state_noise=-0.1", "train.planner.state_noise"),
            ("train.planner.environment_weight=-1", "train.planner.environment_weight"),
            ("train.planner.question_share=1", "train.planner.question_share"),
            ("train.planner.question_share=0.25", "train.planner.scene_questions"),
        ] {
            let message = load(&[set]).unwrap_err().to_string();
            assert!(message.contains(field), "{set}: {message}");
        }
        // The scene-question file is read up front: a missing one is named before any compute.
        let missing =
            ["train.planner.question_share=0.25", "train.planner.scene_questions=configs/none.toml"];
        let message = load(&missing).unwrap_err().to_string();
        assert!(message.contains("configs/none.toml"), "{message}");
        let shipped = format!(
            "train.planner.scene_questions={}/../../configs/scene.robocerebra-mini.toml",
            env!("CARGO_MANIFEST_DIR")
        );
        assert!(load(&["train.planner.question_share=0.25", &shipped]).is_ok());
        let message = load(&["train.planner.question_share=0.25", &shipped, "model.environment_dim=0"])
            .unwrap_err()
            .to_string();
        assert!(message.contains("train.planner.question_share"), "{message}");
        // Simulator state is needed only where something reads it.
        for set in [
            "train.pretrain.environment_weight=1",
            "train.planner.environment_weight=1",
            "train.selector.privileged=true",
        ] {
            let message = load(&[set, "model.environment_dim=0"]).unwrap_err().to_string();
            assert!(message.contains(set.split('=').next().unwrap()), "{set}: {message}");
            assert!(load(&[set]).is_ok(), "{set} with the suite's 20-wide state");
        }
        assert!(load(&["model.environment_dim=0"]).is_ok(), "the policy needs no simulator state");
        assert!(load(&["train.planner.image_shift=31"]).is_ok(), "under half the mini preset's 64² frames");
    }

    #[test]
    fn consecutive_phases_are_accepted() {
        for phases in ["[\"pretrain\"]", "[\"pretrain\", \"planner\"]", "[\"planner\"]"] {
            let config = load(&[&format!("train.phases={phases}")]).unwrap();
            assert!(!config.train.phases.is_empty(), "{phases}");
        }
    }

    #[test]
    fn a_selector_only_run_needs_a_planner_checkpoint() {
        let message = load(&["train.phases=[\"selector\"]"]).unwrap_err().to_string();
        assert!(message.contains("train.selector.planner"), "{message}");
        let message = load(&["train.phases=[\"selector\"]", "train.selector.planner=/nonexistent/planner"])
            .unwrap_err()
            .to_string();
        assert!(message.contains("does not exist"), "{message}");
    }
}
