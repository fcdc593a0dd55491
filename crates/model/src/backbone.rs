//! Gemma decoder (v1 / the PaliGemma language model), following HF `GemmaModel`.
//!
//! Key traits: token embedding scaled by √d, RMSNorm with `(1 + w)`, rotary
//! positions in the rotate-half layout, multi-query / grouped-query attention
//! scaled by `head_dim^-½`, a gelu-tanh GeGLU MLP and a final norm. Attention is
//! masked explicitly, so the same layers run a prefix-LM (bidirectional prefix,
//! causal suffix), plain causal decoding with a KV cache, or any layer range.
//!
//! Shape legend: `b` batch, `s` sequence, `d` width, `h` heads, `kv` key/value
//! heads, `hd` head width.

use std::ops::Range;

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Embedding, EmbeddingConfig, Initializer, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::layers::{
    GeGlu, GeGluConfig, GemmaRmsNorm, GemmaRmsNormConfig, Rope, merge_heads, prefix_lm_mask,
    scaled_dot_product, split_heads,
};

/// Configuration of the Gemma decoder. Defaults are Gemma-2B as used by PaliGemma and π0.5.
#[derive(Config, Debug, PartialEq)]
pub struct BackboneConfig {
    /// Vocabulary size. Default: 257,152.
    #[config(default = 257_152)]
    pub vocab_size: usize,
    /// Width `d`. Default: 2048.
    #[config(default = 2048)]
    pub hidden_size: usize,
    /// GeGLU hidden width. Default: 16,384.
    #[config(default = 16_384)]
    pub intermediate_size: usize,
    /// Decoder layers. Default: 18.
    #[config(default = 18)]
    pub num_hidden_layers: usize,
    /// Query heads. Default: 8.
    #[config(default = 8)]
    pub num_attention_heads: usize,
    /// Key/value heads (1 = multi-query). Default: 1.
    #[config(default = 1)]
    pub num_key_value_heads: usize,
    /// Head width. Default: 256.
    #[config(default = 256)]
    pub head_dim: usize,
    /// RMSNorm epsilon. Default: 1e-6.
    #[config(default = 1e-6)]
    pub rms_norm_eps: f64,
    /// Rotary base. Default: 10,000.
    #[config(default = 10_000.0)]
    pub rope_theta: f64,
}

impl BackboneConfig {
    /// Parameter count of `layers` decoder layers plus the embedding and final norm.
    pub fn num_params(&self, layers: usize) -> usize {
        let d = self.hidden_size;
        let q = d * self.num_attention_heads * self.head_dim;
        let kv = 2 * d * self.num_key_value_heads * self.head_dim;
        let layer = 2 * q + kv + 3 * d * self.intermediate_size + 2 * d;
        self.vocab_size * d + layers * layer + d
    }

    /// Builds the embedding, final norm and the first `layers` decoder layers.
    pub fn init_layers(&self, layers: usize, device: &Device) -> Backbone {
        assert!(
            layers <= self.num_hidden_layers,
            "{layers} layers requested from a {}-layer backbone",
            self.num_hidden_layers
        );
        Backbone {
            // Gemma's initializer range: a unit-variance table, scaled by √d on the way in
            // and tied to the head on the way out, starts with logits of size ~d.
            embed_tokens: EmbeddingConfig::new(self.vocab_size, self.hidden_size)
                .with_initializer(Initializer::Normal { mean: 0.0, std: 0.02 })
                .init(device),
            layers: (0..layers).map(|_| self.init_layer(device)).collect(),
            norm: GemmaRmsNormConfig::new(self.hidden_size).with_epsilon(self.rms_norm_eps).init(device),
            head_dim: self.head_dim,
            rope_theta: self.rope_theta,
        }
    }

    /// Builds the whole decoder.
    pub fn init(&self, device: &Device) -> Backbone {
        self.init_layers(self.num_hidden_layers, device)
    }

    /// Builds one decoder layer.
    pub fn init_layer(&self, device: &Device) -> DecoderLayer {
        let d = self.hidden_size;
        let linear = |i, o| LinearConfig::new(i, o).with_bias(false).init(device);
        let norm = || GemmaRmsNormConfig::new(d).with_epsilon(self.rms_norm_eps).init(device);
        DecoderLayer {
            input_layernorm: norm(),
            self_attn: DecoderAttention {
                q_proj: linear(d, self.num_attention_heads * self.head_dim),
                k_proj: linear(d, self.num_key_value_heads * self.head_dim),
                v_proj: linear(d, self.num_key_value_heads * self.head_dim),
                o_proj: linear(self.num_attention_heads * self.head_dim, d),
                num_heads: self.num_attention_heads,
                num_kv_heads: self.num_key_value_heads,
                head_dim: self.head_dim,
            },
            post_attention_layernorm: norm(),
            mlp: GeGluConfig::new(d, self.intermediate_size).init(device),
        }
    }
}

/// Self-attention with `num_kv_heads ≤ num_heads` key/value heads.
#[derive(Module, Debug)]
pub struct DecoderAttention {
    /// `[d → h·hd]`
    pub q_proj: Linear,
    /// `[d → kv·hd]`
    pub k_proj: Linear,
    /// `[d → kv·hd]`
    pub v_proj: Linear,
    /// `[h·hd → d]`
    pub o_proj: Linear,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads.
    pub num_kv_heads: usize,
    /// Head width.
    pub head_dim: usize,
}

/// One pre-norm decoder layer.
#[derive(Module, Debug)]
pub struct DecoderLayer {
    /// Norm before attention.
    pub input_layernorm: GemmaRmsNorm,
    /// Self-attention.
    pub self_attn: DecoderAttention,
    /// Norm before the MLP.
    pub post_attention_layernorm: GemmaRmsNorm,
    /// GeGLU MLP.
    pub mlp: GeGlu,
}

/// Cached keys and values of one layer, after the rotary embedding.
#[derive(Clone, Debug)]
struct LayerCache {
    key: Tensor<4>,   // [b, kv, s_cached, hd]
    value: Tensor<4>, // [b, kv, s_cached, hd]
}

/// Keys and values of every layer seen so far, for incremental decoding.
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    layers: Vec<Option<LayerCache>>,
}

impl KvCache {
    /// Tokens cached so far.
    pub fn len(&self) -> usize {
        self.layers.iter().flatten().next().map_or(0, |cache| cache.key.dims()[2])
    }

    /// Whether nothing is cached yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Position and mask information shared by every layer of one forward pass.
#[derive(Clone, Debug)]
pub struct LayerContext {
    cos: Tensor<4>,
    sin: Tensor<4>,
    blocked: Option<Tensor<4, Bool>>,
}

impl DecoderAttention {
    /// # Shapes
    /// - `x`: `[b, s, d]`; with a cache of `c` tokens, `blocked` is `[b, 1, s, c + s]`
    /// - output: `[b, s, d]`
    fn forward(
        &self,
        x: Tensor<3>,
        context: &LayerContext,
        cache: Option<&mut Option<LayerCache>>,
    ) -> Tensor<3> {
        let q = split_heads(self.q_proj.forward(x.clone()), self.num_heads); // [b, h, s, hd]
        let k = split_heads(self.k_proj.forward(x.clone()), self.num_kv_heads); // [b, kv, s, hd]
        let v = split_heads(self.v_proj.forward(x), self.num_kv_heads);
        let q = Rope::apply(q, &context.cos, &context.sin);
        let mut k = Rope::apply(k, &context.cos, &context.sin);
        let mut v = v;
        if let Some(slot) = cache {
            if let Some(previous) = slot.take() {
                k = Tensor::cat(vec![previous.key, k], 2); // [b, kv, c + s, hd]
                v = Tensor::cat(vec![previous.value, v], 2);
            }
            *slot = Some(LayerCache { key: k.clone(), value: v.clone() });
        }
        let scale = (self.head_dim as f64).powf(-0.5);
        let out = scaled_dot_product(q, k, v, context.blocked.clone(), scale); // [b, h, s, hd]
        self.o_proj.forward(merge_heads(out))
    }
}

impl DecoderLayer {
    /// # Shapes
    /// - `x`: `[b, s, d]` → `[b, s, d]`
    pub fn forward(&self, x: Tensor<3>, context: &LayerContext) -> Tensor<3> {
        self.forward_cached(x, context, None)
    }

    fn forward_cached(
        &self,
        x: Tensor<3>,
        context: &LayerContext,
        cache: Option<&mut Option<LayerCache>>,
    ) -> Tensor<3> {
        let x = x.clone() + self.self_attn.forward(self.input_layernorm.forward(x), context, cache);
        x.clone() + self.mlp.forward(self.post_attention_layernorm.forward(x))
    }
}

/// The Gemma decoder: embedding, a stack of layers and the final norm.
#[derive(Module, Debug)]
pub struct Backbone {
    /// `[vocab, d]`; also the tied LM head.
    pub embed_tokens: Embedding,
    /// Decoder layers in order (possibly only the first few of the checkpoint's).
    pub layers: Vec<DecoderLayer>,
    /// Final RMSNorm.
    pub norm: GemmaRmsNorm,
    /// Head width, for the rotary tables.
    pub head_dim: usize,
    /// Rotary base.
    pub rope_theta: f64,
}

/// How [`Backbone::generate_greedy`] runs.
#[derive(Clone, Debug)]
pub struct GenerationOptions {
    /// Rotary position of the first prompt token (PaliGemma: 1, Gemma: 0).
    pub first_position: usize,
    /// Whether the prompt is a bidirectional prefix (PaliGemma) or causal (Gemma).
    pub bidirectional_prompt: bool,
    /// Stop after this token (it is included in the output).
    pub eos: Option<u32>,
    /// Most tokens to generate.
    pub max_tokens: usize,
}

/// Generated tokens and the state the anchor is made from.
#[derive(Clone, Debug)]
pub struct Generation {
    /// Generated ids, ending with the end-of-sequence id unless the length cap hit.
    pub tokens: Vec<u32>,
    /// Input of the last layer (output of the penultimate) at the last generated
    /// token, with the prompt and the whole generation in view: `[1, d]`.
    pub penultimate: Tensor<2>,
}

/// What a forward pass returns.
#[derive(Debug)]
pub struct BackboneOutput {
    /// The input of every layer that ran, then the last layer's output before the
    /// final norm: `layers + 1` tensors `[b, s, d]` (only when requested).
    pub hidden_states: Vec<Tensor<3>>,
    /// Output of the last layer that ran, before the final norm: `[b, s, d]`.
    pub last: Tensor<3>,
}

/// Inputs of [`Backbone::forward`].
#[derive(Debug)]
pub struct BackboneInput {
    embeds: Tensor<3>,
    first_position: usize,
    blocked: Option<Tensor<4, Bool>>,
    layers: Option<Range<usize>>,
    keep_hidden_states: bool,
}

impl BackboneInput {
    /// Already-embedded inputs `[b, s, d]` (use [`Backbone::embed`] for tokens).
    pub fn new(embeds: Tensor<3>) -> Self {
        Self { embeds, first_position: 0, blocked: None, layers: None, keep_hidden_states: false }
    }

    /// Rotary position of the first token. Default: 0; PaliGemma counts from 1.
    pub fn first_position(mut self, position: usize) -> Self {
        self.first_position = position;
        self
    }

    /// Attention mask `[b, 1, s, keys]`, `true` hiding a key. Default: none (full attention).
    pub fn blocked(mut self, blocked: Tensor<4, Bool>) -> Self {
        self.blocked = Some(blocked);
        self
    }

    /// Run only these layers. Default: all loaded layers.
    pub fn layers(mut self, layers: Range<usize>) -> Self {
        self.layers = Some(layers);
        self
    }

    /// Keep every layer's input in [`BackboneOutput::hidden_states`].
    pub fn keep_hidden_states(mut self) -> Self {
        self.keep_hidden_states = true;
        self
    }
}

impl Backbone {
    /// Token embeddings scaled by √d, as Gemma scales every text token.
    ///
    /// # Shapes
    /// - `ids`: `[b, s]` → `[b, s, d]`
    pub fn embed(&self, ids: Tensor<2, Int>) -> Tensor<3> {
        let width = self.embed_tokens.weight.dims()[1];
        // The reference rounds √d to the activation dtype before multiplying.
        let normaliser = (width as f32).sqrt();
        self.embed_tokens.forward(ids) * normaliser
    }

    /// Width `d`.
    pub fn width(&self) -> usize {
        self.embed_tokens.weight.dims()[1]
    }

    fn layer_context(
        &self,
        first: usize,
        len: usize,
        blocked: Option<Tensor<4, Bool>>,
        device: &Device,
    ) -> LayerContext {
        let (cos, sin) = Rope::new(self.head_dim, self.rope_theta).tables(first, len, device);
        LayerContext { cos, sin, blocked }
    }

    /// Runs a range of layers without a cache.
    ///
    /// # Shapes
    /// - `input.embeds`: `[b, s, d]`; `input.blocked`: `[b, 1, s, s]`
    /// - output: see [`BackboneOutput`]
    pub fn forward(&self, input: BackboneInput) -> BackboneOutput {
        let device = input.embeds.device();
        let s = input.embeds.dims()[1];
        let context = self.layer_context(input.first_position, s, input.blocked, &device);
        let range = input.layers.unwrap_or(0..self.layers.len());
        let mut hidden_states = Vec::new();
        let mut x = input.embeds;
        for layer in &self.layers[range] {
            if input.keep_hidden_states {
                hidden_states.push(x.clone());
            }
            x = layer.forward(x, &context);
        }
        if input.keep_hidden_states {
            hidden_states.push(x.clone());
        }
        BackboneOutput { hidden_states, last: x }
    }

    /// Runs every layer on new tokens that follow the cached ones, appending their
    /// keys and values to `cache`. Returns each layer's input for the new tokens and
    /// the last layer's output, as [`Backbone::forward`] with `keep_hidden_states`.
    ///
    /// # Shapes
    /// - `embeds`: `[b, s, d]`; `blocked`: `[b, 1, s, cached + s]` (none = see everything)
    pub fn forward_cached(
        &self,
        embeds: Tensor<3>,
        first_position: usize,
        blocked: Option<Tensor<4, Bool>>,
        cache: &mut KvCache,
    ) -> BackboneOutput {
        let device = embeds.device();
        let s = embeds.dims()[1];
        let context = self.layer_context(first_position, s, blocked, &device);
        cache.layers.resize(self.layers.len(), None);
        let mut hidden_states = Vec::with_capacity(self.layers.len() + 1);
        let mut x = embeds;
        for (layer, slot) in self.layers.iter().zip(cache.layers.iter_mut()) {
            hidden_states.push(x.clone());
            x = layer.forward_cached(x, &context, Some(slot));
        }
        hidden_states.push(x.clone());
        BackboneOutput { hidden_states, last: x }
    }

    /// Greedy decoding with a KV cache after an already-embedded prompt `[1, p, d]`.
    ///
    /// Every generated token is fed back once more, the last one too: its state at
    /// the input of the last layer, with the whole generation in view, is returned
    /// as [`Generation::penultimate`].
    pub fn generate_greedy(&self, prompt: Tensor<3>, options: &GenerationOptions) -> Generation {
        assert_eq!(prompt.dims()[0], 1, "generation runs one sequence at a time");
        assert!(options.max_tokens > 0, "at least one token must be generated");
        assert!(self.layers.len() >= 2, "the penultimate layer needs at least two layers");
        let device = prompt.device();
        let p = prompt.dims()[1];
        let blocked = (!options.bidirectional_prompt).then(|| prefix_lm_mask(&[0], &[p], p, &device));
        let mut cache = KvCache::default();
        let mut position = options.first_position;
        let out = self.forward_cached(prompt, position, blocked, &mut cache);
        position += p;
        let mut logits = self.logits(out.last.narrow(1, p - 1, 1)); // [1, 1, vocab]
        let mut tokens = Vec::new();
        loop {
            let next = argmax(&logits);
            tokens.push(next);
            let ids = Tensor::<2, Int>::from_data(TensorData::new(vec![i64::from(next)], [1, 1]), &device);
            let out = self.forward_cached(self.embed(ids), position, None, &mut cache);
            position += 1;
            if Some(next) == options.eos || tokens.len() == options.max_tokens {
                let penultimate = out.hidden_states[self.layers.len() - 1].clone().reshape([1, self.width()]);
                return Generation { tokens, penultimate };
            }
            logits = self.logits(out.last);
        }
    }

    /// Final norm followed by the tied LM head.
    ///
    /// # Shapes
    /// - `hidden`: `[b, s, d]` → `[b, s, vocab]`
    pub fn logits(&self, hidden: Tensor<3>) -> Tensor<3> {
        let normed = self.norm.forward(hidden);
        let [b, s, d] = normed.dims();
        let table = self.embed_tokens.weight.val(); // [vocab, d]
        let vocab = table.dims()[0];
        normed.reshape([b * s, d]).matmul(table.transpose()).reshape([b, s, vocab])
    }
}

/// Index of the largest logit (the first one on ties, as `torch.argmax`).
fn argmax(logits: &Tensor<3>) -> u32 {
    let values = logits.to_data().convert::<f32>().try_to_vec::<f32>().expect("f32 logits");
    let mut best = 0;
    for (i, &v) in values.iter().enumerate() {
        if v > values[best] {
            best = i;
        }
    }
    best as u32
}
