//! Anchor-guided visual pruning (paper Eq. 5): learned queries conditioned on the
//! anchor cross-attend to one camera's tokens; `MLP_coord` maps the summary to `K`
//! coordinates in `[0, 1]²`; bilinear sampling on the token grid keeps `K` tokens
//! per camera, which `W_v` projects to the backbone width.
//!
//! Coordinates are `(x, y)` = (column, row) with `0` and `1` at the centres of the
//! first and last grid cells (`align_corners`), clamped to the border.
//!
//! Shape legend: `b` batch, `c` cameras, `n = g²` tokens, `d_v` vision width,
//! `q` queries, `w` coordinate width, `K` kept tokens, `d` backbone width.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::activation::sigmoid;
use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
use burn::tensor::{Device, Tensor};

use crate::layers::{GeluMlp, GeluMlpConfig, merge_heads, scaled_dot_product, split_heads};

/// Configuration of [`Pruning`].
#[derive(Config, Debug, PartialEq)]
pub struct PruningConfig {
    /// Anchor width `d`.
    pub d_anchor: usize,
    /// Vision token width `d_v`.
    pub d_vision: usize,
    /// Output width after `W_v` (the backbone width `d`).
    pub d_model: usize,
    /// Side `g` of the token grid.
    pub grid_side: usize,
    /// Tokens kept per camera `K`. Default: 32 (paper).
    #[config(default = 32)]
    pub tokens: usize,
    /// Learned queries of the coordinate context. Default: 4 (paper).
    #[config(default = 4)]
    pub queries: usize,
    /// Width of the coordinate context. Default: 512 (paper).
    #[config(default = 512)]
    pub width: usize,
    /// Cross-attention heads. Default: 8.
    #[config(default = 8)]
    pub num_heads: usize,
}

/// Coordinate prediction, sampling and projection.
#[derive(Module, Debug)]
pub struct Pruning {
    /// Learned queries `[q, w]`.
    pub queries: Param<Tensor<2>>,
    /// Anchor conditioning added to every query: `[d → w]`.
    pub anchor_proj: Linear,
    /// Query projection `[w → w]`.
    pub q_proj: Linear,
    /// Key projection `[d_v → w]`.
    pub k_proj: Linear,
    /// Value projection `[d_v → w]`.
    pub v_proj: Linear,
    /// Output projection `[w → w]`.
    pub out_proj: Linear,
    /// `MLP_coord`: `[q·w → w → 2K]`, squashed by a sigmoid into `[0, 1]`.
    pub coord_mlp: GeluMlp,
    /// `W_v`: `[d_v → d]`.
    pub w_v: Linear,
    /// Cross-attention heads.
    pub num_heads: usize,
    /// Grid side `g`.
    pub grid_side: usize,
}

impl PruningConfig {
    /// Builds the module with burn's default initialisation.
    pub fn init(&self, device: &Device) -> Pruning {
        assert!(self.width % self.num_heads == 0, "coordinate width must split into heads");
        let w = self.width;
        Pruning {
            queries: Initializer::Normal { mean: 0.0, std: 0.02 }.init([self.queries, w], device),
            anchor_proj: LinearConfig::new(self.d_anchor, w).init(device),
            q_proj: LinearConfig::new(w, w).init(device),
            k_proj: LinearConfig::new(self.d_vision, w).init(device),
            v_proj: LinearConfig::new(self.d_vision, w).init(device),
            out_proj: LinearConfig::new(w, w).init(device),
            coord_mlp: lattice_start(
                GeluMlpConfig::new(self.queries * w, w, 2 * self.tokens).init(device),
                self.tokens,
            ),
            w_v: LinearConfig::new(self.d_vision, self.d_model).init(device),
            num_heads: self.num_heads,
            grid_side: self.grid_side,
        }
    }
}

/// How far the coordinate head's output weights are scaled down at initialisation: the
/// summary still moves the points, but they start on their lattice cells.
const COORDINATE_START_SCALE: f32 = 0.1;

/// The `K` points of the smallest square lattice that holds them, row by row, each at
/// the centre of its cell: `(x, y)` in `(0, 1)²`.
pub fn lattice(points: usize) -> Vec<[f32; 2]> {
    let side = (1..).find(|s| s * s >= points).expect("a side exists");
    (0..points)
        .map(|i| {
            let (row, column) = (i / side, i % side);
            [(column as f32 + 0.5) / side as f32, (row as f32 + 0.5) / side as f32]
        })
        .collect()
}

/// Starts `MLP_coord` on a lattice over the whole grid: its bias is the logit of the
/// lattice and its weights are scaled down. With burn's default initialisation every
/// point starts in `[0.47, 0.53]²`, all `K` samples blend the centre cells, and the
/// coordinate rate moves them little in a short schedule, while the objects and places
/// a command names are anywhere in the frame.
fn lattice_start(mut mlp: GeluMlp, points: usize) -> GeluMlp {
    let device = mlp.fc2.weight.device();
    let logits: Vec<f32> = lattice(points).into_iter().flatten().map(|p| (p / (1.0 - p)).ln()).collect();
    let bias = Tensor::<1>::from_data(burn::tensor::TensorData::new(logits, [2 * points]), &device);
    // Fresh leaves: a scaled copy that stayed in the graph would be consumed by the first
    // backward pass.
    let weight = mlp.fc2.weight.val();
    let shape = weight.dims();
    let scaled: Vec<f32> = weight
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 weights")
        .into_iter()
        .map(|w| w * COORDINATE_START_SCALE)
        .collect();
    let weight = Tensor::<2>::from_data(burn::tensor::TensorData::new(scaled, shape), &device);
    mlp.fc2.weight = Param::from_tensor(weight);
    mlp.fc2.bias = Some(Param::from_tensor(bias));
    mlp
}

/// Pruned tokens and where they were sampled.
#[derive(Debug)]
pub struct Pruned {
    /// Projected tokens of every camera in camera order: `[b, c·K, d]`.
    pub tokens: Tensor<3>,
    /// Sampling coordinates `[b, c, K, 2]` in `[0, 1]`, `(x, y)`.
    pub coordinates: Tensor<4>,
}

impl Pruning {
    /// Predicts `K` sampling coordinates per camera.
    ///
    /// # Shapes
    /// - `anchor`: `[b, d]`; `visual`: `[b, c, n, d_v]`
    /// - output: `[b, c, K, 2]`
    pub fn coordinates(&self, anchor: Tensor<2>, visual: Tensor<4>) -> Tensor<4> {
        let [b, c, n, d_v] = visual.dims();
        let [q, w] = self.queries.dims();
        let heads = self.num_heads;
        let head_dim = w / heads;
        let conditioned =
            self.queries.val().unsqueeze::<3>() + self.anchor_proj.forward(anchor).unsqueeze_dim(1); // [b, q, w]
        let conditioned = conditioned.unsqueeze_dim::<4>(1).expand([b, c, q, w]).reshape([b * c, q, w]);
        let visual = visual.reshape([b * c, n, d_v]);
        let queries = split_heads(self.q_proj.forward(conditioned), heads); // [b·c, heads, q, head_dim]
        let keys = split_heads(self.k_proj.forward(visual.clone()), heads); // [b·c, heads, n, head_dim]
        let values = split_heads(self.v_proj.forward(visual), heads);
        let summary = scaled_dot_product(queries, keys, values, None, (head_dim as f64).powf(-0.5));
        let summary = self.out_proj.forward(merge_heads(summary)); // [b·c, q, w]
        let raw = self.coord_mlp.forward(summary.reshape([b * c, q * w])); // [b·c, 2K]
        let kept = raw.dims()[1] / 2;
        sigmoid(raw).reshape([b, c, kept, 2])
    }

    /// Bilinear samples of the token grid at `coordinates`; differentiable in both inputs.
    ///
    /// # Shapes
    /// - `visual`: `[b, c, n, d_v]`; `coordinates`: `[b, c, K, 2]` in `[0, 1]`
    /// - output: `[b, c, K, d_v]`
    pub fn sample(&self, visual: Tensor<4>, coordinates: Tensor<4>) -> Tensor<4> {
        let [b, c, n, d_v] = visual.dims();
        let kept = coordinates.dims()[2];
        let g = self.grid_side;
        assert_eq!(g * g, n, "{n} visual tokens do not form a {g}×{g} grid");
        let grid_image = visual.reshape([b * c, n, d_v]).swap_dims(1, 2).reshape([b * c, d_v, g, g]);
        let grid = coordinates.reshape([b * c, 1, kept, 2]) * 2.0 - 1.0; // [b·c, 1, K, 2] in [-1, 1]
        let options = GridSampleOptions {
            mode: InterpolateMode::Bilinear,
            padding_mode: GridSamplePaddingMode::Border,
            align_corners: true,
        };
        let sampled = grid_image.grid_sample_2d(grid, options); // [b·c, d_v, 1, K]
        sampled.reshape([b * c, d_v, kept]).swap_dims(1, 2).reshape([b, c, kept, d_v])
    }

    /// Coordinates, samples and `W_v`.
    ///
    /// # Shapes
    /// - `anchor`: `[b, d]`; `visual`: `[b, c, n, d_v]`
    /// - output: see [`Pruned`]
    pub fn forward(&self, anchor: Tensor<2>, visual: Tensor<4>) -> Pruned {
        let coordinates = self.coordinates(anchor, visual.clone());
        let sampled = self.sample(visual, coordinates.clone()); // [b, c, K, d_v]
        let [b, c, kept, d_v] = sampled.dims();
        let tokens = self.w_v.forward(sampled.reshape([b, c * kept, d_v])); // [b, c·K, d]
        Pruned { tokens, coordinates }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{device, random, values};
    use burn::tensor::TensorData;

    fn module(device: &Device) -> Pruning {
        PruningConfig::new(8, 6, 10, 3)
            .with_tokens(2)
            .with_queries(2)
            .with_width(8)
            .with_num_heads(2)
            .init(device)
    }

    #[test]
    fn sampling_at_a_cell_centre_returns_that_token() {
        let device = device();
        let pruning = module(&device);
        let visual = random([1, 1, 9, 6], 7, &device);
        // Cell (row 2, column 1) of a 3×3 grid is token 7; centres sit at 0, 0.5, 1.
        let at = Tensor::<4>::from_data(TensorData::new(vec![0.5f32, 1.0, 0.0, 0.0], [1, 1, 2, 2]), &device);
        let sampled = pruning.sample(visual.clone(), at);
        crate::testing::assert_close(&sampled.clone().narrow(2, 0, 1), &visual.clone().narrow(2, 7, 1), 1e-6);
        crate::testing::assert_close(&sampled.narrow(2, 1, 1), &visual.narrow(2, 0, 1), 1e-6);
    }

    /// burn differentiates `grid_sample_2d` through a decomposed default; the
    /// coordinates only learn if that gradient is right, so check it numerically.
    #[test]
    fn coordinate_gradient_matches_finite_differences() {
        let device = device();
        let pruning = module(&device);
        let visual = random([2, 2, 9, 6], 11, &device);
        let weights = random([2, 2, 2, 6], 12, &device);
        let base = values(16, 13).into_iter().map(|v| 0.2 + 0.3 * (v + 1.0)).collect::<Vec<_>>(); // inside (0.2, 0.8)
        let objective = |coords: Vec<f32>, grad: bool| {
            let coords = Tensor::<4>::from_data(TensorData::new(coords, [2, 2, 2, 2]), &device);
            let coords = if grad { coords.require_grad() } else { coords };
            let loss = (pruning.sample(visual.clone(), coords.clone()) * weights.clone()).sum();
            (loss, coords)
        };
        let (loss, coords) = objective(base.clone(), true);
        let grads = loss.backward();
        let analytic = coords.grad(&grads).expect("coordinates receive a gradient");
        let analytic = analytic.into_data().try_to_vec::<f32>().unwrap();
        let eps = 1e-3f32;
        for i in 0..base.len() {
            let mut plus = base.clone();
            plus[i] += eps;
            let mut minus = base.clone();
            minus[i] -= eps;
            let f = |c| objective(c, false).0.into_scalar::<f32>();
            let numeric = (f(plus) - f(minus)) / (2.0 * eps);
            assert!(
                (numeric - analytic[i]).abs() < 2e-2 * (1.0 + numeric.abs()),
                "coordinate {i}: finite difference {numeric}, autodiff {}",
                analytic[i]
            );
        }
        assert!(analytic.iter().any(|g| g.abs() > 1e-3), "gradient must not vanish");
    }

    #[test]
    fn fresh_coordinates_cover_the_grid() {
        let device = device();
        let pruning = PruningConfig::new(8, 6, 10, 3)
            .with_tokens(8)
            .with_queries(2)
            .with_width(8)
            .with_num_heads(2)
            .init(&device);
        let coords = pruning.coordinates(random([3, 8], 31, &device), random([3, 2, 9, 6], 32, &device));
        let coords = coords.into_data().try_to_vec::<f32>().unwrap();
        let (mut low, mut high) = ([1.0f32; 2], [0.0f32; 2]);
        for point in coords.chunks(2) {
            for axis in 0..2 {
                low[axis] = low[axis].min(point[axis]);
                high[axis] = high[axis].max(point[axis]);
            }
        }
        // A 3×3 lattice puts its outer cells' centres at 1/6 and 5/6.
        for axis in 0..2 {
            assert!(
                low[axis] < 0.25 && high[axis] > 0.75,
                "axis {axis} spans only [{}, {}]",
                low[axis],
                high[axis]
            );
        }
        assert_eq!(lattice(8)[7], [0.5, 5.0 / 6.0]);
    }

    /// The lattice start must leave leaf parameters: two optimisation steps' worth of
    /// backward passes on one module.
    #[test]
    fn the_coordinate_head_takes_repeated_backward_passes() {
        let device = device();
        let pruning = module(&device);
        for seed in 0..2 {
            let out =
                pruning.forward(random([2, 8], 40 + seed, &device), random([2, 2, 9, 6], 50 + seed, &device));
            let grads = out.tokens.sum().backward();
            assert!(pruning.coord_mlp.fc2.weight.grad(&grads).is_some(), "pass {seed}");
        }
    }

    #[test]
    fn gradient_reaches_the_coordinate_head() {
        let device = device();
        let pruning = module(&device);
        let anchor = random([2, 8], 21, &device);
        let visual = random([2, 2, 9, 6], 22, &device);
        let out = pruning.forward(anchor, visual);
        let grads = out.tokens.sum().backward();
        let grad = pruning.coord_mlp.fc2.weight.grad(&grads).expect("MLP_coord gets a gradient");
        assert!(grad.abs().sum().into_scalar::<f32>() > 0.0);
    }
}
