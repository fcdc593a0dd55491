//! The loss against the literal Algorithm 3 loop in PyTorch (float64), with its
//! gradient; overflow at |s| = 100; invalid candidates and the normalisers.
//! Goldens: `tests/goldens/loss.safetensors` from `scripts/make_loss_goldens.py`.

use std::path::Path;

use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};
use sparkvla_train::loss::{SelectorTargets, selector_loss, stop_head_loss};

struct Golden(Vec<u8>);

impl Golden {
    fn open() -> Self {
        Self(
            std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/goldens/loss.safetensors"))
                .unwrap(),
        )
    }

    fn raw(&self, key: &str) -> (Vec<usize>, Dtype, Vec<u8>) {
        let tensors = SafeTensors::deserialize(&self.0).unwrap();
        let view = tensors.tensor(key).unwrap();
        (view.shape().to_vec(), view.dtype(), view.data().to_vec())
    }

    fn float<const D: usize>(&self, key: &str, device: &Device) -> Tensor<D> {
        let (shape, dtype, data) = self.raw(key);
        assert_eq!(dtype, Dtype::F32);
        let values: Vec<f32> =
            data.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    fn targets(&self, device: &Device) -> SelectorTargets {
        let (shape, _, data) = self.raw("rho");
        let rho: Vec<i64> = data.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect();
        let (_, _, valid) = self.raw("valid");
        SelectorTargets {
            rho: Tensor::<2, Int>::from_data(TensorData::new(rho, shape.clone()), device),
            valid: Tensor::<2, Bool>::from_data(
                TensorData::new(valid.iter().map(|&v| v != 0).collect(), shape),
                device,
            ),
            y_stop: self.float("y_stop", device),
            w_rank: self.float("w_rank", device),
            w_stop: self.float("w_stop", device),
        }
    }
}

fn scalar(t: Tensor<1>) -> f32 {
    t.into_scalar::<f32>()
}

#[test]
fn matches_algorithm_3_and_its_gradient() {
    let device = Device::flex().autodiff();
    let golden = Golden::open();
    let scores = golden.float::<2>("scores", &device).require_grad();
    let targets = golden.targets(&device);
    let loss = selector_loss(scores.clone(), &targets, 1.0);
    for (name, ours) in
        [("total", loss.total.clone()), ("rank", loss.rank.clone()), ("stop", loss.stop.clone())]
    {
        let reference = scalar(golden.float(name, &device));
        let ours = scalar(ours);
        assert!((ours - reference).abs() < 1e-4 * (1.0 + reference.abs()), "{name}: {ours} vs {reference}");
    }
    let half = scalar(selector_loss(scores.clone(), &targets, 0.5).total);
    let reference = scalar(golden.float("total_half", &device));
    assert!((half - reference).abs() < 1e-4 * (1.0 + reference.abs()), "λ = 0.5: {half} vs {reference}");

    let grads = loss.total.backward();
    let grad = scores.grad(&grads).unwrap();
    let diff = (grad - golden.float::<2>("grad", &device).inner()).abs().max().into_scalar::<f32>();
    assert!(diff < 1e-5, "gradient differs by {diff}");
}

#[test]
fn invalid_candidates_do_not_matter_and_huge_scores_stay_finite() {
    let device = Device::flex();
    let golden = Golden::open();
    let targets = golden.targets(&device);
    let scores = golden.float::<2>("scores", &device);
    let base = scalar(selector_loss(scores.clone(), &targets, 1.0).total);
    assert!(base.is_finite(), "row of ±100 scores overflowed");
    let moved = scores.mask_fill(targets.valid.clone().bool_not(), 1e4);
    let after = scalar(selector_loss(moved, &targets, 1.0).total);
    assert_eq!(base, after, "scores of invalid candidates changed the loss");
}

#[test]
fn weights_below_one_are_normalised_by_one() {
    // One unsuccessful sample: w_rank 0.1 over H tied prefixes → only STOP-vs-prefix pairs,
    // and max(Σ w, 1) = 1 keeps the rank term at 0.1 × the summed BCE.
    let device = Device::flex();
    let scores = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 0.0, 0.0], [1, 3]), &device);
    let targets = SelectorTargets {
        rho: Tensor::from_data(TensorData::new(vec![0i64, 1, 1], [1, 3]), &device),
        valid: Tensor::from_data(TensorData::new(vec![true, true, true], [1, 3]), &device),
        y_stop: Tensor::from_data(TensorData::new(vec![0.0f32], [1]), &device),
        w_rank: Tensor::from_data(TensorData::new(vec![0.1f32], [1]), &device),
        w_stop: Tensor::from_data(TensorData::new(vec![1.5f32], [1]), &device),
    };
    let loss = selector_loss(scores, &targets, 1.0);
    let ln2 = std::f32::consts::LN_2;
    assert!((scalar(loss.rank) - 0.1 * 2.0 * ln2).abs() < 1e-6, "two pairs at s = 0, each BCE = ln 2");
    // u = 0 − ln 2, y = 0: BCE = softplus(u) = ln(1 + 1/2).
    assert!((scalar(loss.stop) - 1.5f32.ln()).abs() < 1e-6);
}

#[test]
fn targets_stack_the_data_crates_priorities() {
    use sparkvla_data::labels::{LabelConfig, Priorities};
    let device = Device::flex();
    let config = LabelConfig::default();
    let point = sparkvla_data::labels::DecisionPoint { t: 10, episode_length: 200, tau: Some(30) };
    let labels: Vec<Priorities> =
        [0, -2].iter().map(|&delta| Priorities::assign(point, delta, &config)).collect();
    let targets = SelectorTargets::from_priorities(&labels, &device);
    assert_eq!(targets.rho.dims(), [2, config.horizon + 1]);
    let rho = targets.rho.into_data().convert::<i64>().try_to_vec::<i64>().unwrap();
    assert_eq!(rho[..config.horizon + 1].iter().map(|&r| r as u32).collect::<Vec<_>>(), labels[0].rho);
}

#[test]
fn the_stop_head_loss_reads_s0_alone() {
    // s_0 = 2 for a stop-positive sample and −1 for a negative one; the prefix scores,
    // however large, do not enter: BCE(2, 1) = softplus(−2), BCE(−1, 0) = softplus(−1).
    let device = Device::flex();
    let scores =
        Tensor::<2>::from_data(TensorData::new(vec![2.0f32, 50.0, -50.0, -1.0, 9.0, 9.0], [2, 3]), &device);
    let targets = SelectorTargets {
        rho: Tensor::from_data(TensorData::new(vec![2i64, 1, 0, 0, 2, 1], [2, 3]), &device),
        valid: Tensor::from_data(TensorData::new(vec![true; 6], [2, 3]), &device),
        y_stop: Tensor::from_data(TensorData::new(vec![1.0f32, 0.0], [2]), &device),
        w_rank: Tensor::from_data(TensorData::new(vec![1.0f32, 1.0], [2]), &device),
        w_stop: Tensor::from_data(TensorData::new(vec![3.0f32, 1.0], [2]), &device),
    };
    let loss = stop_head_loss(scores, &targets);
    let softplus = |x: f32| (1.0 + x.exp()).ln();
    let expected = (3.0 * softplus(-2.0) + softplus(-1.0)) / 4.0;
    assert!((scalar(loss.stop.clone()) - expected).abs() < 1e-6);
    assert_eq!(scalar(loss.total), scalar(loss.stop));
    assert_eq!(scalar(loss.rank), 0.0);
}
