//! Building blocks shared by the vision tower, the backbone and the selector heads.

pub mod attention;
pub mod mlp;
pub mod norm;
pub mod rope;

pub use attention::{blocked_keys, merge_heads, prefix_lm_mask, scaled_dot_product, split_heads};
pub use mlp::{GeGlu, GeGluConfig, GeluMlp, GeluMlpConfig, gelu_tanh};
pub use norm::{GemmaRmsNorm, GemmaRmsNormConfig};
pub use rope::Rope;
