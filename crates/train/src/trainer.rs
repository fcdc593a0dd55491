//! The training run: the phases of a [`RunConfig`] in order, each an optimisation
//! loop with gradient accumulation, global clipping, periodic checkpoints and
//! validation, exact resume, a stop on non-finite values, and a clean stop on
//! request (SIGINT / SIGTERM in the CLI) that writes a checkpoint first.
//!
//! Several CUDA devices train data-parallel through burn's distributed gradients:
//! every device holds a replica, its parameters are marked distributed, and each
//! `backward` averages their gradients across devices (NCCL), so every replica
//! clips and steps identically. Device 0 loads no more than its share, and alone
//! writes logs, validations and checkpoints.

use std::path::{Path, PathBuf};
use std::sync::Barrier;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::module::{Module, ModuleMapper, Param};
use burn::optim::lr_scheduler::module_lr_scheduler::ModuleLearningRate;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::distributed::{DistributedConfig, DistributedContext, ReduceOperation};
use burn::tensor::{Device, Tensor};
use serde::Serialize;
use sparkvla_data::loader::{Augmentation, ChunkSource, DecisionLoader, DecisionSample};
use sparkvla_data::lock::OutputLock;
use sparkvla_data::sampler::{MixedSampler, SamplerConfig};
use sparkvla_data::stats::{NORM_STATS, NormStats};
use sparkvla_model::tokenizer::CommandTokenizer;

use crate::checkpoint::{self, TrainerState};
use crate::config::{Optimization, Phase, RunConfig};
use crate::corpus::Corpus;
use crate::error::{Result, TrainError};
use crate::metrics::{self, MetricsLog, Record, StepRecord, ValidationRecord};
use crate::micro_batch;
pub use crate::micro_batch::StepLoss;
use crate::optim::{adamw, add_grads, clip_global_norm, schedule_factor};
use crate::phases::{PlannerPhaseModel, SelectorPhaseModel};
use crate::pretrain::PretrainPhaseModel;
use crate::questions::{SceneQuestions, environment_names};

/// The resolved configuration in a run directory.
pub const CONFIG: &str = "config.toml";
/// The tokenizer of a run.
pub const TOKENIZER: &str = "tokenizer.json";

/// What the caller sees of a run while it goes.
pub trait Monitor: Sync {
    /// A phase starts at `done` of `total` optimizer steps.
    fn phase_started(&self, phase: Phase, done: u64, total: u64);
    /// An optimizer step finished.
    fn step(&self, record: &StepRecord);
    /// A line worth telling the user (validation results, checkpoints).
    fn message(&self, text: &str);
    /// The phase's loop ended.
    fn phase_finished(&self, phase: Phase);
}

/// How a phase ended.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PhaseSummary {
    /// The phase.
    pub phase: Phase,
    /// Optimizer steps done.
    pub step: u64,
    /// Steps the phase runs.
    pub steps: u64,
    /// The newest checkpoint.
    pub checkpoint: PathBuf,
    /// Wall time of the loop in this process, seconds.
    pub wall_s: f64,
    /// Training samples per second in this process.
    pub samples_per_s: f64,
    /// The last validation, if one ran.
    pub validation: Option<serde_json::Map<String, serde_json::Value>>,
    /// Whether it stopped on request before its last step.
    pub interrupted: bool,
}

/// How a run ended.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunSummary {
    /// The run directory.
    pub run_dir: PathBuf,
    /// The phases that ran or were already complete.
    pub phases: Vec<PhaseSummary>,
}

impl RunSummary {
    /// Whether a phase stopped on request.
    pub fn interrupted(&self) -> bool {
        self.phases.iter().any(|p| p.interrupted)
    }
}

/// Starts a fresh run: refuses a run directory that already holds one.
pub fn train(config: &RunConfig, monitor: &dyn Monitor, stop: &AtomicBool) -> Result<RunSummary> {
    // One trainer per run directory, held until the run returns; beside the run, so a
    // configuration refused by the checks below leaves no folder behind.
    let _lock = OutputLock::beside(&config.train.run_dir)?;
    let saved = config.train.run_dir.join(CONFIG);
    if saved.exists() {
        return Err(TrainError::config(
            &config.train.run_dir,
            "already holds a run (config.toml); continue it with `--resume` or choose another `train.run_dir`",
        ));
    }
    // Without a config.toml nothing of a run is there; a tokenizer left by an earlier
    // start that failed its checks is not this run's.
    for name in [TOKENIZER, NORM_STATS] {
        let stale = config.train.run_dir.join(name);
        if stale.is_file() {
            std::fs::remove_file(&stale).map_err(|e| TrainError::io(&stale, e))?;
        }
    }
    run(config, true, monitor, stop)
}

/// Continues the run in `run_dir` from each phase's last checkpoint, with its saved
/// configuration and `overrides`.
pub fn resume(
    run_dir: &Path,
    overrides: &[String],
    monitor: &dyn Monitor,
    stop: &AtomicBool,
) -> Result<RunSummary> {
    let saved = run_dir.join(CONFIG);
    if !saved.is_file() {
        return Err(TrainError::config(run_dir, "holds no run to resume (no config.toml)"));
    }
    let _lock = OutputLock::beside(run_dir)?;
    let mut config = RunConfig::load_saved(&saved, overrides)?;
    config.train.run_dir = run_dir.to_owned();
    run(&config, !overrides.is_empty(), monitor, stop)
}

/// Opens and checks every input, then (`save_config`) writes the resolved
/// configuration, then runs the phases.
fn run(
    config: &RunConfig,
    save_config: bool,
    monitor: &dyn Monitor,
    stop: &AtomicBool,
) -> Result<RunSummary> {
    let devices: Vec<Device> = config
        .devices()?
        .iter()
        .map(|kind| {
            kind.device()
                .map(Device::autodiff)
                .map_err(|e| TrainError::config("train.devices", e.to_string()))
        })
        .collect::<Result<_>>()?;
    let corpus = Corpus::open(&config.data.labels, &config.model)?;
    let validation = if config.data.validation.as_os_str().is_empty() {
        None
    } else {
        Some(Corpus::open(&config.data.validation, &config.model)?)
    };
    preflight(config)?;
    if config.train.phases.contains(&Phase::Selector) && config.train.selector.chunk != ChunkSource::Recorded
    {
        // Before any phase runs: a dataset without proposals fails here, not hours later.
        corpus.loader(config.data.episode_cache, ChunkSource::Proposal)?;
        if let Some(validation) = &validation {
            validation.loader(config.data.episode_cache, ChunkSource::Proposal)?;
        }
    }
    let run_dir = &config.train.run_dir;
    std::fs::create_dir_all(run_dir).map_err(|e| TrainError::io(run_dir, e))?;
    let tokenizer = run_tokenizer(config, &corpus, validation.as_ref())?;
    let stats = run_stats(config, &corpus)?;
    let corpus = corpus.with_stats(stats.clone());
    let validation = validation.map(|v| v.with_stats(stats));
    if save_config {
        let saved = run_dir.join(CONFIG);
        std::fs::write(&saved, config.to_toml()).map_err(|e| TrainError::io(&saved, e))?;
    }
    let mut phases = Vec::new();
    for &phase in &config.train.phases {
        let context = PhaseContext {
            config,
            phase,
            dir: config.phase_dir(phase),
            corpus: &corpus,
            validation: validation.as_ref(),
            tokenizer: &tokenizer,
            devices: &devices,
            monitor,
            stop,
        };
        let summary = match phase {
            Phase::Pretrain => context.run(PretrainPhaseModel::prepare(&context)?)?,
            Phase::Planner => context.run(PlannerPhaseModel::prepare(&context)?)?,
            Phase::Selector => context.run(SelectorPhaseModel::prepare(&context)?)?,
        };
        let interrupted = summary.interrupted || stop.load(Ordering::SeqCst);
        phases.push(summary);
        if interrupted {
            if let Some(last) = phases.last_mut() {
                last.interrupted = true;
            }
            break;
        }
    }
    Ok(RunSummary { run_dir: config.train.run_dir.clone(), phases })
}

/// The checks of each phase's inputs that need files, before anything is written.
fn preflight(config: &RunConfig) -> Result<()> {
    let phases = &config.train.phases;
    let init = &config.train.planner.init;
    let starts_planner = phases.contains(&Phase::Pretrain) || phases.contains(&Phase::Planner);
    if starts_planner && init != "scratch" && !Path::new(init).is_file() {
        return Err(TrainError::config(
            "train.planner.init",
            format!("{init} is neither `scratch` nor a safetensors file"),
        ));
    }
    let tokenizer = &config.train.planner.tokenizer;
    if starts_planner && tokenizer != "word-level" && !Path::new(tokenizer).is_file() {
        return Err(TrainError::config(
            "train.planner.tokenizer",
            format!("{tokenizer} is neither `word-level` nor a tokenizer.json"),
        ));
    }
    if phases.contains(&Phase::Selector) && !config.train.selector.planner.as_os_str().is_empty() {
        crate::phases::PlannerSource::resolve(&config.train.selector.planner)?;
    }
    Ok(())
}

/// The run's tokenizer: saved in the run directory on first use, read back after.
fn run_tokenizer(
    config: &RunConfig,
    corpus: &Corpus,
    validation: Option<&Corpus>,
) -> Result<CommandTokenizer> {
    let path = config.train.run_dir.join(TOKENIZER);
    let questions = question_texts(config, corpus, validation)?;
    if path.is_file() {
        let tokenizer = CommandTokenizer::from_file(&path)?;
        check_vocabulary(config, &tokenizer, &path)?;
        check_questions(&tokenizer, &questions, &path)?;
        return Ok(tokenizer);
    }
    {
        let tokenizer = match config.train.planner.tokenizer.as_str() {
            "word-level" => {
                let mut texts = Vec::new();
                for corpus in std::iter::once(corpus).chain(validation) {
                    for dataset in &corpus.datasets {
                        texts.extend(dataset.tasks().values().cloned());
                        for entry in dataset.episodes() {
                            texts.extend(dataset.segments(entry.index).iter().map(|s| s.command.clone()));
                        }
                    }
                }
                texts.extend(questions.iter().cloned());
                CommandTokenizer::build_word_level(
                    texts.iter().map(String::as_str),
                    config.model.planner.state_bins,
                )?
            }
            file => CommandTokenizer::from_file(Path::new(file))?,
        };
        check_vocabulary(config, &tokenizer, &path)?;
        check_questions(&tokenizer, &questions, &path)?;
        tokenizer.save(&path)?;
        Ok(tokenizer)
    }
}

/// Every question and answer the planner phase's scene questions can write, over the
/// training and held-out datasets; none when `train.planner.question_share` is 0.
fn question_texts(config: &RunConfig, corpus: &Corpus, validation: Option<&Corpus>) -> Result<Vec<String>> {
    let planner = &config.train.planner;
    if !(config.train.phases.contains(&Phase::Planner) && planner.question_share > 0.0) {
        return Ok(Vec::new());
    }
    let questions = SceneQuestions::load(&planner.scene_questions)?;
    let mut texts = Vec::new();
    for dataset in std::iter::once(corpus).chain(validation).flat_map(|c| &c.datasets) {
        let bound = questions.bind(&environment_names(dataset)?, dataset.root(), &planner.scene_questions)?;
        texts.extend(questions.texts(&bound.objects()));
    }
    Ok(texts)
}

/// A tokenizer that cannot write a scene question (a run's saved one from before the
/// questions were on, or a `tokenizer.json` without their words) is refused.
fn check_questions(tokenizer: &CommandTokenizer, texts: &[String], path: &Path) -> Result<()> {
    for text in texts {
        let written = tokenizer.decode(&tokenizer.encode(text)?)?;
        if written.split_whitespace().ne(text.to_lowercase().split_whitespace()) {
            return Err(TrainError::config(
                path,
                format!(
                    "cannot write the scene question text \"{text}\" (it reads back \"{written}\"): \
                     the tokenizer was built without the questions' words; train a new run with \
                     `train.planner.question_share` set from its start"
                ),
            ));
        }
    }
    Ok(())
}

/// The run's normaliser: the statistics of every dataset of the training labels together,
/// computed on first use and saved in the run directory, read back after (a resumed run
/// normalises as it started, whatever was added to the datasets since).
fn run_stats(config: &RunConfig, corpus: &Corpus) -> Result<NormStats> {
    let path = config.train.run_dir.join(NORM_STATS);
    if path.is_file() {
        return Ok(NormStats::read(&path)?);
    }
    let stats = NormStats::compute(&corpus.datasets)?;
    stats.write(&path)?;
    Ok(stats)
}

/// A tokenizer whose ids the backbone's embedding cannot hold is refused.
fn check_vocabulary(config: &RunConfig, tokenizer: &CommandTokenizer, path: &Path) -> Result<()> {
    let vocab = config.model.backbone.vocab_size;
    if tokenizer.vocab_size() > vocab {
        return Err(TrainError::config(
            path,
            format!(
                "the tokenizer has {} tokens, more than `model.backbone.vocab_size` = {vocab}",
                tokenizer.vocab_size()
            ),
        ));
    }
    Ok(())
}

/// Everything a phase runs with.
pub struct PhaseContext<'a> {
    /// The run configuration.
    pub config: &'a RunConfig,
    /// The phase.
    pub phase: Phase,
    /// Its directory in the run.
    pub dir: PathBuf,
    /// Training labels and datasets.
    pub corpus: &'a Corpus,
    /// Held-out labels and datasets.
    pub validation: Option<&'a Corpus>,
    /// The run's tokenizer.
    pub tokenizer: &'a CommandTokenizer,
    /// Devices, autodiff-enabled.
    pub devices: &'a [Device],
    monitor: &'a dyn Monitor,
    stop: &'a AtomicBool,
}

impl std::fmt::Debug for PhaseContext<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PhaseContext").field("phase", &self.phase).field("dir", &self.dir).finish()
    }
}

/// What differs between the phases.
pub trait PhaseModel: Sync {
    /// The trained module.
    type Model: Module + Send;

    /// The model with fresh (or initial) weights on `device`, before any checkpoint.
    fn initial(&self, device: &Device) -> Result<Self::Model>;
    /// The model loaded from a checkpoint's weights file.
    fn load(&self, device: &Device, weights: &Path) -> Result<Self::Model>;
    /// Writes the checkpoint's weights file.
    fn save(&self, model: &Self::Model, weights: &Path) -> Result<()>;
    /// Learning rates at schedule factor `factor`, and the default group's rate.
    fn rates(&self, factor: f64) -> (ModuleLearningRate, f64);
    /// The loss of a micro-batch.
    fn loss(&self, model: &Self::Model, samples: &[DecisionSample], device: &Device) -> Result<StepLoss>;
    /// Validation metrics on held-out samples (called on device 0 only).
    fn validate(
        &self,
        model: &Self::Model,
        device: &Device,
    ) -> Result<Option<serde_json::Map<String, serde_json::Value>>>;
    /// Extra state saved with each checkpoint.
    fn annotate(&self, state: &mut TrainerState);
    /// Extra files written into each checkpoint (the selector's policy bundle) before it
    /// is moved into place.
    fn export(&self, _model: &Self::Model, _checkpoint: &Path, _state: &TrainerState) -> Result<()> {
        Ok(())
    }
    /// A one-line description for the log.
    fn describe(&self, model: &Self::Model) -> String;
    /// Where the training samples' chunks come from.
    fn chunk(&self) -> ChunkSource {
        ChunkSource::Recorded
    }
    /// How the training samples' inputs are perturbed.
    fn augmentation(&self) -> Augmentation {
        Augmentation::default()
    }
}

/// Shared between data-parallel workers: the decision to stop, taken by device 0
/// between two barriers so every replica leaves at the same step.
///
/// An error that only some replicas meet before the gradient all-reduce (a sample
/// that fails to load) leaves the others waiting inside `backward`; inputs are
/// checked before the loop so that this is rare, and such a run must be killed.
struct Control {
    barrier: Barrier,
    halt: AtomicBool,
    failed: AtomicBool,
}

impl PhaseContext<'_> {
    /// The phase's optimisation settings.
    pub fn optimization(&self) -> &Optimization {
        self.config.optimization(self.phase)
    }

    fn run<P: PhaseModel>(&self, phase: P) -> Result<PhaseSummary> {
        std::fs::create_dir_all(&self.dir).map_err(|e| TrainError::io(&self.dir, e))?;
        let optimization = self.optimization().clone();
        let start = checkpoint::last(&self.dir)?;
        let start_state = start.as_deref().map(checkpoint::read_state).transpose()?;
        if let Some(state) = &start_state
            && (state.phase != self.phase
                || state.steps != optimization.steps && state.step > optimization.steps)
        {
            return Err(TrainError::checkpoint(
                start.as_deref().unwrap_or(&self.dir),
                format!(
                    "is step {} of a {} phase; this run's {} phase has {} steps",
                    state.step, state.phase, self.phase, optimization.steps
                ),
            ));
        }
        if let Some(state) = &start_state
            && state.seed != self.config.train.seed
        {
            return Err(TrainError::checkpoint(
                start.as_deref().unwrap_or(&self.dir),
                format!(
                    "was trained with seed {}, the run's `train.seed` is {}",
                    state.seed, self.config.train.seed
                ),
            ));
        }
        let done = start_state.as_ref().map_or(0, |s| s.step);
        if let (Some(dir), true) = (&start, done >= optimization.steps) {
            let validation =
                metrics::read(&self.dir.join(metrics::METRICS))?.into_iter().rev().find_map(|r| match r {
                    Record::Validation(v) => Some(v.metrics),
                    Record::Train(_) => None,
                });
            self.monitor.message(&format!("{} phase already complete at {}", self.phase, dir.display()));
            return Ok(PhaseSummary {
                phase: self.phase,
                step: done,
                steps: optimization.steps,
                checkpoint: dir.clone(),
                wall_s: 0.0,
                samples_per_s: 0.0,
                validation,
                interrupted: false,
            });
        }
        // One model, copied to every replica: fresh heads and adapters are drawn once. The
        // CPU backend's generator is process-wide: two runs started at once in one process
        // draw from it in turn and are not reproducible.
        let first = &self.devices[0];
        first.seed(self.config.train.seed);
        let model = match &start {
            Some(dir) => phase.load(first, &dir.join(checkpoint::WEIGHTS))?,
            None => phase.initial(first)?,
        };
        let world = self.devices.len();
        let control = Control {
            barrier: Barrier::new(world),
            halt: AtomicBool::new(false),
            failed: AtomicBool::new(false),
        };
        let summary = if world == 1 {
            self.worker(&phase, model, 0, &start, &start_state, &control)?
        } else {
            let _context = DistributedContext::init(
                self.devices.to_vec(),
                DistributedConfig { all_reduce_op: ReduceOperation::Mean },
            );
            let results: Vec<Result<Option<PhaseSummary>>> = std::thread::scope(|scope| {
                let handles: Vec<_> = (0..world)
                    .map(|rank| {
                        let replica = model.clone().fork(&self.devices[rank]);
                        let (phase, start, start_state, control) = (&phase, &start, &start_state, &control);
                        scope.spawn(move || {
                            self.worker(phase, replica, rank, start, start_state, control)
                                .map(|s| (rank == 0).then_some(s))
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|_| Err(TrainError::Worker { rank: None })))
                    .collect()
            });
            let mut summary = None;
            for result in results {
                if let Some(s) = result? {
                    summary = Some(s);
                }
            }
            summary.expect("device 0 reports")
        };
        self.monitor.phase_finished(self.phase);
        Ok(summary)
    }

    fn worker<P: PhaseModel>(
        &self,
        phase: &P,
        mut model: P::Model,
        rank: usize,
        start: &Option<PathBuf>,
        start_state: &Option<TrainerState>,
        control: &Control,
    ) -> Result<PhaseSummary> {
        let device = &self.devices[rank];
        let world = self.devices.len();
        let leader = rank == 0;
        let o = self.optimization().clone();
        let mut optimizer: ModuleOptimizer = adamw(o.weight_decay);
        if let Some(dir) = start {
            let path = dir.join(checkpoint::OPTIMIZER);
            optimizer = optimizer
                .load(&path)
                .map_err(|e| TrainError::checkpoint(dir, format!("{}: {e}", checkpoint::OPTIMIZER)))?;
        }
        if world > 1 {
            model = model.map(&mut Distributed);
        }
        let mut sampler = MixedSampler::new(
            &self.corpus.labels.table,
            SamplerConfig { demo_fraction: self.config.data.demo_fraction, seed: self.config.train.seed },
        )?;
        let mut step = 0;
        let mut samples_seen = 0;
        if let Some(state) = start_state {
            sampler.restore(state.sampler);
            step = state.step;
            samples_seen = state.samples;
        }
        let loader = self.corpus.training_loader(
            self.config.data.episode_cache,
            phase.chunk(),
            phase.augmentation(),
        )?;
        let mut log = if leader { Some(MetricsLog::open(&self.dir, step)?) } else { None };
        if leader {
            self.monitor.message(&format!("{} phase: {}", self.phase, phase.describe(&model)));
            self.monitor.phase_started(self.phase, step, o.steps);
        }
        let micro = o.batch / o.accumulation;
        let shard = micro / world;
        let parts =
            micro_batch::parts(self.config.train.micro_batch_parts, self.config.devices()?[rank], shard);
        let mut last_checkpoint = start.clone();
        let mut validation = None;
        let began = Instant::now();
        let samples_at_start = samples_seen;
        let mut interrupted = false;
        while step < o.steps {
            let tick = Instant::now();
            let (lr, default_lr) = phase.rates(schedule_factor(&o, step));
            let mut grads: Option<GradientsParams> = None;
            let mut sums: Vec<(&'static str, f64)> = Vec::new();
            let mut loss_sum = 0.0;
            for _ in 0..o.accumulation {
                let draws = sampler.next_batch(micro);
                let mine = &draws[rank * shard..(rank + 1) * shard];
                let samples = loader.load(mine)?;
                let micro_grads = micro_batch::gradients(
                    &model,
                    samples.len(),
                    parts,
                    1.0 / o.accumulation as f64,
                    |model, range| phase.loss(model, &samples[range], device),
                )?;
                match grads.as_mut() {
                    Some(sum) => add_grads(&model, sum, micro_grads.grads),
                    None => grads = Some(micro_grads.grads),
                }
                loss_sum += micro_grads.loss;
                for (name, value) in micro_grads.parts {
                    match sums.iter_mut().find(|(n, _)| *n == name) {
                        Some((_, v)) => *v += value,
                        None => sums.push((name, value)),
                    }
                }
            }
            let mut grads = grads.expect("at least one micro-batch");
            let grad_norm = clip_global_norm(&model, &mut grads, o.clip_norm);
            let loss = loss_sum / o.accumulation as f64;
            let fault = if !loss.is_finite() {
                Some(("loss", loss))
            } else if !grad_norm.is_finite() {
                Some(("gradient norm", grad_norm))
            } else {
                None
            };
            if let Some((what, value)) = fault {
                let last_checkpoint = last_checkpoint.as_ref().map_or_else(
                    || "none (no checkpoint was written yet)".to_owned(),
                    |p| p.display().to_string(),
                );
                // Every replica sees the same averaged gradient norm, so all stop here.
                return Err(TrainError::NonFinite { step: step + 1, what, value, last_checkpoint });
            }
            model = optimizer.step(lr, model, grads);
            step += 1;
            samples_seen += o.batch as u64;
            let part =
                |name: &str| sums.iter().find(|(n, _)| *n == name).map(|&(_, v)| v / o.accumulation as f64);
            let record = StepRecord {
                phase: self.phase,
                step,
                loss,
                rank: part("rank"),
                stop: part("stop"),
                token_accuracy: part("token_accuracy"),
                lr: default_lr,
                grad_norm,
                samples_per_s: o.batch as f64 / tick.elapsed().as_secs_f64().max(1e-9),
            };
            let finished = step == o.steps;
            let validate_now = finished
                || (self.config.train.validate_every > 0 && step % self.config.train.validate_every == 0);
            let checkpoint_now = finished || step % self.config.train.checkpoint_every == 0;
            if leader {
                let log = log.as_mut().expect("device 0 logs");
                log.append(&Record::Train(record.clone()))?;
                self.monitor.step(&record);
                if validate_now && let Some(metrics) = phase.validate(&model.valid(), device)? {
                    self.monitor.message(&format!(
                        "{} step {step}: validation {}",
                        self.phase,
                        summary_line(&metrics)
                    ));
                    log.append(&Record::Validation(ValidationRecord {
                        phase: self.phase,
                        step,
                        metrics: metrics.clone(),
                    }))?;
                    validation = Some(metrics);
                }
            }
            // Device 0 decides whether everyone stops after this step.
            let halting = self.decide(control, leader, || self.stop.load(Ordering::SeqCst));
            let mut failure = None;
            if leader && (checkpoint_now || halting) {
                let mut state = TrainerState {
                    phase: self.phase,
                    step,
                    steps: o.steps,
                    sampler: sampler.state(),
                    seed: self.config.train.seed,
                    samples: samples_seen,
                    planner_weights: None,
                };
                phase.annotate(&mut state);
                let written = checkpoint::write(&self.dir, &state, |dir| {
                    phase.save(&model, &dir.join(checkpoint::WEIGHTS))?;
                    phase.export(&model, dir, &state)?;
                    let path = dir.join(checkpoint::OPTIMIZER);
                    optimizer
                        .save(&path)
                        .map_err(|e| TrainError::checkpoint(dir, format!("{}: {e}", checkpoint::OPTIMIZER)))
                });
                match written {
                    Ok(path) => last_checkpoint = Some(path),
                    Err(e) => failure = Some(e),
                }
            }
            if world > 1 {
                // A failed checkpoint on device 0 stops every replica at the same barrier.
                if failure.is_some() {
                    control.failed.store(true, Ordering::SeqCst);
                }
                control.barrier.wait();
                if control.failed.load(Ordering::SeqCst) {
                    return Err(failure.unwrap_or(TrainError::Worker { rank: Some(0) }));
                }
            }
            if let Some(e) = failure {
                return Err(e);
            }
            if halting && !finished {
                interrupted = true;
                break;
            }
        }
        if leader {
            metrics::plot_losses(&self.dir, self.phase)?;
        }
        let wall_s = began.elapsed().as_secs_f64();
        Ok(PhaseSummary {
            phase: self.phase,
            step,
            steps: o.steps,
            checkpoint: last_checkpoint.unwrap_or_default(),
            wall_s,
            samples_per_s: (samples_seen - samples_at_start) as f64 / wall_s.max(1e-9),
            validation,
            interrupted,
        })
    }

    /// Whether to stop after this step, the same answer on every replica.
    fn decide(&self, control: &Control, leader: bool, requested: impl Fn() -> bool) -> bool {
        if self.devices.len() == 1 {
            return requested();
        }
        control.barrier.wait();
        if leader {
            control.halt.store(requested(), Ordering::SeqCst);
        }
        control.barrier.wait();
        control.halt.load(Ordering::SeqCst)
    }
}

/// Marks every trainable parameter as distributed, so `backward` averages its
/// gradient over the replicas.
struct Distributed;

impl ModuleMapper for Distributed {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let tensor = if tensor.is_require_grad() { tensor.set_distributed(id) } else { tensor };
        Param::from_mapped_value(id, tensor, mapper)
    }
}

/// `name value` pairs of the numeric metrics, for one log line.
fn summary_line(metrics: &serde_json::Map<String, serde_json::Value>) -> String {
    metrics
        .iter()
        .filter_map(|(k, v)| v.as_f64().map(|v| format!("{k} {v:.4}")))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Loads the samples of `ids` (epoch 0) in batches of `batch`, calling `each` per batch.
pub fn for_each_batch(
    loader: &DecisionLoader<'_>,
    ids: &[sparkvla_data::SampleId],
    batch: usize,
    mut each: impl FnMut(Vec<DecisionSample>) -> Result<()>,
) -> Result<()> {
    for chunk in ids.chunks(batch.max(1)) {
        let draws: Vec<_> = chunk.iter().map(|&id| (id, 0)).collect();
        each(loader.load(&draws)?)?;
    }
    Ok(())
}
