//! `meta/stats.json` and quantile normalisation as openpi and LeRobot apply it to state and
//! actions: `2·(x − q01)/(q99 − q01 + ε) − 1`, clipped to `[-1, 1]`.

use crate::error::{DataError, Origin, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Denominator guard, the value openpi adds.
pub const QUANTILE_EPSILON: f32 = 1e-6;

/// Statistics of one feature, per dimension.
///
/// Read as LeRobot writes them: a camera feature's entries are nested per channel
/// (`[3][1][1]`, broadcastable over height and width) and are flattened here; `count` is
/// a one-element list or a bare number; the quantiles, which LeRobot writes only since
/// 0.4, may be absent (empty here; [`FeatureStats::checked_normalizer`] then says so).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    /// Minimum.
    #[serde(deserialize_with = "flat::floats")]
    pub min: Vec<f64>,
    /// Maximum.
    #[serde(deserialize_with = "flat::floats")]
    pub max: Vec<f64>,
    /// Mean.
    #[serde(deserialize_with = "flat::floats")]
    pub mean: Vec<f64>,
    /// Population standard deviation.
    #[serde(deserialize_with = "flat::floats")]
    pub std: Vec<f64>,
    /// Number of values (one entry, as LeRobot writes it).
    #[serde(deserialize_with = "flat::counts")]
    pub count: Vec<u64>,
    /// 1st percentile.
    #[serde(default, deserialize_with = "flat::floats")]
    pub q01: Vec<f64>,
    /// 10th percentile.
    #[serde(default, deserialize_with = "flat::floats")]
    pub q10: Vec<f64>,
    /// Median.
    #[serde(default, deserialize_with = "flat::floats")]
    pub q50: Vec<f64>,
    /// 90th percentile.
    #[serde(default, deserialize_with = "flat::floats")]
    pub q90: Vec<f64>,
    /// 99th percentile.
    #[serde(default, deserialize_with = "flat::floats")]
    pub q99: Vec<f64>,
}

/// Deserialisers that accept a number or arbitrarily nested lists of numbers, flattened in
/// order.
mod flat {
    use serde::{Deserialize, Deserializer};

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Nested {
        Number(f64),
        List(Vec<Nested>),
    }

    fn flatten(value: Nested, out: &mut Vec<f64>) {
        match value {
            Nested::Number(v) => out.push(v),
            Nested::List(items) => items.into_iter().for_each(|item| flatten(item, out)),
        }
    }

    pub fn floats<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<f64>, D::Error> {
        let mut out = Vec::new();
        flatten(Nested::deserialize(deserializer)?, &mut out);
        Ok(out)
    }

    pub fn counts<'de, D: Deserializer<'de>>(deserializer: D) -> Result<Vec<u64>, D::Error> {
        floats(deserializer)?
            .into_iter()
            .map(|v| {
                if v >= 0.0 && v.fract() == 0.0 && v <= u64::MAX as f64 {
                    Ok(v as u64)
                } else {
                    Err(serde::de::Error::custom(format!("count {v} is not a whole number ≥ 0")))
                }
            })
            .collect()
    }
}

impl FeatureStats {
    /// Statistics of `values`, laid out as `[n, dim]` row-major.
    pub fn compute(values: &[f32], dim: usize) -> Self {
        let n = values.len().checked_div(dim).unwrap_or(0);
        let mut out = Self {
            min: Vec::with_capacity(dim),
            max: Vec::with_capacity(dim),
            mean: Vec::with_capacity(dim),
            std: Vec::with_capacity(dim),
            count: vec![n as u64],
            q01: Vec::with_capacity(dim),
            q10: Vec::with_capacity(dim),
            q50: Vec::with_capacity(dim),
            q90: Vec::with_capacity(dim),
            q99: Vec::with_capacity(dim),
        };
        let mut column = Vec::with_capacity(n);
        for d in 0..dim {
            column.clear();
            column.extend((0..n).map(|i| f64::from(values[i * dim + d])));
            column.sort_by(f64::total_cmp);
            let mean = column.iter().sum::<f64>() / n.max(1) as f64;
            let var = column.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
            out.min.push(column.first().copied().unwrap_or(0.0));
            out.max.push(column.last().copied().unwrap_or(0.0));
            out.mean.push(mean);
            out.std.push(var.sqrt());
            out.q01.push(quantile_sorted(&column, 0.01));
            out.q10.push(quantile_sorted(&column, 0.10));
            out.q50.push(quantile_sorted(&column, 0.50));
            out.q90.push(quantile_sorted(&column, 0.90));
            out.q99.push(quantile_sorted(&column, 0.99));
        }
        out
    }

    /// The quantile normaliser of this feature, checked: `q01` and `q99` present, with
    /// `dim` entries each. `path` and `feature` name the source in the error.
    pub fn checked_normalizer(&self, dim: usize, path: &Path, feature: &str) -> Result<QuantileNormalizer> {
        if self.q01.is_empty() || self.q99.is_empty() {
            return Err(DataError::invalid(
                Origin::file(path).field(feature),
                "no q01/q99 quantiles (LeRobot writes them since 0.4); recompute with `sparkvla dataset stats`",
            ));
        }
        if self.q01.len() != dim || self.q99.len() != dim {
            return Err(DataError::invalid(
                Origin::file(path).field(feature),
                format!(
                    "q01/q99 have {}/{} entries for a feature of width {dim}",
                    self.q01.len(),
                    self.q99.len()
                ),
            ));
        }
        Ok(self.quantile_normalizer())
    }

    /// The quantile normaliser of this feature.
    pub fn quantile_normalizer(&self) -> QuantileNormalizer {
        QuantileNormalizer::new(
            self.q01.iter().map(|&v| v as f32).collect(),
            self.q99.iter().map(|&v| v as f32).collect(),
        )
    }
}

impl FeatureStats {
    /// The statistics of the union of parts, as LeRobot's `aggregate_stats` combines
    /// per-episode ones: extreme min and max, the count-weighted mean, the pooled variance
    /// (each part's variance plus its mean's squared distance to the total mean, weighted
    /// by count) and, where every part has them, the count-weighted mean of each quantile
    /// (LeRobot's approximation: quantiles do not combine exactly); otherwise no quantiles.
    /// `None` when the parts have different widths or a part has no count.
    pub fn aggregate(parts: &[&FeatureStats]) -> Option<FeatureStats> {
        let first = parts.first()?;
        let dim = first.mean.len();
        let consistent = parts.iter().all(|p| {
            [p.min.len(), p.max.len(), p.mean.len(), p.std.len()].iter().all(|&n| n == dim)
                && p.count.len() == 1
        });
        if !consistent {
            return None;
        }
        let counts: Vec<f64> = parts.iter().map(|p| p.count[0] as f64).collect();
        let total: f64 = counts.iter().sum();
        if total <= 0.0 {
            return None;
        }
        let mut out = FeatureStats {
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            mean: vec![0.0; dim],
            std: vec![0.0; dim],
            count: vec![total as u64],
            q01: Vec::new(),
            q10: Vec::new(),
            q50: Vec::new(),
            q90: Vec::new(),
            q99: Vec::new(),
        };
        for d in 0..dim {
            let mean = parts.iter().zip(&counts).map(|(p, n)| p.mean[d] * n).sum::<f64>() / total;
            let variance = parts
                .iter()
                .zip(&counts)
                .map(|(p, n)| (p.std[d].powi(2) + (p.mean[d] - mean).powi(2)) * n)
                .sum::<f64>()
                / total;
            out.mean[d] = mean;
            out.std[d] = variance.sqrt();
            out.min[d] = parts.iter().map(|p| p.min[d]).fold(f64::INFINITY, f64::min);
            out.max[d] = parts.iter().map(|p| p.max[d]).fold(f64::NEG_INFINITY, f64::max);
        }
        let weighted = |quantile: fn(&FeatureStats) -> &Vec<f64>| -> Vec<f64> {
            if parts.iter().any(|p| quantile(p).len() != dim) {
                return Vec::new();
            }
            (0..dim)
                .map(|d| parts.iter().zip(&counts).map(|(p, n)| quantile(p)[d] * n).sum::<f64>() / total)
                .collect()
        };
        out.q01 = weighted(|s| &s.q01);
        out.q10 = weighted(|s| &s.q10);
        out.q50 = weighted(|s| &s.q50);
        out.q90 = weighted(|s| &s.q90);
        out.q99 = weighted(|s| &s.q99);
        Some(out)
    }
}

/// One line of LeRobot v2.1's `meta/episodes_stats.jsonl`.
#[derive(Deserialize)]
struct EpisodeStatsLine {
    episode_index: i64,
    stats: BTreeMap<String, FeatureStats>,
}

impl Stats {
    /// LeRobot v2.1's per-episode statistics (`meta/episodes_stats.jsonl`) combined into the
    /// dataset's, feature by feature ([`FeatureStats::aggregate`]); a feature some episode
    /// lacks, or whose widths differ, is an error naming it.
    pub fn read_episodes_jsonl(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let mut lines = Vec::new();
        for line in text.lines().filter(|l| !l.trim().is_empty()) {
            let parsed: EpisodeStatsLine = serde_json::from_str(line)
                .map_err(|source| DataError::Json { path: path.to_path_buf(), source })?;
            lines.push(parsed);
        }
        let Some(first) = lines.first() else {
            return Err(DataError::invalid(Origin::file(path), "no episodes"));
        };
        let mut out = BTreeMap::new();
        for feature in first.stats.keys() {
            let mut parts = Vec::with_capacity(lines.len());
            for line in &lines {
                let part = line.stats.get(feature).ok_or_else(|| {
                    DataError::invalid(
                        Origin::file(path).episode(crate::EpisodeIndex(line.episode_index)).field(feature),
                        "no statistics for this feature, which the first line has",
                    )
                })?;
                parts.push(part);
            }
            let combined = FeatureStats::aggregate(&parts).ok_or_else(|| {
                DataError::invalid(
                    Origin::file(path).field(feature),
                    "the episodes' statistics differ in width or have no count",
                )
            })?;
            out.insert(feature.clone(), combined);
        }
        Ok(Self(out))
    }
}

/// Linear-interpolation quantile of sorted values (numpy's default method).
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    match sorted.len() {
        0 => 0.0,
        1 => sorted[0],
        n => {
            let pos = q * (n - 1) as f64;
            let lo = pos.floor() as usize;
            let hi = (lo + 1).min(n - 1);
            sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
        }
    }
}

/// `meta/stats.json`: feature name → statistics.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Stats(pub BTreeMap<String, FeatureStats>);

impl Stats {
    /// Reads `stats.json`.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        serde_json::from_str(&text).map_err(|source| DataError::Json { path: path.to_path_buf(), source })
    }

    /// Writes `stats.json`.
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::files::write_json(path, self)
    }

    /// The statistics of `feature`, or an error naming the file and the feature.
    pub fn feature(&self, feature: &str, path: &Path) -> Result<&FeatureStats> {
        self.0.get(feature).ok_or_else(|| {
            DataError::invalid(Origin::file(path).field(feature), "no statistics for this feature")
        })
    }
}

/// File name of [`NormStats`] in a training run (openpi keeps it in a checkpoint's `assets/`).
pub const NORM_STATS: &str = "norm_stats.json";

/// The state and action statistics of a whole training mix: one normaliser for every
/// dataset a run trains on, for its held-out labels and for the closed loop, so that the
/// same state maps to the same input everywhere (per-dataset statistics of demos and
/// rollouts differ). Stored as openpi's `norm_stats.json`:
/// `{"norm_stats": {"state": …, "actions": …}}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    /// The statistics by openpi's names.
    pub norm_stats: NormStatsEntries,
}

/// The two entries of [`NormStats`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStatsEntries {
    /// `observation.state`.
    pub state: FeatureStats,
    /// `action`.
    pub actions: FeatureStats,
    /// `observation.environment_state`, when every dataset of the mix records it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub environment_state: Option<FeatureStats>,
}

impl NormStats {
    /// Statistics over every frame of every dataset (episodes read in parallel).
    pub fn compute(datasets: &[crate::Dataset]) -> Result<Self> {
        use rayon::prelude::*;
        let (mut state, mut action, mut environment) = (Vec::new(), Vec::new(), Vec::new());
        for dataset in datasets {
            let frames = crate::error::collect_in_order(
                dataset.episodes().par_iter().map(|e| dataset.read_episode(e.index)),
            )?;
            for f in &frames {
                state.extend_from_slice(&f.state);
                action.extend_from_slice(&f.action);
                environment.extend_from_slice(&f.environment);
            }
        }
        let (state_dim, action_dim) =
            datasets.first().map(|d| (d.state_dim(), d.action_dim())).unwrap_or((1, 1));
        if let Some(other) =
            datasets.iter().find(|d| (d.state_dim(), d.action_dim()) != (state_dim, action_dim))
        {
            return Err(DataError::invalid(
                Origin::file(other.root()),
                format!(
                    "state and action widths {}×{} differ from the first dataset's {state_dim}×{action_dim}",
                    other.state_dim(),
                    other.action_dim()
                ),
            ));
        }
        let environment_dim = datasets.first().map_or(0, |d| d.environment_dim());
        // Environment state is an auxiliary input: kept only when the whole mix records it
        // at one width.
        let environment_state = (environment_dim > 0
            && datasets.iter().all(|d| d.environment_dim() == environment_dim))
        .then(|| FeatureStats::compute(&environment, environment_dim));
        Ok(Self {
            norm_stats: NormStatsEntries {
                state: FeatureStats::compute(&state, state_dim),
                actions: FeatureStats::compute(&action, action_dim),
                environment_state,
            },
        })
    }

    /// Reads `norm_stats.json`.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        serde_json::from_str(&text).map_err(|source| DataError::Json { path: path.to_path_buf(), source })
    }

    /// Writes `norm_stats.json`.
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::files::write_json(path, self)
    }

    /// The state normaliser.
    pub fn state(&self) -> QuantileNormalizer {
        self.norm_stats.state.quantile_normalizer()
    }

    /// The action normaliser.
    pub fn actions(&self) -> QuantileNormalizer {
        self.norm_stats.actions.quantile_normalizer()
    }

    /// The environment-state normaliser, when the mix records environment state.
    pub fn environment(&self) -> Option<QuantileNormalizer> {
        self.norm_stats.environment_state.as_ref().map(FeatureStats::quantile_normalizer)
    }
}

/// Maps each dimension from `[q01, q99]` to `[-1, 1]` and back.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantileNormalizer {
    q01: Vec<f32>,
    q99: Vec<f32>,
}

impl QuantileNormalizer {
    /// A normaliser from per-dimension quantiles of equal length.
    pub fn new(q01: Vec<f32>, q99: Vec<f32>) -> Self {
        assert_eq!(q01.len(), q99.len(), "q01 and q99 must have one entry per dimension");
        Self { q01, q99 }
    }

    /// Number of dimensions.
    pub fn dim(&self) -> usize {
        self.q01.len()
    }

    /// Normalises `values` (`[n, dim]` row-major) in place, clipping to `[-1, 1]`.
    pub fn normalize(&self, values: &mut [f32]) {
        let dim = self.dim();
        for (i, v) in values.iter_mut().enumerate() {
            let (lo, hi) = (self.q01[i % dim], self.q99[i % dim]);
            *v = (2.0 * (*v - lo) / (hi - lo + QUANTILE_EPSILON) - 1.0).clamp(-1.0, 1.0);
        }
    }

    /// The inverse of [`Self::normalize`] for values inside `[-1, 1]`.
    pub fn unnormalize(&self, values: &mut [f32]) {
        let dim = self.dim();
        for (i, v) in values.iter_mut().enumerate() {
            let (lo, hi) = (self.q01[i % dim], self.q99[i % dim]);
            *v = (*v + 1.0) / 2.0 * (hi - lo + QUANTILE_EPSILON) + lo;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aggregates_pool_the_variance_and_refuse_mismatched_widths() {
        let a = FeatureStats::compute(&[0.0, 2.0], 1);
        let b = FeatureStats::compute(&[4.0, 6.0, 8.0], 1);
        let all = FeatureStats::compute(&[0.0, 2.0, 4.0, 6.0, 8.0], 1);
        let combined = FeatureStats::aggregate(&[&a, &b]).unwrap();
        assert_eq!(
            (combined.count.clone(), combined.min.clone(), combined.max.clone()),
            (vec![5], vec![0.0], vec![8.0])
        );
        assert!(
            (combined.mean[0] - all.mean[0]).abs() < 1e-12 && (combined.std[0] - all.std[0]).abs() < 1e-12
        );
        let wide = FeatureStats::compute(&[1.0, 2.0], 2);
        assert!(FeatureStats::aggregate(&[&a, &wide]).is_none());
        assert!(FeatureStats::aggregate(&[]).is_none());
    }

    /// `meta/stats.json` as the `lerobot` package writes it: camera entries per channel as
    /// `[3][1][1]`, `count` a one-element list, and (before 0.4) no quantiles.
    const LEROBOT_STATS: &str = r#"{
        "observation.images.front": {
            "min": [[[0.0]], [[0.0]], [[0.0]]], "max": [[[1.0]], [[1.0]], [[1.0]]],
            "mean": [[[0.5]], [[0.4]], [[0.3]]], "std": [[[0.2]], [[0.2]], [[0.1]]],
            "count": [120],
            "q01": [[[0.01]], [[0.02]], [[0.03]]], "q10": [[[0.1]], [[0.1]], [[0.1]]],
            "q50": [[[0.5]], [[0.4]], [[0.3]]], "q90": [[[0.9]], [[0.9]], [[0.9]]],
            "q99": [[[0.99]], [[0.98]], [[0.97]]]
        },
        "observation.state": {
            "min": [-1.0, 0.0], "max": [1.0, 2.0], "mean": [0.0, 1.0], "std": [0.5, 0.5], "count": 120
        },
        "timestamp": {"min": [0.0], "max": [5.95], "mean": [2.975], "std": [1.73], "count": [120]}
    }"#;

    #[test]
    fn statistics_in_every_layout_lerobot_writes_are_read() {
        let stats: Stats = serde_json::from_str(LEROBOT_STATS).unwrap();
        let camera = &stats.0["observation.images.front"];
        assert_eq!(camera.mean, vec![0.5, 0.4, 0.3]);
        assert_eq!(camera.q99, vec![0.99, 0.98, 0.97]);
        assert_eq!(camera.count, vec![120]);
        let state = &stats.0["observation.state"];
        assert_eq!((state.count.clone(), state.q01.len()), (vec![120], 0));
        let path = Path::new("meta/stats.json");
        let message = state.checked_normalizer(2, path, "observation.state").unwrap_err().to_string();
        assert!(message.contains("observation.state") && message.contains("q01"), "{message}");
        let message = camera.checked_normalizer(2, path, "observation.images.front").unwrap_err().to_string();
        assert!(message.contains("width 2"), "{message}");
        assert_eq!(camera.checked_normalizer(3, path, "observation.images.front").unwrap().dim(), 3);
        let bad = LEROBOT_STATS.replace("\"count\": 120", "\"count\": 1.5");
        assert!(serde_json::from_str::<Stats>(&bad).unwrap_err().to_string().contains("count 1.5"));
    }

    #[test]
    fn quantile_normalisation_maps_q01_q99_to_unit_interval_and_back() {
        let norm = QuantileNormalizer::new(vec![0.0, -2.0], vec![10.0, 2.0]);
        let mut x = vec![0.0, -2.0, 10.0, 2.0, 5.0, 0.0];
        norm.normalize(&mut x);
        let expected = [-1.0, -1.0, 1.0, 1.0, 0.0, 0.0];
        for (a, b) in x.iter().zip(expected) {
            assert!((a - b).abs() < 1e-5, "{x:?}");
        }
        norm.unnormalize(&mut x);
        for (a, b) in x.iter().zip([0.0, -2.0, 10.0, 2.0, 5.0, 0.0]) {
            assert!((a - b).abs() < 1e-4, "{x:?}");
        }
    }

    #[test]
    fn normalisation_clips_outliers() {
        let norm = QuantileNormalizer::new(vec![0.0], vec![1.0]);
        let mut x = vec![-5.0, 7.0];
        norm.normalize(&mut x);
        assert_eq!(x, vec![-1.0, 1.0]);
    }

    #[test]
    fn quantiles_interpolate_like_numpy() {
        // numpy.quantile([0, 1, 2, 3, 4], [0.01, 0.5, 0.99]) == [0.04, 2.0, 3.96]
        let stats = FeatureStats::compute(&[0.0, 1.0, 2.0, 3.0, 4.0], 1);
        assert!((stats.q01[0] - 0.04).abs() < 1e-12);
        assert_eq!(stats.q50[0], 2.0);
        assert!((stats.q99[0] - 3.96).abs() < 1e-12);
        assert_eq!(stats.count, vec![5]);
        assert!((stats.std[0] - 2f64.sqrt()).abs() < 1e-12);
    }
}
