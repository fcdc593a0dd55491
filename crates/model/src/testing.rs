//! Helpers for the unit tests: a plain-CPU autodiff device, seeded tensors and
//! tolerance checks that print the worst element.

use burn::tensor::{Device, Tensor, TensorData};

/// burn's flex CPU backend with autodiff, so tests can take gradients.
pub fn device() -> Device {
    Device::flex().autodiff()
}

/// Values in `[-1, 1)` from a seeded splitmix64 stream, independent of burn's RNG.
pub fn values(count: usize, seed: u64) -> Vec<f32> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
    (0..count)
        .map(|_| {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// A tensor of [`values`].
pub fn random<const D: usize>(shape: [usize; D], seed: u64, device: &Device) -> Tensor<D> {
    let count = shape.iter().product();
    Tensor::from_data(TensorData::new(values(count, seed), shape), device)
}

/// Largest absolute element-wise difference.
pub fn max_abs_diff<const D: usize>(a: &Tensor<D>, b: &Tensor<D>) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let a = a.to_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data");
    let b = b.to_data().convert::<f32>().try_to_vec::<f32>().expect("f32 data");
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Panics with the worst difference when `a` and `b` differ by more than `tolerance`.
pub fn assert_close<const D: usize>(a: &Tensor<D>, b: &Tensor<D>, tolerance: f32) {
    let diff = max_abs_diff(a, b);
    assert!(diff <= tolerance, "tensors differ by {diff} (tolerance {tolerance})");
}
