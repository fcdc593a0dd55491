//! The label configuration (`configs/labels.toml`); defaults are the paper's values.

use crate::error::{DataError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Sample weights of the two losses (supplement, "Stop-Aware Optimization").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LabelWeights {
    /// `w_rank` of every sample of a successful segment. Default 1.0.
    pub success_rank: f32,
    /// `w_rank` of samples of an unsuccessful segment. Default 0.1.
    pub failure_rank: f32,
    /// `w_stop` of stop-positive samples (`t ≥ τ'`). Default 3.0.
    pub stop_positive: f32,
    /// `w_stop` of stop-negative samples with `n* ≤ near_boundary_frames`. Default 3.0.
    pub near_boundary_stop: f32,
    /// `w_stop` of the remaining stop-negative samples of successful segments. Default 1.0.
    pub far_stop: f32,
    /// `w_stop` of samples of an unsuccessful segment. Default 1.5.
    pub failure_stop: f32,
}

impl Default for LabelWeights {
    fn default() -> Self {
        Self {
            success_rank: 1.0,
            failure_rank: 0.1,
            stop_positive: 3.0,
            near_boundary_stop: 3.0,
            far_stop: 1.0,
            failure_stop: 1.5,
        }
    }
}

/// How decision samples and their ordinal priorities are built (DESIGN §4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LabelConfig {
    /// Action-chunk horizon `H`: candidates are STOP and prefixes `1..H`. Default 50.
    pub horizon: usize,
    /// Boundary jitter `k`: `τ' = τ + Δ`, `Δ ~ U{-k..k}`. Default 2.
    pub boundary_jitter: i64,
    /// Frames kept after a successful boundary. Default 80.
    pub post_boundary_frames: i64,
    /// Frames kept of an unsuccessful segment, from its onset. Default 300.
    pub failure_frames: i64,
    /// A stop-negative sample with `n* ≤` this many frames is near the boundary. Default 80.
    pub near_boundary_frames: i64,
    /// Seed of the boundary jitter (the paper's seed). Default 7.
    pub seed: u64,
    /// Sample weights.
    pub weights: LabelWeights,
}

impl Default for LabelConfig {
    fn default() -> Self {
        Self {
            horizon: 50,
            boundary_jitter: 2,
            post_boundary_frames: 80,
            failure_frames: 300,
            near_boundary_frames: 80,
            seed: 7,
            weights: LabelWeights::default(),
        }
    }
}

impl LabelConfig {
    /// Reads a TOML file; unknown keys are rejected.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let config: Self = toml::from_str(&text).map_err(|source| DataError::toml(path, &text, &source))?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every value's range.
    pub fn validate(&self) -> Result<()> {
        let fail =
            |key: &str, reason: &str| Err(DataError::Config { key: key.into(), reason: reason.into() });
        if self.horizon == 0 || self.horizon > 4096 {
            return fail("horizon", "must be in 1..=4096");
        }
        // Frame counts are bounded far above any recording so the label arithmetic never overflows.
        const MAX_FRAMES: i64 = 1_000_000_000;
        if !(0..=1_000_000).contains(&self.boundary_jitter) {
            return fail("boundary_jitter", "must be in 0..=1000000");
        }
        if !(0..=MAX_FRAMES).contains(&self.post_boundary_frames) {
            return fail("post_boundary_frames", "must be in 0..=1000000000");
        }
        if !(1..=MAX_FRAMES).contains(&self.failure_frames) {
            return fail("failure_frames", "must be in 1..=1000000000");
        }
        if !(0..=MAX_FRAMES).contains(&self.near_boundary_frames) {
            return fail("near_boundary_frames", "must be in 0..=1000000000");
        }
        let w = &self.weights;
        for (key, value) in [
            ("weights.success_rank", w.success_rank),
            ("weights.failure_rank", w.failure_rank),
            ("weights.stop_positive", w.stop_positive),
            ("weights.near_boundary_stop", w.near_boundary_stop),
            ("weights.far_stop", w.far_stop),
            ("weights.failure_stop", w.failure_stop),
        ] {
            if !value.is_finite() || value < 0.0 {
                return fail(key, "must be a finite number ≥ 0");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_keys_are_rejected() {
        let err = toml::from_str::<LabelConfig>("horizn = 10").unwrap_err();
        assert!(err.to_string().contains("horizn"), "{err}");
    }

    #[test]
    fn partial_files_keep_paper_defaults() {
        let config: LabelConfig = toml::from_str("horizon = 10\n[weights]\nfar_stop = 2.0").unwrap();
        assert_eq!(config.horizon, 10);
        assert_eq!(config.weights.far_stop, 2.0);
        assert_eq!(config.weights.failure_rank, 0.1);
        assert_eq!(config.post_boundary_frames, 80);
    }

    #[test]
    fn the_shipped_config_is_the_paper_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/labels.toml");
        assert_eq!(LabelConfig::from_file(&path).unwrap(), LabelConfig::default());
    }

    #[test]
    fn the_suite_config_differs_from_the_paper_only_around_the_boundary() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/labels.robocerebra-mini.toml");
        let suite = LabelConfig::from_file(&path).unwrap();
        let expected = LabelConfig { post_boundary_frames: 20, boundary_jitter: 0, ..LabelConfig::default() };
        assert_eq!(suite, expected);
    }

    #[test]
    fn frame_counts_that_would_overflow_are_rejected() {
        let config = LabelConfig { post_boundary_frames: i64::MAX, ..LabelConfig::default() };
        assert!(config.validate().unwrap_err().to_string().contains("post_boundary_frames"));
        let config = LabelConfig { boundary_jitter: i64::MAX / 2 + 1, ..LabelConfig::default() };
        assert!(config.validate().unwrap_err().to_string().contains("boundary_jitter"));
    }

    #[test]
    fn zero_horizon_is_rejected() {
        let config = LabelConfig { horizon: 0, ..LabelConfig::default() };
        assert!(config.validate().unwrap_err().to_string().contains("horizon"));
    }
}
