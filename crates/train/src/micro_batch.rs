//! A micro-batch's loss and gradients, computed in parts at once on the CPU's cores.
//!
//! burn's CPU backend (`flex`) spreads an operation over several cores only above about
//! 256 K elements, so most of the mini preset's operations (a few thousand to tens of
//! thousands of elements) run on one core and leave the others idle. Splitting the
//! micro-batch into one part per core and running the parts' forward and backward
//! passes on threads of their own keeps every core busy. Each part's loss is weighted by its
//! share of the samples, so the summed gradient is the whole micro-batch's wherever the
//! loss is a mean over samples (as accumulated micro-batches are). The parts' gradients
//! are added in part order, so a run stays reproducible whatever the threads' timing.

use std::ops::Range;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use sparkvla_model::device::DeviceKind;

use crate::optim::add_grads;

/// The loss of one micro-batch (or one part of it) and the numbers logged with it.
#[derive(Debug)]
pub struct StepLoss {
    /// The loss to differentiate: `[1]`.
    pub total: Tensor<1>,
    /// Logged parts, each `[1]`: `rank`, `stop`, `token_accuracy`.
    pub parts: Vec<(&'static str, Tensor<1>)>,
}

/// The gradients of a micro-batch with the values of its loss, each the share-weighted
/// mean over the parts.
#[derive(Debug)]
pub struct MicroBatchGradients {
    /// Gradients of `scale × loss`.
    pub grads: GradientsParams,
    /// The loss (unscaled).
    pub loss: f64,
    /// The logged parts of the loss, in the order the loss function names them.
    pub parts: Vec<(&'static str, f64)>,
}

/// How many parts a micro-batch of `samples` is split into on `device` for the setting
/// `train.micro_batch_parts`: 0 means one per core (rayon's thread count) on `flex` and one elsewhere
/// (libtorch and CUDA spread each operation themselves); never more than the samples.
pub fn parts(setting: usize, device: DeviceKind, samples: usize) -> usize {
    let wanted = match (setting, device) {
        (0, DeviceKind::Flex) => rayon::current_num_threads(),
        (0, _) => 1,
        (n, _) => n,
    };
    wanted.clamp(1, samples.max(1))
}

/// Contiguous ranges splitting `0..samples` into `parts` runs whose lengths differ by at
/// most one.
pub fn ranges(samples: usize, parts: usize) -> Vec<Range<usize>> {
    let parts = parts.clamp(1, samples.max(1));
    let (base, extra) = (samples / parts, samples % parts);
    let mut start = 0;
    (0..parts)
        .map(|i| {
            let len = base + usize::from(i < extra);
            let range = start..start + len;
            start += len;
            range
        })
        .collect()
}

/// A copy of `model` whose trainable weights are autodiff leaves of their own (same data,
/// same ids). Parts sharing leaves would join one autodiff graph, and burn takes that
/// graph's lock and its graph registry's lock in opposite orders when one part registers an
/// operation while another finishes its backward pass: the two parts deadlock.
fn part_copy<M: Module>(model: &M) -> M {
    match model.devices().first() {
        Some(device) => model.clone().fork(device),
        None => model.clone(),
    }
}

/// Runs `loss` on each of `parts` ranges of `0..samples` at once, each on a thread of its
/// own (one model copy per part; the copies share their weights), differentiates each part's loss times
/// `scale ×` its share of the samples, and adds the gradients in part order.
pub fn gradients<M, E>(
    model: &M,
    samples: usize,
    parts: usize,
    scale: f64,
    loss: impl Fn(&M, Range<usize>) -> Result<StepLoss, E> + Sync,
) -> Result<MicroBatchGradients, E>
where
    M: Module + Send,
    E: Send,
{
    let one = |model: &M, range: Range<usize>| -> Result<MicroBatchGradients, E> {
        let share = range.len() as f64 / samples.max(1) as f64;
        let part = loss(model, range)?;
        let mut values = vec![part.total.clone()];
        values.extend(part.parts.iter().map(|(_, t)| t.clone()));
        let grads = GradientsParams::from_grads(part.total.mul_scalar(scale * share).backward(), model);
        // One transfer per part for every logged number.
        let values: Vec<f32> =
            Tensor::cat(values, 0).into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 losses");
        let weighted = |i: usize| f64::from(values[i]) * share;
        Ok(MicroBatchGradients {
            grads,
            loss: weighted(0),
            parts: part.parts.iter().enumerate().map(|(i, &(name, _))| (name, weighted(i + 1))).collect(),
        })
    };
    let ranges = ranges(samples, parts);
    let results: Vec<_> = if ranges.len() == 1 {
        vec![one(model, ranges[0].clone())]
    } else {
        // Threads of their own, not rayon's: a part holds its autodiff graph's lock through its
        // backward pass, and a rayon worker waiting inside an operation of that pass may
        // steal another part's task, which would then run on the thread that holds the lock.
        std::thread::scope(|scope| {
            let one = &one;
            let handles: Vec<_> = ranges
                .into_iter()
                .map(|range| {
                    let copy = part_copy(model);
                    scope.spawn(move || one(&copy, range))
                })
                .collect();
            handles
                .into_iter()
                .map(|handle| handle.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)))
                .collect()
        })
    };
    let mut results = results.into_iter();
    let mut sum = results.next().expect("at least one part")?;
    for part in results {
        let part = part?;
        add_grads(model, &mut sum.grads, part.grads);
        sum.loss += part.loss;
        for ((_, total), (_, value)) in sum.parts.iter_mut().zip(part.parts) {
            *total += value;
        }
    }
    Ok(sum)
}

#[cfg(test)]
mod tests {
    use burn::module::Param;
    use burn::tensor::{Device, TensorData};

    use super::*;

    #[derive(Module, Debug)]
    struct Affine {
        weight: Param<Tensor<2>>,
    }

    fn model(device: &Device) -> Affine {
        let weight = Tensor::from_data(TensorData::new(vec![0.5f32, -1.0, 2.0, 0.25], [2, 2]), device);
        Affine { weight: Param::from_tensor(weight) }
    }

    fn inputs(device: &Device) -> Tensor<2> {
        let values: Vec<f32> = (0..14).map(|i| (i as f32 * 0.37).sin()).collect();
        Tensor::from_data(TensorData::new(values, [7, 2]), device)
    }

    /// Mean over rows of (x W)², a loss that is a mean over samples.
    fn loss(model: &Affine, x: &Tensor<2>, range: Range<usize>) -> Result<StepLoss, ()> {
        let y = x.clone().slice([range, 0..2]).matmul(model.weight.val());
        let total = y.clone().square().sum_dim(1).mean();
        Ok(StepLoss { total, parts: vec![("first", y.slice([0..1, 0..1]).reshape([1]))] })
    }

    fn grad_values(model: &Affine, grads: &GradientsParams) -> Vec<f32> {
        grads.get::<2>(model.weight.id).expect("a gradient").into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn ranges_cover_the_samples_in_near_equal_runs() {
        assert_eq!(ranges(7, 3), vec![0..3, 3..5, 5..7]);
        assert_eq!(ranges(2, 4), vec![0..1, 1..2]);
        assert_eq!(ranges(5, 1), vec![0..5]);
        assert_eq!(ranges(0, 2), vec![0..0]);
    }

    #[test]
    fn parts_default_to_the_cores_on_flex_and_one_elsewhere() {
        assert_eq!(parts(0, DeviceKind::Flex, 64), rayon::current_num_threads().min(64));
        assert_eq!(parts(0, DeviceKind::Cuda(0), 64), 1);
        assert_eq!(parts(3, DeviceKind::Cuda(0), 64), 3);
        assert_eq!(parts(8, DeviceKind::Flex, 2), 2);
    }

    #[test]
    fn the_parts_give_the_whole_micro_batch_gradient_and_loss() {
        let device = Device::flex().autodiff();
        let model = model(&device);
        let x = inputs(&device);
        let whole = gradients(&model, 7, 1, 0.5, |m, r| loss(m, &x, r)).unwrap();
        let split = gradients(&model, 7, 3, 0.5, |m, r| loss(m, &x, r)).unwrap();
        let (a, b) = (grad_values(&model, &whole.grads), grad_values(&model, &split.grads));
        for (a, b) in a.iter().zip(&b) {
            assert!((a - b).abs() <= 1e-6 * a.abs().max(1.0), "{a} against {b}");
        }
        assert!((whole.loss - split.loss).abs() < 1e-6, "{} against {}", whole.loss, split.loss);
        assert_eq!(split.parts.len(), 1);
        assert_eq!(split.parts[0].0, "first");
        // Halving the scale halves the gradient, not the logged loss.
        let full = gradients(&model, 7, 3, 1.0, |m, r| loss(m, &x, r)).unwrap();
        let c = grad_values(&model, &full.grads);
        assert!((c[0] - 2.0 * b[0]).abs() <= 1e-6 * c[0].abs().max(1.0));
        assert_eq!(full.loss, split.loss);
    }

    #[test]
    fn a_parts_copy_differentiates_into_leaves_of_its_own() {
        let device = Device::flex().autodiff();
        let model = model(&device);
        let copy = part_copy(&model);
        assert_eq!(copy.weight.id, model.weight.id);
        let backward = || loss(&copy, &inputs(&device), 0..7).unwrap().total.backward();
        // The gradient reaches the copy's weight and not the original's, which another part
        // may be differentiating at the same time.
        assert!(GradientsParams::from_grads(backward(), &copy).get::<2>(copy.weight.id).is_some());
        assert!(GradientsParams::from_grads(backward(), &model).get::<2>(model.weight.id).is_none());
    }

    #[test]
    fn an_error_in_any_part_is_returned() {
        let device = Device::flex().autodiff();
        let model = model(&device);
        let x = inputs(&device);
        let failed = gradients(&model, 7, 3, 1.0, |m, r| {
            if r.start == 3 { Err(r.start) } else { loss(m, &x, r).map_err(|_| 0) }
        });
        assert_eq!(failed.err(), Some(3));
    }
}
