//! The pretraining phase: the planner's vision tower, projector and backbone regress
//! the next actions of the current command from `[images at t; state; c_k]`
//! ([`ActionPretrain`]), on the decision samples of the run's labels. The planner
//! phase starts from the result, as the paper's planner starts from pretrained π0.5.
//!
//! Only the chunk rows that belong to the sample's own command are targets: those
//! before the annotated boundary of a completed segment. Samples past the boundary
//! (whose recorded chunk already serves the next command) and samples of segments that
//! never completed (whose end is not annotated) add nothing to the loss.
//!
//! With `train.pretrain.environment_weight > 0` the loss adds that weight times the mean
//! squared error of the simulator-state head on every sample, and validation reports
//! its `environment_explained` (R² against the per-dimension mean).

use std::path::Path;

use burn::optim::lr_scheduler::module_lr_scheduler::ModuleLearningRate;
use burn::tensor::{Device, Tensor, TensorData};
use sparkvla_data::SampleId;
use sparkvla_data::loader::{ChunkSource, DecisionSample};
use sparkvla_model::context::Commands;
use sparkvla_model::planner::Planner;
use sparkvla_model::pretrain::{ActionPretrain, ActionPretrainConfig};
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::weights::{load_module, load_planner, save_module};

use crate::batch::{decision_tensors, environment, pixels};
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
    /// The simulator-state head's prediction and target, `[b, d_e]` each, when it is on.
    environment: Option<(Tensor<2>, Tensor<2>)>,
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
        let output = model.forward(pixels, tensors.state, &commands);
        let environment = match output.environment {
            Some(predicted) => Some((predicted, environment(samples, preset.environment_dim, device)?)),
            None => None,
        };
        let predicted = output.actions; // [b, A, d_a]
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
            environment,
        })
    }
}

/// R² of a multi-output regression against each output's own mean, accumulated over
/// batches: `1 − Σ (ŷ − y)² / Σ (y − ȳ)²`.
#[derive(Debug, Default)]
pub struct ExplainedVariance {
    squared_error: f64,
    sum: Vec<f64>,
    sum_of_squares: Vec<f64>,
    rows: usize,
}

impl ExplainedVariance {
    /// Adds `[n, width]` row-major predictions and targets.
    pub fn add(&mut self, predicted: &[f32], target: &[f32], width: usize) {
        assert_eq!(predicted.len(), target.len(), "one prediction per target");
        self.sum.resize(width, 0.0);
        self.sum_of_squares.resize(width, 0.0);
        for (i, (&p, &y)) in predicted.iter().zip(target).enumerate() {
            let (p, y) = (f64::from(p), f64::from(y));
            self.squared_error += (p - y).powi(2);
            self.sum[i % width] += y;
            self.sum_of_squares[i % width] += y * y;
        }
        self.rows += target.len() / width.max(1);
    }

    /// Adds a batch's `[n, width]` predictions and targets, as tensors.
    pub fn add_tensors(&mut self, predicted: Tensor<2>, target: Tensor<2>) {
        let width = target.dims()[1];
        let values = |t: Tensor<2>| t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32");
        self.add(&values(predicted), &values(target), width);
    }

    /// The R², or `None` before any row or when the targets do not vary.
    pub fn finish(&self) -> Option<f64> {
        let n = self.rows as f64;
        let total: f64 = self.sum.iter().zip(&self.sum_of_squares).map(|(s, q)| q - s * s / n).sum();
        (self.rows > 0 && total > 0.0).then(|| 1.0 - self.squared_error / total)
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
    let environment_dim =
        if config.train.pretrain.environment_weight > 0.0 { config.model.environment_dim } else { 0 };
    ActionPretrainConfig::new(config.model.planner_config(), config.model.state_dim, config.model.action_dim)
        .with_actions(config.train.pretrain.actions)
        .with_environment_dim(environment_dim)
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
        let actions = regression.squared_error / count;
        let baseline = regression.squared_target / count;
        let mut parts = vec![("actions", actions.clone()), ("zero_predictor", baseline)];
        let total = match regression.environment {
            Some((predicted, target)) => {
                let environment = (predicted - target).powi_scalar(2).mean();
                parts.push(("environment", environment.clone()));
                actions + environment * self.config.train.pretrain.environment_weight
            }
            None => actions,
        };
        Ok(StepLoss { total, parts })
    }

    fn validate(&self, model: &ActionPretrain, device: &Device) -> Result<Option<Metrics>> {
        let Some((corpus, ids)) = &self.validation else { return Ok(None) };
        let device = device.clone().inner();
        let loader = corpus.loader(self.config.data.episode_cache, ChunkSource::Recorded)?;
        let (mut error, mut target, mut count) = (0.0f64, 0.0f64, 0usize);
        let mut environment = ExplainedVariance::default();
        for_each_batch(&loader, ids, self.batch, |samples| {
            let r = self.regression(model, &samples, &device)?;
            error += f64::from(r.squared_error.into_scalar::<f32>());
            target += f64::from(r.squared_target.into_scalar::<f32>());
            count += r.count;
            if let Some((predicted, truth)) = r.environment {
                environment.add_tensors(predicted, truth);
            }
            Ok(())
        })?;
        let mut metrics = Metrics::new();
        let mse = error / count.max(1) as f64;
        metrics.insert("loss".into(), mse.into());
        // The share of the targets' mean square the prediction explains (1 − MSE / E[a²]).
        metrics.insert("explained".into(), (1.0 - error / target.max(f64::MIN_POSITIVE)).into());
        metrics.insert("action_values".into(), (count as u64).into());
        if let Some(r2) = environment.finish() {
            metrics.insert("environment_explained".into(), r2.into());
        }
        Ok(Some(metrics))
    }

    fn annotate(&self, _state: &mut TrainerState) {}

    fn describe(&self, model: &ActionPretrain) -> String {
        crate::phases::describe(model, self.config)
    }
}

#[cfg(test)]
mod tests {
    use super::ExplainedVariance;

    #[test]
    fn explained_variance_is_one_for_the_truth_and_zero_for_the_mean() {
        let target = [1.0, 10.0, 3.0, 20.0, 5.0, 30.0];
        let mut exact = ExplainedVariance::default();
        exact.add(&target, &target, 2);
        assert_eq!(exact.finish(), Some(1.0));
        // Predicting each column's mean explains nothing, whatever the columns' scales.
        let mut mean = ExplainedVariance::default();
        mean.add(&[3.0, 20.0, 3.0, 20.0], &target[..4], 2);
        mean.add(&[3.0, 20.0], &target[4..], 2);
        assert!(mean.finish().unwrap().abs() < 1e-12);
        assert_eq!(ExplainedVariance::default().finish(), None);
    }
}
