//! Optimisation pieces the trainer composes: AdamW with PyTorch's constants,
//! parameter-group learning rates, warm-up schedules, **global** gradient-norm
//! clipping, and parameter ids that survive a restart.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamGroup, ParamId};
use burn::optim::lr_scheduler::module_lr_scheduler::{ModuleLearningRate, ModuleLrScheduler};
use burn::optim::{
    AdamWState, AdaptiveMomentumState, GradientsParams, LearningRate, ModuleOptimizer, Optimizer,
};
use burn::tensor::{Device, Tensor, TensorData};
use rayon::prelude::*;

use crate::config::{Optimization, ScheduleKind, SelectorRates};

/// AdamW as PyTorch defines it: β = (0.9, 0.999), ε = 1e-8 (burn's default is 1e-5),
/// decoupled weight decay; each parameter updated by [`FusedAdamW`].
pub fn adamw(weight_decay: f64) -> ModuleOptimizer {
    ModuleOptimizer::from(FusedAdamW { beta_1: 0.9, beta_2: 0.999, epsilon: 1e-8, weight_decay })
}

/// AdamW that updates a parameter and its two moments in one pass over their values,
/// split across rayon's threads. burn's `AdamW` computes the same update as about fifteen
/// tensor operations per parameter, each a pass of its own and, below burn's CPU backend's
/// parallel threshold, on one core. The state is burn's `AdamWState`, so optimizer files
/// written by either load in the other.
#[derive(Clone, Debug)]
pub struct FusedAdamW {
    /// Decay of the first moment.
    pub beta_1: f32,
    /// Decay of the second moment.
    pub beta_2: f32,
    /// Added to the second moment's root.
    pub epsilon: f32,
    /// Decoupled weight decay, scaled by the learning rate.
    pub weight_decay: f64,
}

/// Values per rayon task: large enough that a task outweighs its scheduling.
const ADAMW_CHUNK: usize = 16 * 1024;

fn f32_values<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor.into_data().convert::<f32>().try_into_vec::<f32>().expect("f32 values")
}

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<D>, Option<Self::State<D>>) {
        let (device, shape) = (tensor.device(), tensor.shape());
        let mut param = f32_values(tensor);
        let grad = f32_values(grad);
        let (mut moment_1, mut moment_2, time) = match state {
            Some(AdamWState { momentum }) => {
                (f32_values(momentum.moment_1), f32_values(momentum.moment_2), momentum.time + 1)
            }
            None => (vec![0.0; param.len()], vec![0.0; param.len()], 1),
        };
        let (beta_1, beta_2, epsilon) = (self.beta_1, self.beta_2, self.epsilon);
        let exponent = i32::try_from(time).unwrap_or(i32::MAX);
        let correction_1 = 1.0 - beta_1.powi(exponent);
        let correction_2 = 1.0 - beta_2.powi(exponent);
        let decay = (1.0 - lr * self.weight_decay) as f32;
        let rate = lr as f32;
        param
            .par_chunks_mut(ADAMW_CHUNK)
            .zip(moment_1.par_chunks_mut(ADAMW_CHUNK))
            .zip(moment_2.par_chunks_mut(ADAMW_CHUNK))
            .zip(grad.par_chunks(ADAMW_CHUNK))
            .for_each(|(((param, moment_1), moment_2), grad)| {
                for (((p, m), v), &g) in param.iter_mut().zip(moment_1).zip(moment_2).zip(grad) {
                    *m = *m * beta_1 + g * (1.0 - beta_1);
                    *v = *v * beta_2 + g * g * (1.0 - beta_2);
                    let step = (*m / correction_1) / ((*v / correction_2).sqrt() + epsilon);
                    *p = *p * decay - step * rate;
                }
            });
        let tensor = |values: Vec<f32>| Tensor::from_data(TensorData::new(values, shape.clone()), &device);
        let momentum = AdaptiveMomentumState::new(time, tensor(moment_1), tensor(moment_2));
        (tensor(param), Some(AdamWState { momentum }))
    }

    fn to_device<const D: usize>(mut state: Self::State<D>, device: &Device) -> Self::State<D> {
        state.momentum = state.momentum.to_device(device);
        state
    }
}

/// Multiplier of the peak learning rates at optimizer step `step` (0-based): linear
/// warm-up over `warmup` steps, then constant or half a cosine to zero at the end.
pub fn schedule_factor(optimization: &Optimization, step: u64) -> f64 {
    let Optimization { steps, warmup, schedule, .. } = *optimization;
    if step < warmup {
        return (step + 1) as f64 / warmup as f64;
    }
    match schedule {
        ScheduleKind::Constant => 1.0,
        ScheduleKind::Cosine => {
            let span = (steps - warmup).max(1) as f64;
            let progress = ((step - warmup) as f64 / span).min(1.0);
            0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
        }
    }
}

/// Selector parameter groups, by module path (see `Selector`'s fields).
pub mod groups {
    /// LoRA factors of the context layers.
    pub const LORA: &str = r"\.lora\.";
    /// The coordinate module: everything of `pruning` but `W_v`.
    pub const COORDINATES: &str =
        r"^pruning\.(queries|anchor_proj|q_proj|k_proj|v_proj|out_proj|coord_mlp)(\.|$)";
}

/// The selector's learning rates at one step: heads by default, LoRA and the
/// coordinate module by path.
pub fn selector_rates(rates: &SelectorRates, factor: f64) -> ModuleLearningRate {
    let group = |pattern: &str| ParamGroup::from_regex(pattern).expect("static pattern");
    ModuleLrScheduler::new(rates.heads * factor)
        .with_group(group(groups::LORA), rates.lora * factor)
        .with_group(group(groups::COORDINATES), rates.coordinates * factor)
        .step()
}

/// Gives every parameter an id derived from its module path, so a rebuilt model
/// (on resume, or in another process) pairs with a saved optimizer state.
pub fn stable_param_ids<M: Module>(module: M) -> M {
    stable_param_ids_under(module, &[])
}

/// [`stable_param_ids`] for a module that sits at `root` (its path's names, outermost
/// first) of a larger one, so each id is the one the whole would give it.
pub fn stable_param_ids_under<M: Module>(module: M, root: &[&str]) -> M {
    struct Ids(Vec<String>);
    impl ModuleMapper for Ids {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.0.push(name.to_owned());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.0.pop();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (_, tensor, mapper) = param.consume();
            Param::from_mapped_value(ParamId::from(path_id(&self.0.join("."))), tensor, mapper)
        }
    }
    module.map(&mut Ids(root.iter().map(|&name| name.to_owned()).collect()))
}

/// FNV-1a of the path, a fixed function across builds and platforms.
fn path_id(path: &str) -> u64 {
    path.bytes()
        .fold(0xcbf2_9ce4_8422_2325, |hash, byte| (hash ^ u64::from(byte)).wrapping_mul(0x0100_0000_01b3))
}

/// The L2 norm over every gradient of `module`'s parameters, as one number.
pub fn global_grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    struct Norm<'a> {
        grads: &'a GradientsParams,
        squares: Vec<Tensor<1>>,
    }
    impl ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(grad) = self.grads.get::<D>(param.id) {
                self.squares.push(grad.square().sum());
            }
        }
    }
    let mut norm = Norm { grads, squares: Vec::new() };
    module.visit(&mut norm);
    if norm.squares.is_empty() {
        return 0.0;
    }
    // One transfer; the per-tensor sums are added in f64, so only a single tensor's
    // sum of squares beyond f32's range reads as infinite.
    let sums = Tensor::cat(norm.squares, 0).into_data().convert::<f32>();
    let sums: Vec<f32> = sums.try_to_vec::<f32>().expect("f32 sums");
    sums.iter().map(|&s| f64::from(s)).sum::<f64>().sqrt()
}

/// Scales every gradient by `scale`.
pub fn scale_grads<M: Module>(module: &M, grads: &mut GradientsParams, scale: f64) {
    struct Scale<'a> {
        grads: &'a mut GradientsParams,
        scale: f64,
    }
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(grad) = self.grads.remove::<D>(param.id) {
                self.grads.register(param.id, grad.mul_scalar(self.scale));
            }
        }
    }
    module.visit(&mut Scale { grads, scale });
}

/// Adds `more` into `sum`, parameter by parameter (gradient accumulation).
pub fn add_grads<M: Module>(module: &M, sum: &mut GradientsParams, mut more: GradientsParams) {
    struct Add<'a> {
        sum: &'a mut GradientsParams,
        more: &'a mut GradientsParams,
    }
    impl ModuleVisitor for Add<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(extra) = self.more.remove::<D>(param.id) {
                let total = match self.sum.remove::<D>(param.id) {
                    Some(grad) => grad + extra,
                    None => extra,
                };
                self.sum.register(param.id, total);
            }
        }
    }
    module.visit(&mut Add { sum, more: &mut more });
}

/// Clips the gradients to a global norm of `max_norm` (PyTorch's
/// `clip_grad_norm_`: scale by `max_norm / (norm + 1e-6)` when above). Returns the
/// norm before clipping.
pub fn clip_global_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let norm = global_grad_norm(module, grads);
    if max_norm > 0.0 && norm.is_finite() && norm > max_norm {
        scale_grads(module, grads, max_norm / (norm + 1e-6));
    }
    norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use burn::tensor::{Device, TensorData};

    #[derive(Module, Debug)]
    struct Two {
        a: Linear,
        b: Linear,
    }

    fn two(device: &Device) -> Two {
        Two { a: LinearConfig::new(3, 2).init(device), b: LinearConfig::new(2, 1).init(device) }
    }

    #[test]
    fn global_clipping_scales_all_tensors_by_one_factor() {
        let device = Device::flex().autodiff();
        let model = two(&device);
        let x = Tensor::<2>::from_data(TensorData::new(vec![10.0f32, -20.0, 30.0], [1, 3]), &device);
        let loss = model.b.forward(model.a.forward(x)).sum() * 100.0;
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let before: Vec<f32> = grads.get::<2>(model.a.weight.id).unwrap().to_data().try_to_vec().unwrap();
        let norm = clip_global_norm(&model, &mut grads, 1.0);
        assert!(norm > 1.0);
        let after_norm = global_grad_norm(&model, &grads);
        assert!((after_norm - 1.0).abs() < 1e-4, "clipped norm {after_norm}");
        let after: Vec<f32> = grads.get::<2>(model.a.weight.id).unwrap().to_data().try_to_vec().unwrap();
        let factor = (1.0 / (norm + 1e-6)) as f32;
        for (b, a) in before.iter().zip(&after) {
            assert!((b * factor - a).abs() <= 1e-5 * b.abs().max(1.0), "{b} * {factor} != {a}");
        }
    }

    #[test]
    fn selector_parameters_get_their_groups_rate() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml");
        let preset = sparkvla_model::ModelPreset::from_file(&path).unwrap();
        let selector = preset.selector_config().init(&Device::flex()).with_lora(&preset.lora);
        struct Paths(Vec<String>, Vec<(String, ParamId)>);
        impl ModuleVisitor for Paths {
            fn enter_module(&mut self, name: &str, _container: &str) {
                self.0.push(name.to_owned());
            }
            fn exit_module(&mut self, _name: &str, _container: &str) {
                self.0.pop();
            }
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.1.push((self.0.join("."), param.id));
            }
        }
        let mut paths = Paths(Vec::new(), Vec::new());
        selector.visit(&mut paths);
        let rates = SelectorRates { lora: 1.0, heads: 2.0, coordinates: 3.0 };
        let policy = selector_rates(&rates, 0.5);
        let mut seen = [0; 3];
        for (path, id) in &paths.1 {
            let expected = if path.contains(".lora.") {
                seen[0] += 1;
                0.5
            } else if path.starts_with("pruning.") && !path.starts_with("pruning.w_v.") {
                seen[1] += 1;
                1.5
            } else {
                seen[2] += 1;
                1.0
            };
            assert_eq!(policy.lr_from_param(*id, Some(path)), expected, "{path}");
        }
        assert!(seen.iter().all(|&n| n > 0), "every group has parameters: {seen:?}");
    }

    /// Steps of `optimizer` on a 130×130 layer (more values than one rayon task takes) at
    /// a changing rate, on a loss whose gradient differs at every step.
    fn adamw_steps(
        mut optimizer: ModuleOptimizer,
        mut layer: Linear,
        from: usize,
        to: usize,
    ) -> (Linear, ModuleOptimizer) {
        let device = Device::flex().autodiff();
        for step in from..to {
            let x: Vec<f32> = (0..2 * 130).map(|i| ((i + 7 * step) as f32 * 0.13).sin()).collect();
            let x = Tensor::<2>::from_data(TensorData::new(x, [2, 130]), &device);
            let loss = layer.forward(x).powf_scalar(3.0).mean();
            let grads = GradientsParams::from_grads(loss.backward(), &layer);
            layer = optimizer.step(1e-2 / (1 + step) as f64, layer, grads);
        }
        (layer, optimizer)
    }

    #[test]
    fn fused_adamw_steps_as_burns_adamw_and_shares_its_saved_state() {
        let device = Device::flex().autodiff();
        let layer = LinearConfig::new(130, 130).init(&device);
        assert!(130 * 130 > ADAMW_CHUNK, "the parallel split is exercised");
        let burns = || burn::optim::AdamWConfig::new().with_epsilon(1e-8).with_weight_decay(0.05).init();
        let (expected, _) = adamw_steps(burns(), layer.clone(), 0, 5);
        // Three steps by burn's AdamW, saved, then two by the fused one from that file.
        let (halfway, optimizer) = adamw_steps(burns(), layer, 0, 3);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("optimizer");
        optimizer.save(&path).unwrap();
        let (fused, _) = adamw_steps(adamw(0.05).load(&path).unwrap(), halfway, 3, 5);
        let values = |l: &Linear| l.weight.val().into_data().try_to_vec::<f32>().unwrap();
        let (a, b) = (values(&expected), values(&fused));
        let worst = a.iter().zip(&b).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 1e-6, "largest difference {worst}");
        assert!(a.iter().zip(&b).any(|(x, _)| *x != 0.0));
    }

    #[test]
    fn stable_ids_are_a_function_of_the_path() {
        let device = Device::flex();
        let (one, other) = (stable_param_ids(two(&device)), stable_param_ids(two(&device)));
        assert_eq!(one.a.weight.id, other.a.weight.id);
        assert_ne!(one.a.weight.id, one.b.weight.id);
    }

    #[test]
    fn warm_up_then_cosine_to_zero() {
        let o = Optimization {
            steps: 10,
            batch: 1,
            accumulation: 1,
            warmup: 2,
            schedule: ScheduleKind::Cosine,
            weight_decay: 0.0,
            clip_norm: 0.0,
        };
        assert_eq!(schedule_factor(&o, 0), 0.5);
        assert_eq!(schedule_factor(&o, 1), 1.0);
        assert_eq!(schedule_factor(&o, 2), 1.0);
        assert!(schedule_factor(&o, 9) < 0.05);
        let constant = Optimization { schedule: ScheduleKind::Constant, ..o };
        assert_eq!(schedule_factor(&constant, 9), 1.0);
    }
}
