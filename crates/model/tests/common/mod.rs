//! Helpers shared by the model's integration tests.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use sparkvla_model::ModelPreset;

/// The mini preset of `configs/mini.toml`.
pub fn preset() -> ModelPreset {
    ModelPreset::from_file(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml")).unwrap()
}

/// A deterministic tensor of values in `[-1, 1)` drawn from `seed`.
pub fn uniform<const D: usize>(shape: [usize; D], seed: u64, device: &Device) -> Tensor<D> {
    let count: usize = shape.iter().product();
    let mut state = seed;
    let values = (0..count)
        .map(|_| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}
