//! High-level hidden feature (paper Eq. 6): `X_t = [V̄^(1..C); MLP_s(s_t); Embed(c_k)]`
//! through the backbone's first `ℓ_m` layers, read at the last command token.
//!
//! The whole of `X_t` is one bidirectional prefix: it is an encoding pass, and
//! every token should see the command. Padding after short commands is hidden.
//! Built by [`crate::Selector::from_planner`], the layers are the planner's own
//! (the tensors are shared, not copied); LoRA attaches to this copy only, so the
//! planner keeps generating with its weights.
//!
//! Shape legend: `b` batch, `c·K` pruned visual tokens, `L` command tokens,
//! `d_s` state width, `d` backbone width.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::backbone::{Backbone, BackboneConfig, BackboneInput};
use crate::layers::{GeluMlp, GeluMlpConfig, prefix_lm_mask};

/// Configuration of [`Context`].
#[derive(Config, Debug, PartialEq)]
pub struct ContextConfig {
    /// The backbone whose first layers encode the context.
    pub backbone: BackboneConfig,
    /// Layers `ℓ_m`. Default: 8 (paper).
    #[config(default = 8)]
    pub layers: usize,
    /// State width `d_s`.
    pub state_dim: usize,
}

/// `MLP_s` and the shallow backbone pass.
#[derive(Module, Debug)]
pub struct Context {
    /// Embedding and layers `1..ℓ_m` (the final norm is carried but unused).
    pub backbone: Backbone,
    /// `MLP_s`: `[d_s → d → d]`.
    pub state_mlp: GeluMlp,
}

impl ContextConfig {
    /// Builds the module; the backbone weights are normally taken from the planner.
    pub fn init(&self, device: &Device) -> Context {
        let d = self.backbone.hidden_size;
        Context {
            backbone: self.backbone.init_layers(self.layers, device),
            state_mlp: GeluMlpConfig::new(self.state_dim, d, d).init(device),
        }
    }
}

/// Tokenised commands, right-padded.
#[derive(Clone, Debug)]
pub struct Commands {
    /// `[b, L]` token ids (padding may be any id).
    pub ids: Tensor<2, Int>,
    /// Real tokens per row, each in `1..=L`.
    pub lengths: Vec<usize>,
}

impl Commands {
    /// Pads `commands` with `pad` to the longest one.
    pub fn from_ids(commands: &[Vec<u32>], pad: u32, device: &Device) -> Self {
        let longest = commands.iter().map(Vec::len).max().unwrap_or(0).max(1);
        let mut ids = Vec::with_capacity(commands.len() * longest);
        for command in commands {
            assert!(!command.is_empty(), "a command needs at least one token");
            ids.extend(command.iter().map(|&t| t as i64));
            ids.extend(std::iter::repeat_n(pad as i64, longest - command.len()));
        }
        Self {
            ids: Tensor::from_data(TensorData::new(ids, [commands.len(), longest]), device),
            lengths: commands.iter().map(Vec::len).collect(),
        }
    }
}

impl Context {
    /// Computes `m_t`.
    ///
    /// # Shapes
    /// - `visual`: `[b, c·K, d]` pruned and projected tokens
    /// - `state`: `[b, d_s]` normalised proprioception
    /// - `commands.ids`: `[b, L]`
    /// - output: `[b, d]`
    pub fn forward(&self, visual: Tensor<3>, state: Tensor<2>, commands: &Commands) -> Tensor<2> {
        let [b, visual_tokens, d] = visual.dims();
        let longest = commands.ids.dims()[1];
        assert_eq!(commands.lengths.len(), b, "one command length per batch row");
        assert!(
            commands.lengths.iter().all(|len| (1..=longest).contains(len)),
            "command lengths must be in 1..={longest}"
        );
        let device = visual.device();
        let state = self.state_mlp.forward(state).unsqueeze_dim::<3>(1); // [b, 1, d]
        let command = self.backbone.embed(commands.ids.clone()); // [b, L, d]
        let x = Tensor::cat(vec![visual, state, command], 1); // [b, c·K + 1 + L, d]
        let seq = visual_tokens + 1 + longest;
        let lengths: Vec<usize> = commands.lengths.iter().map(|len| visual_tokens + 1 + len).collect();
        let blocked = prefix_lm_mask(&lengths, &lengths, seq, &device);
        let out = self.backbone.forward(BackboneInput::new(x).blocked(blocked)).last; // [b, seq, d]
        let last: Vec<i64> = lengths.iter().map(|&len| len as i64 - 1).collect();
        let last = Tensor::<1, Int>::from_data(TensorData::new(last, [b]), &device);
        out.gather(1, last.reshape([b, 1, 1]).expand([b, 1, d])).reshape([b, d])
    }
}
