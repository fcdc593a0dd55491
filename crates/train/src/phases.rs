//! The planner's next-token cross-entropy on subtask commands, and the selector's
//! stop-aware ranking loss on top of the frozen planner (the pretraining phase before
//! them is [`crate::pretrain`]).

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::lr_scheduler::module_lr_scheduler::ModuleLearningRate;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use sparkvla_data::SampleId;
use sparkvla_data::loader::{Augmentation, ChunkSource, DecisionSample};
use sparkvla_model::context::Commands;
use sparkvla_model::planner::{Planner, PlannerWithEnvironmentHead, PlannerWithEnvironmentHeadConfig};
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::weights::{
    load_module, load_planner, load_selector_weights, save_module, save_selector_weights,
};
use sparkvla_model::{ModelPreset, Selector, SelectorInput};

use crate::batch::{decision_tensors, onset_environment, onset_prompt, pixels};
use crate::checkpoint::{self, TrainerState};
use crate::config::{Phase, PlannerMode, RunConfig, SelectorObjective, SelectorVision};
use crate::corpus::{Corpus, unjittered};
use crate::diagnostics::{Diagnostics, DiagnosticsAccumulator, stop_margin};
use crate::error::{Result, TrainError};
use crate::export::{BundleSource, POLICY_DIR};
use crate::generation::{generate_commands, segment_onsets};
use crate::loss::{SelectorTargets, selector_loss, stop_head_loss};
use crate::offline::{OfflineAccumulator, OfflineMetrics};
use crate::optim::{selector_rates, stable_param_ids, stable_param_ids_under};
use crate::pretrain::ExplainedVariance;
use crate::questions::{QuestionRows, SceneQuestions};
use crate::trainer::{PhaseContext, PhaseModel, StepLoss, TOKENIZER, for_each_batch};

type Metrics = serde_json::Map<String, serde_json::Value>;

/// The file beside a planner checkpoint's weights that holds the planner phase's
/// simulator-state head, when `train.planner.environment_weight` is on. The weights file
/// itself stays the planner alone, as every reader of a planner checkpoint expects.
pub const PLANNER_ENVIRONMENT_HEAD: &str = "environment_head.safetensors";

/// The planner phase.
#[derive(Debug)]
pub struct PlannerPhaseModel<'a> {
    config: &'a RunConfig,
    module: PlannerWithEnvironmentHeadConfig,
    tokenizer: &'a CommandTokenizer,
    validation: Option<(&'a Corpus, Vec<SampleId>)>,
    batch: usize,
    /// Scene-question rows of the training and the held-out corpus, when
    /// `train.planner.question_share` is on.
    questions: Option<(QuestionRows, Option<QuestionRows>)>,
}

impl<'a> PlannerPhaseModel<'a> {
    /// Checks the phase's inputs.
    pub fn prepare(context: &PhaseContext<'a>) -> Result<Self> {
        let config = context.config;
        let planner = &config.train.planner;
        let questions = if planner.question_share > 0.0 {
            let file = SceneQuestions::load(&planner.scene_questions)?;
            let rows = |corpus: &Corpus| {
                QuestionRows::new(
                    &file,
                    &planner.scene_questions,
                    corpus,
                    planner.question_share,
                    config.train.seed,
                )
            };
            Some((rows(context.corpus)?, context.validation.map(rows).transpose()?))
        } else {
            None
        };
        Ok(Self {
            config,
            module: planner_module_config(config),
            tokenizer: context.tokenizer,
            validation: context.validation.map(|v| (v, v.spread(config.train.validation_samples))),
            batch: context.optimization().batch / context.optimization().accumulation,
            questions,
        })
    }

    /// The training rows of `samples`: the share `train.planner.question_share` of them
    /// asks where an object is in the sample's own frame instead of the onset's command.
    fn training_rows<'s>(&self, samples: &'s [DecisionSample]) -> Cow<'s, [DecisionSample]> {
        let Some((rows, _)) = &self.questions else { return Cow::Borrowed(samples) };
        Cow::Owned(
            samples
                .iter()
                .map(|s| rows.ask(s, false).map_or_else(|| s.clone(), |qa| as_question(s, qa)))
                .collect(),
        )
    }

    fn structure(&self, device: &Device) -> Planner {
        let planner = self.module.planner.init(device);
        match self.config.train.planner.mode {
            PlannerMode::Full => planner,
            PlannerMode::Lora => planner.with_lora(&self.config.model.lora),
        }
    }

    /// Teacher-forced cross-entropy, token accuracy and per-row exact match, and the
    /// simulator-state head's prediction and target at the onsets (`[b, d_e]` each) when
    /// the model has the head.
    fn forward(
        &self,
        model: &PlannerWithEnvironmentHead,
        samples: &[DecisionSample],
        device: &Device,
    ) -> Result<PlannerForward> {
        let onsets: Vec<_> = samples.iter().map(|s| s.onset.images.as_slice()).collect();
        let pixels = pixels(&onsets, self.config.model.cameras, self.config.model.vision.image_size, device)?;
        let bins = self.config.model.planner.state_bins;
        let prompts =
            samples.iter().map(|s| onset_prompt(s, self.tokenizer, bins)).collect::<Result<Vec<_>>>()?;
        let commands =
            samples.iter().map(|s| self.tokenizer.command(&s.command)).collect::<Result<Vec<_>, _>>()?;
        let (logits, environment) = model.forward(pixels, &prompts, &commands, self.tokenizer.pad); // [b, L, V]
        let environment = match environment {
            Some(predicted) => {
                Some((predicted, onset_environment(samples, self.config.model.environment_dim, device)?))
            }
            None => None,
        };
        let [b, l, _] = logits.dims();
        let mut targets = Vec::with_capacity(b * l);
        let mut mask = Vec::with_capacity(b * l);
        for command in &commands {
            for j in 0..l {
                targets.push(i64::from(command.get(j).copied().unwrap_or(self.tokenizer.pad)));
                mask.push(if j < command.len() { 1.0f32 } else { 0.0 });
            }
        }
        let targets = Tensor::<2, Int>::from_data(TensorData::new(targets, [b, l]), device);
        let mask = Tensor::<2>::from_data(TensorData::new(mask, [b, l]), device);
        let log_p =
            log_softmax(logits.clone(), 2).gather(2, targets.clone().unsqueeze_dim(2)).reshape([b, l]);
        let count = mask.clone().sum();
        let loss = -(log_p * mask.clone()).sum() / count.clone();
        let hits = logits.argmax(2).reshape([b, l]).equal(targets).float() * mask.clone();
        let accuracy = hits.clone().sum() / count;
        let per_row: Vec<f32> =
            (hits - mask).sum_dim(1).into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
        Ok(PlannerForward {
            cross_entropy: loss,
            token_accuracy: accuracy,
            exact: per_row.iter().map(|&missed| missed == 0.0).collect(),
            environment,
        })
    }
}

/// `sample` turned into a scene-question row: its own frame, state and simulator state as
/// the "onset" the planner reads, the question as the instruction, no history, the answer
/// as the target.
fn as_question(sample: &DecisionSample, (question, answer): (String, String)) -> DecisionSample {
    let mut row = sample.clone();
    row.onset.frame = sample.sample.t;
    row.onset.images = sample.images.clone();
    row.onset.state = sample.state.clone();
    row.onset.environment = sample.environment.clone();
    row.instruction = question;
    row.history.clear();
    row.command = answer;
    row
}

/// What the planner phase computes on one batch.
struct PlannerForward {
    /// Mean next-token cross-entropy over command tokens: `[1]`.
    cross_entropy: Tensor<1>,
    /// Share of command tokens predicted right: `[1]`.
    token_accuracy: Tensor<1>,
    /// Whether each row's command was predicted right throughout.
    exact: Vec<bool>,
    /// The onset-state head's prediction and target, `[b, d_e]` each, when it is on.
    environment: Option<(Tensor<2>, Tensor<2>)>,
}

/// Parameter ids for the planner phase's model: the planner's are those of the planner
/// alone, as before the phase held it in [`PlannerWithEnvironmentHead`], so a planner phase
/// saved then resumes with its optimizer state; the head's follow its path in the wrapper.
fn planner_param_ids(model: PlannerWithEnvironmentHead) -> PlannerWithEnvironmentHead {
    PlannerWithEnvironmentHead {
        planner: stable_param_ids(model.planner),
        environment_head: model
            .environment_head
            .map(|head| stable_param_ids_under(head, &["environment_head"])),
    }
}

/// The module the planner phase trains, from the run's preset.
pub fn planner_module_config(config: &RunConfig) -> PlannerWithEnvironmentHeadConfig {
    let environment_dim =
        if config.train.planner.environment_weight > 0.0 { config.model.environment_dim } else { 0 };
    PlannerWithEnvironmentHeadConfig::new(config.model.planner_config()).with_environment_dim(environment_dim)
}

impl PhaseModel for PlannerPhaseModel<'_> {
    type Model = PlannerWithEnvironmentHead;

    fn initial(&self, device: &Device) -> Result<PlannerWithEnvironmentHead> {
        let init = &self.config.train.planner.init;
        let planner = if self.config.train.phases.contains(&Phase::Pretrain) {
            // `init` already started the pretraining phase.
            crate::pretrain::pretrained_planner(self.config, device)?
        } else {
            let mut planner = self.module.planner.init(device);
            if init != "scratch" {
                load_planner(&mut planner, Path::new(init))?;
            }
            planner
        };
        let planner = match self.config.train.planner.mode {
            PlannerMode::Full => planner,
            PlannerMode::Lora => planner.with_lora(&self.config.model.lora),
        };
        Ok(planner_param_ids(self.module.init_with(planner, device)))
    }

    fn load(&self, device: &Device, weights: &Path) -> Result<PlannerWithEnvironmentHead> {
        let mut model = self.module.init_with(self.structure(device), device);
        load_module(&mut model.planner, weights)?;
        if let Some(head) = &mut model.environment_head {
            let path = weights.with_file_name(PLANNER_ENVIRONMENT_HEAD);
            if !path.is_file() {
                return Err(TrainError::checkpoint(
                    weights.parent().unwrap_or(weights),
                    format!(
                        "holds no {PLANNER_ENVIRONMENT_HEAD}: it was trained with \
                         `train.planner.environment_weight` = 0, which resuming it must keep"
                    ),
                ));
            }
            load_module(head, &path)?;
        }
        Ok(planner_param_ids(model))
    }

    fn save(&self, model: &PlannerWithEnvironmentHead, weights: &Path) -> Result<()> {
        save_module(&model.planner, weights)?;
        if let Some(head) = &model.environment_head {
            save_module(head, &weights.with_file_name(PLANNER_ENVIRONMENT_HEAD))?;
        }
        Ok(())
    }

    fn rates(&self, factor: f64) -> (ModuleLearningRate, f64) {
        let lr = self.config.train.planner.lr * factor;
        (lr.into(), lr)
    }

    fn loss(
        &self,
        model: &PlannerWithEnvironmentHead,
        samples: &[DecisionSample],
        device: &Device,
    ) -> Result<StepLoss> {
        let forward = self.forward(model, &self.training_rows(samples), device)?;
        let mut parts = vec![("token_accuracy", forward.token_accuracy)];
        let total = match forward.environment {
            Some((predicted, target)) => {
                let environment = (predicted - target).powi_scalar(2).mean();
                parts.push(("environment", environment.clone()));
                forward.cross_entropy + environment * self.config.train.planner.environment_weight
            }
            None => forward.cross_entropy,
        };
        Ok(StepLoss { total, parts })
    }

    fn validate(&self, model: &PlannerWithEnvironmentHead, device: &Device) -> Result<Option<Metrics>> {
        let Some((corpus, ids)) = &self.validation else { return Ok(None) };
        let device = device.clone().inner();
        let loader = corpus.loader(self.config.data.episode_cache, ChunkSource::Recorded)?;
        let (mut loss, mut accuracy, mut exact, mut rows) = (0.0, 0.0, 0usize, 0usize);
        let mut environment = ExplainedVariance::default();
        let held_out_questions = self.questions.as_ref().and_then(|(_, v)| v.as_ref());
        let (mut answered, mut asked) = (0usize, 0usize);
        for_each_batch(&loader, ids, self.batch, |samples| {
            if let Some(rows) = held_out_questions {
                let questions: Vec<_> =
                    samples.iter().filter_map(|s| rows.ask(s, true).map(|qa| as_question(s, qa))).collect();
                if !questions.is_empty() {
                    let forward = self.forward(model, &questions, &device)?;
                    answered += forward.exact.iter().filter(|&&m| m).count();
                    asked += questions.len();
                }
            }
            let n = samples.len();
            let forward = self.forward(model, &samples, &device)?;
            loss += f64::from(forward.cross_entropy.into_scalar::<f32>()) * n as f64;
            accuracy += f64::from(forward.token_accuracy.into_scalar::<f32>()) * n as f64;
            exact += forward.exact.iter().filter(|&&m| m).count();
            rows += n;
            if let Some((predicted, truth)) = forward.environment {
                environment.add_tensors(predicted, truth);
            }
            Ok(())
        })?;
        let rows = rows.max(1) as f64;
        let mut metrics = Metrics::new();
        metrics.insert("loss".into(), (loss / rows).into());
        metrics.insert("token_accuracy".into(), (accuracy / rows).into());
        metrics.insert("command_exact_match".into(), (exact as f64 / rows).into());
        metrics.insert("samples".into(), (rows as u64).into());
        if let Some(r2) = environment.finish() {
            metrics.insert("onset_environment_explained".into(), r2.into());
        }
        if asked > 0 {
            // Teacher-forced, one question per held-out sample about an object its frame shows.
            metrics.insert("scene_question_exact".into(), (answered as f64 / asked as f64).into());
        }
        // What the loop executes: greedy commands, once per held-out segment.
        let generated = generate_commands(
            &model.planner,
            corpus,
            self.tokenizer,
            &self.config.model,
            self.config.data.episode_cache,
            &device,
            |_| {},
        )?;
        metrics.insert("command_generated_exact".into(), generated.exact_match.into());
        Ok(Some(metrics))
    }

    fn annotate(&self, _state: &mut TrainerState) {}

    fn augmentation(&self) -> Augmentation {
        let planner = &self.config.train.planner;
        Augmentation { image_shift: planner.image_shift, state_noise: planner.state_noise as f32 }
    }

    fn describe(&self, model: &PlannerWithEnvironmentHead) -> String {
        describe(model, self.config)
    }
}

/// Raw anchor sources `α̂` of every segment of a corpus: the frozen planner's
/// penultimate state at the end of the annotated command, from the segment's onset.
#[derive(Debug, Clone, Default)]
pub struct AnchorSources {
    labels: PathBuf,
    width: usize,
    by_segment: HashMap<(u32, i64, i64), Vec<f32>>,
}

impl AnchorSources {
    /// Runs the planner once per segment of `corpus` on `device` (plain), in batches.
    pub fn compute(
        planner: &Planner,
        corpus: &Corpus,
        tokenizer: &CommandTokenizer,
        preset: &ModelPreset,
        batch: usize,
        episode_cache: usize,
        device: &Device,
    ) -> Result<Self> {
        let ids = segment_onsets(corpus);
        let loader = corpus.loader(episode_cache, ChunkSource::Recorded)?;
        let width = preset.backbone.hidden_size;
        let mut by_segment = HashMap::new();
        for_each_batch(&loader, &ids, batch, |samples| {
            let onsets: Vec<_> = samples.iter().map(|s| s.onset.images.as_slice()).collect();
            let pixels = pixels(&onsets, preset.cameras, preset.vision.image_size, device)?;
            let prompts = samples
                .iter()
                .map(|s| onset_prompt(s, tokenizer, preset.planner.state_bins))
                .collect::<Result<Vec<_>>>()?;
            let commands =
                samples.iter().map(|s| tokenizer.command(&s.command)).collect::<Result<Vec<_>, _>>()?;
            let sources = planner.anchor_sources(pixels, &prompts, &commands, tokenizer.pad);
            let values: Vec<f32> = sources.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
            for (sample, row) in samples.iter().zip(values.chunks(width)) {
                let s = &sample.sample;
                by_segment.insert(
                    (s.dataset_index.get(), s.episode_index.get(), s.segment_index.get()),
                    row.to_vec(),
                );
            }
            Ok(())
        })?;
        Ok(Self { labels: corpus.dir.clone(), width, by_segment })
    }

    /// The anchor pools of a batch: each sample's subtasks so far, in order.
    ///
    /// # Shapes
    /// - output: `[b, k_max, d]` right-padded, and each row's length
    pub fn pools(&self, samples: &[DecisionSample], device: &Device) -> Result<(Tensor<3>, Vec<usize>)> {
        let lengths: Vec<usize> = samples.iter().map(|s| s.sample.segment_index.get() as usize + 1).collect();
        let longest = lengths.iter().copied().max().unwrap_or(1);
        let mut values = Vec::with_capacity(samples.len() * longest * self.width);
        for (sample, &k) in samples.iter().zip(&lengths) {
            let s = &sample.sample;
            for j in 0..longest {
                if j < k {
                    let key = (s.dataset_index.get(), s.episode_index.get(), j as i64);
                    let source = self.by_segment.get(&key).ok_or_else(|| TrainError::Labels {
                        path: self.labels.clone(),
                        message: format!(
                            "dataset {} episode {} segment {j} has no decision samples, so the anchor history of {} is unknown",
                            key.0, key.1, s.sample_id
                        ),
                    })?;
                    values.extend_from_slice(source);
                } else {
                    values.extend(std::iter::repeat_n(0.0, self.width));
                }
            }
        }
        Ok((
            Tensor::from_data(TensorData::new(values, [samples.len(), longest, self.width]), device),
            lengths,
        ))
    }
}

/// Where a selector's frozen planner comes from.
#[derive(Debug, Clone)]
pub struct PlannerSource {
    /// The planner checkpoint directory.
    pub checkpoint: PathBuf,
    /// How that planner was trained (LoRA planners are merged on load).
    pub mode: PlannerMode,
    /// The planner run's tokenizer.
    pub tokenizer: CommandTokenizer,
}

impl PlannerSource {
    /// Resolves a planner checkpoint, phase or run directory.
    pub fn resolve(path: &Path) -> Result<Self> {
        let (checkpoint, _) = checkpoint::resolve_state(path, Phase::Planner)?;
        // Absolute, so a selector checkpoint names its planner from any directory.
        let checkpoint = std::fs::canonicalize(&checkpoint).map_err(|e| TrainError::io(&checkpoint, e))?;
        let run = checkpoint::run_dir_of(&checkpoint)?;
        let run_config = RunConfig::load_saved(&run.join(crate::trainer::CONFIG), &[])?;
        let tokenizer = CommandTokenizer::from_file(&run.join(TOKENIZER))?;
        Ok(Self { checkpoint, mode: run_config.train.planner.mode, tokenizer })
    }

    /// The trained planner on `device`, adapters merged.
    pub fn load(&self, preset: &ModelPreset, device: &Device) -> Result<Planner> {
        let mut planner = preset.planner_config().init(device);
        if self.mode == PlannerMode::Lora {
            planner = planner.with_lora(&preset.lora);
        }
        load_module(&mut planner, &self.checkpoint.join(checkpoint::WEIGHTS))?;
        Ok(planner.materialize())
    }
}

/// The selector phase.
#[derive(Debug)]
pub struct SelectorPhaseModel<'a> {
    config: &'a RunConfig,
    planner: PlannerSource,
    bundle: Option<BundleSource>,
    anchors: AnchorSources,
    validation: Option<(&'a Corpus, Vec<SampleId>, AnchorSources)>,
    batch: usize,
}

impl<'a> SelectorPhaseModel<'a> {
    /// Finds the planner, checks it fits, and computes the anchor sources of the
    /// training and validation segments with it.
    pub fn prepare(context: &PhaseContext<'a>) -> Result<Self> {
        let config = context.config;
        let path = if config.train.selector.planner.as_os_str().is_empty() {
            config.phase_dir(Phase::Planner)
        } else {
            config.train.selector.planner.clone()
        };
        let planner_source = PlannerSource::resolve(&path)?;
        // A resumed selector keeps the planner it was built on: its frozen backbone and
        // anchors must not change under it (e.g. after the planner phase was extended).
        if let Some(last) = checkpoint::last(&context.dir)?
            && let Some(built_on) = checkpoint::read_state(&last)?.planner(&last)?
            && std::fs::canonicalize(&built_on).unwrap_or_else(|_| built_on.clone())
                != planner_source.checkpoint
        {
            return Err(TrainError::checkpoint(
                &last,
                format!(
                    "was trained on the planner {}, but the planner now resolves to {}; start the selector in a new run",
                    built_on.display(),
                    planner_source.checkpoint.display()
                ),
            ));
        }
        let device = context.devices[0].clone().inner();
        let planner = planner_source.load(&config.model, &device)?;
        let batch = context.optimization().batch / context.optimization().accumulation;
        let episode_cache = config.data.episode_cache;
        let tokenizer = &planner_source.tokenizer;
        let anchors = AnchorSources::compute(
            &planner,
            context.corpus,
            tokenizer,
            &config.model,
            batch,
            episode_cache,
            &device,
        )?;
        let validation = match context.validation {
            Some(corpus) => Some((
                corpus,
                corpus.spread(config.train.validation_samples),
                AnchorSources::compute(
                    &planner,
                    corpus,
                    tokenizer,
                    &config.model,
                    batch,
                    episode_cache,
                    &device,
                )?,
            )),
            None => None,
        };
        let bundle = BundleSource::new(config, context.corpus, planner_source.clone())?;
        Ok(Self { config, planner: planner_source, bundle, anchors, validation, batch })
    }

    fn structure(&self, device: &Device) -> Result<Selector> {
        let planner = self.planner.load(&self.config.model, device)?;
        Ok(selector_structure(self.config, &planner, device))
    }

    /// Whether the phase trains the vision tower, which its checkpoints then hold.
    fn trains_vision(&self) -> bool {
        self.config.train.selector.vision == SelectorVision::Trained
    }
}

/// The selector a run trains on `planner`: its heads fresh, LoRA on the context layers, the
/// rest of the shared planner frozen, the vision tower as `train.selector.vision` says, and
/// the simulator-state token when it is the privileged probe. Evaluation builds the same
/// structure, so a checkpoint's trainable tensors fit it.
pub fn selector_structure(config: &RunConfig, planner: &Planner, device: &Device) -> Selector {
    let environment_dim = if config.train.selector.privileged { config.model.environment_dim } else { 0 };
    let selector_config = config.model.selector_config().with_environment_dim(environment_dim);
    let mut selector =
        Selector::from_planner(&selector_config, planner, device).with_lora(&selector_config.lora);
    if config.train.selector.vision == SelectorVision::Trained {
        selector.vision = selector.vision.set_require_grad(true);
    }
    selector
}

/// Scores of a batch of decisions, `[b, H + 1]`, their validity, and the pruning
/// coordinates `[b, c, K, 2]`.
pub fn selector_scores(
    selector: &Selector,
    samples: &[DecisionSample],
    anchors: &AnchorSources,
    tokenizer: &CommandTokenizer,
    preset: &ModelPreset,
    device: &Device,
) -> Result<(Tensor<2>, Tensor<2, Bool>, Tensor<4>)> {
    let images: Vec<_> = samples.iter().map(|s| s.images.as_slice()).collect();
    let images = pixels(&images, preset.cameras, preset.vision.image_size, device)?;
    let tensors =
        decision_tensors(samples, tokenizer, (preset.horizon, preset.state_dim, preset.action_dim), device)?;
    let (pool, lengths) = anchors.pools(samples, device)?;
    let anchor = selector.anchor(pool, &lengths);
    let environment = match selector.environment {
        Some(_) => Some(crate::batch::environment(samples, preset.environment_dim, device)?),
        None => None,
    };
    let output = selector.forward(SelectorInput {
        images,
        state: tensors.state,
        commands: Commands::from_ids(&tensors.commands, tokenizer.pad, device),
        anchor,
        actions: tensors.actions,
        valid: tensors.valid.clone(),
        environment,
    });
    Ok((output.scores, tensors.valid, output.coordinates))
}

/// How a selector's samples are scored and its loss computed: from a run's configuration
/// in training, from a policy bundle's manifest in an offline evaluation.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct SelectorScoring {
    /// What the scores are trained for.
    pub objective: SelectorObjective,
    /// The stop term's weight in the unified loss.
    pub lambda_stop: f64,
    /// The chunk each sample is scored on.
    pub chunk: ChunkSource,
    /// Episodes kept decoded by the loader.
    pub episode_cache: usize,
}

impl SelectorScoring {
    /// The scoring the selector phase of `config` trains with.
    pub fn of_run(config: &RunConfig) -> Self {
        let selector = &config.train.selector;
        Self {
            objective: selector.objective,
            lambda_stop: selector.lambda_stop,
            chunk: selector.chunk,
            episode_cache: config.data.episode_cache,
        }
    }
}

/// Offline metrics and the mean loss of a selector over `ids` of `corpus`, with the
/// [`Diagnostics`] when `diagnose` (a second scoring pass for the command swap).
#[allow(clippy::too_many_arguments)]
pub fn evaluate_selector(
    selector: &Selector,
    corpus: &Corpus,
    ids: &[SampleId],
    anchors: &AnchorSources,
    tokenizer: &CommandTokenizer,
    (preset, scoring): (&ModelPreset, &SelectorScoring),
    batch: usize,
    device: &Device,
    diagnose: bool,
    mut progress: impl FnMut(usize),
) -> Result<(OfflineMetrics, f64, Option<Diagnostics>)> {
    let loader = corpus.loader(scoring.episode_cache, scoring.chunk)?;
    let mut accumulator = OfflineAccumulator::new(preset.horizon);
    let mut diagnostics = DiagnosticsAccumulator::new();
    let (mut loss, mut rows) = (0.0, 0usize);
    for_each_batch(&loader, ids, batch, |mut samples| {
        for sample in &mut samples {
            sample.labels = unjittered(sample, corpus);
        }
        let (scores, _, coordinates) =
            selector_scores(selector, &samples, anchors, tokenizer, preset, device)?;
        if diagnose {
            let values: Vec<f32> = coordinates.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
            diagnostics.add_coordinates(&values, values.len() / samples.len());
        }
        let targets = SelectorTargets::from_priorities(samples.iter().map(|s| &s.labels), device);
        let objective = scoring.objective;
        let l = match objective {
            SelectorObjective::Unified => selector_loss(scores.clone(), &targets, scoring.lambda_stop),
            SelectorObjective::StopHead => stop_head_loss(scores.clone(), &targets),
        }
        .total;
        loss += f64::from(l.into_scalar::<f32>()) * samples.len() as f64;
        rows += samples.len();
        let width = preset.horizon + 1;
        let mut values: Vec<f32> = scores.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
        if objective == SelectorObjective::StopHead {
            // A stop head decides STOP when its logit is positive: flat zero prefix scores
            // make the argmax do exactly that (STOP wins ties), so the stop metrics hold;
            // the ranking metrics say nothing for this objective.
            for row in values.chunks_mut(width) {
                row[1..].fill(0.0);
            }
        }
        for (sample, row) in samples.iter().zip(values.chunks(width)) {
            accumulator.add(row, &sample.labels);
        }
        if diagnose {
            command_swap(
                selector,
                &samples,
                &values,
                corpus,
                anchors,
                tokenizer,
                preset,
                device,
                &mut diagnostics,
            )?;
        }
        progress(samples.len());
        Ok(())
    })?;
    let diagnostics = diagnose.then(|| diagnostics.finish());
    Ok((accumulator.finish(), loss / rows.max(1) as f64, diagnostics))
}

/// Scores the samples whose record has a next command again with that command in place of
/// their own, and adds the change of each stop margin to `diagnostics`.
#[allow(clippy::too_many_arguments)]
fn command_swap(
    selector: &Selector,
    samples: &[DecisionSample],
    scores: &[f32],
    corpus: &Corpus,
    anchors: &AnchorSources,
    tokenizer: &CommandTokenizer,
    preset: &ModelPreset,
    device: &Device,
    diagnostics: &mut DiagnosticsAccumulator,
) -> Result<()> {
    let width = preset.horizon + 1;
    let mut swapped = Vec::new();
    let mut margins = Vec::new();
    for (sample, row) in samples.iter().zip(scores.chunks(width)) {
        let s = &sample.sample;
        let dataset = &corpus.datasets[s.dataset_index.get() as usize];
        let next = dataset.segments(s.episode_index).get(s.segment_index.get() as usize + 1);
        let margin = stop_margin(row, &sample.labels.valid);
        if let Some(next) = next
            && margin.is_finite()
            && next.command != sample.command
        {
            swapped.push(DecisionSample { command: next.command.clone(), ..sample.clone() });
            margins.push(margin);
        }
    }
    if swapped.is_empty() {
        return Ok(());
    }
    let (scores, _, _) = selector_scores(selector, &swapped, anchors, tokenizer, preset, device)?;
    let values: Vec<f32> = scores.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
    for ((sample, row), margin) in swapped.iter().zip(values.chunks(width)).zip(margins) {
        diagnostics.add_swap(margin, stop_margin(row, &sample.labels.valid));
    }
    Ok(())
}

impl PhaseModel for SelectorPhaseModel<'_> {
    type Model = Selector;

    fn initial(&self, device: &Device) -> Result<Selector> {
        Ok(stable_param_ids(self.structure(device)?))
    }

    fn load(&self, device: &Device, weights: &Path) -> Result<Selector> {
        let mut selector = self.structure(device)?;
        load_selector_weights(&mut selector, weights, self.trains_vision())?;
        Ok(stable_param_ids(selector))
    }

    fn save(&self, model: &Selector, weights: &Path) -> Result<()> {
        Ok(save_selector_weights(model, weights, self.trains_vision())?)
    }

    fn export(&self, model: &Selector, checkpoint: &Path, state: &TrainerState) -> Result<()> {
        let Some(bundle) = &self.bundle else { return Ok(()) };
        // `checkpoint` is the staging folder; the bundle names the checkpoint it becomes.
        let named = checkpoint.with_file_name(checkpoint::step_name(state.step));
        bundle.write(model, &named, state.step, false, &checkpoint.join(POLICY_DIR))
    }

    fn rates(&self, factor: f64) -> (ModuleLearningRate, f64) {
        let rates = &self.config.train.selector.lr;
        (selector_rates(rates, factor), rates.heads * factor)
    }

    fn loss(&self, model: &Selector, samples: &[DecisionSample], device: &Device) -> Result<StepLoss> {
        let (scores, _, _) = selector_scores(
            model,
            samples,
            &self.anchors,
            &self.planner.tokenizer,
            &self.config.model,
            device,
        )?;
        let targets = SelectorTargets::from_priorities(samples.iter().map(|s| &s.labels), device);
        let loss = match self.config.train.selector.objective {
            SelectorObjective::Unified => {
                selector_loss(scores, &targets, self.config.train.selector.lambda_stop)
            }
            SelectorObjective::StopHead => stop_head_loss(scores, &targets),
        };
        Ok(StepLoss { total: loss.total, parts: vec![("rank", loss.rank), ("stop", loss.stop)] })
    }

    fn validate(&self, model: &Selector, device: &Device) -> Result<Option<Metrics>> {
        let Some((corpus, ids, anchors)) = &self.validation else { return Ok(None) };
        let device = device.clone().inner();
        let (metrics, loss, _) = evaluate_selector(
            model,
            corpus,
            ids,
            anchors,
            &self.planner.tokenizer,
            (&self.config.model, &SelectorScoring::of_run(self.config)),
            self.batch,
            &device,
            false,
            |_| {},
        )?;
        let mut map = match serde_json::to_value(&metrics).expect("metrics serialise") {
            serde_json::Value::Object(map) => map,
            _ => unreachable!("a struct serialises to an object"),
        };
        map.remove("prefix_histogram");
        map.insert("loss".into(), loss.into());
        Ok(Some(map))
    }

    fn annotate(&self, state: &mut TrainerState) {
        state.planner_weights =
            Some(checkpoint::planner_record(&self.config.train.run_dir, &self.planner.checkpoint));
    }

    fn describe(&self, model: &Selector) -> String {
        format!("{}; planner {}", describe(model, self.config), self.planner.checkpoint.display())
    }

    fn chunk(&self) -> ChunkSource {
        self.config.train.selector.chunk
    }
}

/// A one-line size summary of a phase's model.
pub(crate) fn describe<M: Module>(model: &M, config: &RunConfig) -> String {
    struct Count(usize, usize);
    impl burn::module::ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let value = param.val();
            let n = value.shape().num_elements();
            self.0 += n;
            if value.is_require_grad() {
                self.1 += n;
            }
        }
    }
    let mut count = Count(0, 0);
    model.visit(&mut count);
    format!(
        "{} preset, {:.2} M parameters ({:.2} M trainable), devices {}",
        config.model.name,
        count.0 as f64 / 1e6,
        count.1 as f64 / 1e6,
        config.train.devices.join(",")
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::{ModuleVisitor, Param};

    fn trainable<M: Module>(module: &M) -> usize {
        struct Count(usize);
        impl ModuleVisitor for Count {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if param.is_require_grad() {
                    self.0 += param.val().shape().num_elements();
                }
            }
        }
        let mut count = Count(0);
        module.visit(&mut count);
        count.0
    }

    fn ids<M: Module>(module: &M) -> Vec<burn::module::ParamId> {
        struct Ids(Vec<burn::module::ParamId>);
        impl ModuleVisitor for Ids {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.0.push(param.id);
            }
        }
        let mut ids = Ids(Vec::new());
        module.visit(&mut ids);
        ids.0
    }

    #[test]
    fn the_planner_keeps_its_own_parameter_ids_inside_the_planner_phase_model() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml");
        let config = RunConfig::load(&path, &["train.planner.environment_weight=1".into()]).unwrap();
        let device = Device::flex();
        let planner = config.model.planner_config().init(&device);
        let alone = ids(&stable_param_ids(planner.clone()));
        let model = planner_param_ids(planner_module_config(&config).init_with(planner, &device));
        // A planner-phase optimizer state saved before the head existed keys the planner's
        // moments by these ids.
        assert_eq!(ids(&model.planner), alone);
        let head = ids(model.environment_head.as_ref().expect("the head is on"));
        assert!(!head.is_empty() && head.iter().all(|id| !alone.contains(id)), "the head's ids are its own");
    }

    #[test]
    fn the_vision_setting_freezes_or_trains_the_shared_tower() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml");
        // Gradients are only required on an autodiff device, as in training.
        let device = Device::flex().autodiff();
        let frozen = RunConfig::load(&path, &["train.selector.vision=frozen".into()]).unwrap();
        let trained = RunConfig::load(&path, &["train.selector.vision=trained".into()]).unwrap();
        // Separate planners: lazily initialised parameters share their gradient setting
        // with the clones `from_planner` takes.
        let a = selector_structure(&frozen, &frozen.model.planner_config().init(&device), &device);
        let b = selector_structure(&trained, &trained.model.planner_config().init(&device), &device);
        assert_eq!(trainable(&a.vision), 0);
        assert_eq!(trainable(&b.vision), b.vision.num_params());
        assert_eq!(trainable(&b) - trainable(&a), b.vision.num_params(), "nothing else changes");
    }
}
