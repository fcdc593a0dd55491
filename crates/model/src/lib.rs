//! Burn modules of the SparkVLA selector (paper §3.3–3.4): the SigLIP vision
//! tower, the Gemma backbone, the subtask planner, the history-aware anchor,
//! anchor-guided pruning, the shallow context pass with LoRA and the unified
//! scorer over `[STOP, prefix 1..H]`.
//!
//! One code path serves two presets (`configs/mini.toml` for CPUs,
//! `configs/paper.toml` for the paper's sizes); see [`preset`].
//!
//! Shape legend used throughout: `b` batch, `c` cameras, `n` vision tokens per
//! image, `d_v` vision width, `d` backbone width, `d_r` scoring width, `H` chunk
//! horizon, `K` kept tokens per camera, `k` subtasks so far.

pub mod anchor;
pub mod backbone;
pub mod bundle;
pub mod context;
pub mod device;
pub mod error;
pub mod layers;
pub mod planner;
pub mod preset;
pub mod pretrain;
pub mod pruning;
pub mod runtime;
pub mod scorer;
pub mod selector;
pub mod tokenizer;
pub mod transform;
pub mod vision;
pub mod weights;

#[cfg(test)]
pub(crate) mod testing;

pub use error::ModelError;
pub use preset::ModelPreset;
pub use selector::{
    AnchorCache, Decision, DecisionRule, Selector, SelectorConfig, SelectorInput, SelectorOutput, decide,
    decide_batch,
};
