//! The pretraining phase: the planner's vision tower, projector and backbone regress
//! the next actions of the current command from `[images at t; state; c_k]`
//! ([`ActionPretrain`]), on the decision samples of the run's labels. The planner
//! phase starts from the result, as the paper's planner starts from pretrained π0.5.
//!
//! Only the chunk rows that belong to the sample's own command are targets: those
//! before the annotated boundary of a completed segment. Samples past the boundary
//! (whose recorded chunk already serves the next command) and samples of segments that
//! never completed (whose end is not annotated) add nothing to the loss.

use std::path::Path;

use burn::optim::lr_scheduler::module_lr_scheduler::ModuleLearningRate;
use burn::tensor::{Device, Tensor, TensorData};
use sparkvla_data::SampleId;
use sparkvla_data::loader::DecisionSample;
use sparkvla_model::context::Commands;
use sparkvla_model::planner::Planner;
use sparkvla_model::pretrain::{ActionPretrain, ActionPretrainConfig};
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::weights::{load_module, load_planner, save_module};

use crate::batch::{decision_tensors, pixels};
use crate::checkpoint::{self, TrainerState};
use crate::config::{Phase, RunConfig};
use crate::corpus::Corpus;
use crate::error::{Result, TrainError};
use crate::optim::stable_param_ids;
use crate::trainer::{PhaseContext, PhaseModel, StepLoss, for_each_batch};

type Metrics = serde_json::Map<String, serde_json::Value>;

/// The pretraining phase.
#[derive(Debug)]
pub struct PretrainPhaseModel<'a> {
    config: &'a RunConfig,
    module: ActionPretrainConfig,
    tokenizer: &'a CommandTokenizer,
    validation: Option<(&'a Corpus, Vec<SampleId>)>,
    batch: usize,
}

/// Squared error of one batch and how many action values it covers.
struct Regression {
    /// Sum of squared errors over the target rows: `[1]`.
    squared_error: Tensor<1>,
    /// Sum of squared targets over the same rows (the error of predicting zero): `[1]`.
    squared_target: Tensor<1>,
    /// Action values in the target rows.
    count: usize,
}

impl<'a> PretrainPhaseModel<'a> {
    /// Checks the phase's inputs.
    pub fn prepare(context: &PhaseContext<'a>) -> Result<Self> {
        let config = context.config;
        Ok(Self {
            config,
            module: pretrain_config(config),
            tokenizer: context.tokenizer,
            validation: context.validation.map(|v| (v, v.spread(config.train.validation_samples))),
            batch: context.optimization().batch / context.optimization().accumulation,
        })
    }

    fn regression(
        &self,
        model: &ActionPretrain,
        samples: &[DecisionSample],
        device: &Device,
    ) -> Result<Regression> {
        let preset = &self.config.model;
        let images: Vec<_> = samples.iter().map(|s| s.images.as_slice()).collect();
        let pixels = pixels(&images, preset.cameras, preset.vision.image_size, device)?;
        let tensors = decision_tensors(
            samples,
            self.tokenizer,
            (preset.horizon, preset.state_dim, preset.action_dim),
            device,
        )?;
        let commands = Commands::from_ids(&tensors.commands, self.tokenizer.pad, device);
        let predicted = model.forward(pixels, tensors.state, &commands); // [b, A, d_a]
        let [b, actions, action_dim] = predicted.dims();
        let targets = tensors.actions.narrow(1, 0, actions); // [b, A, d_a]
        let rows = own_rows(samples, actions);
        let count = rows.iter().filter(|&&r| r).count() * action_dim;
        let mask = Tensor::<3>::from_data(
            TensorData::new(
                rows.iter().map(|&r| f32::from(u8::from(r))).collect::<Vec<_>>(),
                [b, actions, 1],
            ),
            device,
        );
        let error = (predicted - targets.clone()) * mask.clone();
        Ok(Regression {
            squared_error: error.powi_scalar(2).sum(),
            squared_target: (targets * mask).powi_scalar(2).sum(),
            count,
        })
    }
}

/// Which of the first `actions` chunk rows of each sample are its own command's: row
/// `j` is when the segment completed and `t + j` comes before its boundary τ.
///
/// # Shapes
/// - output: `[b · actions]`, row-major
pub fn own_rows(samples: &[DecisionSample], actions: usize) -> Vec<bool> {
    let mut rows = Vec::with_capacity(samples.len() * actions);
    for sample in samples {
        let remaining = match (sample.sample.success, sample.sample.tau_frame) {
            (true, Some(tau)) => (tau - sample.sample.t).max(0) as usize,
            _ => 0,
        };
        rows.extend(
            (0..actions).map(|j| j < remaining && sample.chunk_valid.get(j).copied().unwrap_or(false)),
        );
    }
    rows
}

/// The module the phase trains, from the run's preset.
pub fn pretrain_config(config: &RunConfig) -> ActionPretrainConfig {
    ActionPretrainConfig::new(config.model.planner_config(), config.model.state_dim, config.model.action_dim)
        .with_actions(config.train.pretrain.actions)
}

/// The planner of the run's last pretraining checkpoint, for the planner phase to start
/// from.
pub fn pretrained_planner(config: &RunConfig, device: &Device) -> Result<Planner> {
    let dir = config.phase_dir(Phase::Pretrain);
    let last = checkpoint::last(&dir)?.ok_or_else(|| {
        TrainError::checkpoint(
            &dir,
            "holds no checkpoint: the planner phase starts from the pretraining phase",
        )
    })?;
    let mut model = pretrain_config(config).init(device);
    load_module(&mut model, &last.join(checkpoint::WEIGHTS))?;
    Ok(model.planner)
}

impl PhaseModel for PretrainPhaseModel<'_> {
    type Model = ActionPretrain;

    fn initial(&self, device: &Device) -> Result<ActionPretrain> {
        let mut planner = self.module.planner.init(device);
        let init = &self.config.train.planner.init;
        if init != "scratch" {
            load_planner(&mut planner, Path::new(init))?;
        }
        Ok(stable_param_ids(self.module.init_with(planner, device)))
    }

    fn load(&self, device: &Device, weights: &Path) -> Result<ActionPretrain> {
        let mut model = self.module.init(device);
        load_module(&mut model, weights)?;
        Ok(stable_param_ids(model))
    }

    fn save(&self, model: &ActionPretrain, weights: &Path) -> Result<()> {
        Ok(save_module(model, weights)?)
    }

    fn rates(&self, factor: f64) -> (ModuleLearningRate, f64) {
        let lr = self.config.train.pretrain.lr * factor;
        (lr.into(), lr)
    }

    fn loss(&self, model: &ActionPretrain, samples: &[DecisionSample], device: &Device) -> Result<StepLoss> {
        let regression = self.regression(model, samples, device)?;
        // A batch with no target row (every sample past its boundary) still steps: its
        // loss is zero and so are its gradients.
        let count = regression.count.max(1) as f64;
        let loss = regression.squared_error / count;
        let baseline = regression.squared_target / count;
        Ok(StepLoss { total: loss, parts: vec![("zero_predictor", baseline)] })
    }

    fn validate(&self, model: &ActionPretrain, device: &Device) -> Result<Option<Metrics>> {
        let Some((corpus, ids)) = &self.validation else { return Ok(None) };
        let device = device.clone().inner();
        let loader = corpus.loader(self.config.data.episode_cache)?;
        let (mut error, mut target, mut count) = (0.0f64, 0.0f64, 0usize);
        for_each_batch(&loader, ids, self.batch, |samples| {
            let r = self.regression(model, &samples, &device)?;
            error += f64::from(r.squared_error.into_scalar::<f32>());
            target += f64::from(r.squared_target.into_scalar::<f32>());
            count += r.count;
            Ok(())
        })?;
        let mut metrics = Metrics::new();
        let mse = error / count.max(1) as f64;
        metrics.insert("loss".into(), mse.into());
        // The share of the targets' mean square the prediction explains (1 − MSE / E[a²]).
        metrics.insert("explained".into(), (1.0 - error / target.max(f64::MIN_POSITIVE)).into());
        metrics.insert("action_values".into(), (count as u64).into());
        Ok(Some(metrics))
    }

    fn annotate(&self, _state: &mut TrainerState) {}

    fn describe(&self, model: &ActionPretrain) -> String {
        crate::phases::describe(model, self.config)
    }
}
