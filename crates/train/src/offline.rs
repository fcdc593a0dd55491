//! Offline metrics of the selector on held-out labels (DESIGN §7): stop accuracy,
//! precision, recall and F1, pairwise ranking accuracy, covering rate, overshoot
//! and the histogram of chosen candidates, with two threshold-free views of the stop
//! decision: how well `s_0 − max s_n` (what the argmax compares) and `s_0 − logsumexp s_n`
//! (what the stop loss trains) separate `y_stop`, the best accuracy a constant offset
//! on `s_0` would reach, and the accuracy of the rule that stops on the latter's sign
//! ([`DecisionRule::StopProbability`]).

use serde::{Deserialize, Serialize};
use sparkvla_data::labels::Priorities;
use sparkvla_model::{Decision, DecisionRule};

/// Running sums over decisions.
#[derive(Clone, Debug)]
pub struct OfflineAccumulator {
    horizon: usize,
    samples: u64,
    stop_positive: u64,
    true_stop: u64,
    false_stop: u64,
    missed_stop: u64,
    correct: u64,
    pairs: u64,
    ordered_pairs: u64,
    before_boundary: u64,
    covering: u64,
    overshoot: u64,
    histogram: Vec<u64>,
    /// Per sample: `s_0 − max s_n`, `s_0 − logsumexp s_n` over valid prefixes, `y_stop`.
    margins: Vec<(f32, f32, bool)>,
    /// Samples with no valid prefix (STOP is the only choice) whose `y_stop` is 1.
    forced_right: u64,
    /// Samples where the stop-probability rule's STOP agrees with `y_stop`.
    probability_correct: u64,
}

/// The offline metrics of a label set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OfflineMetrics {
    /// Decision samples scored.
    pub samples: u64,
    /// Share of samples where the argmax is STOP exactly when `y_stop = 1`.
    pub stop_accuracy: f64,
    /// Share of the larger `y_stop` class: the stop accuracy of a constant answer.
    pub majority_rate: f64,
    /// Share of samples with `y_stop = 1`.
    pub stop_positive_rate: f64,
    /// Of the samples where STOP was chosen, the share with `y_stop = 1`.
    pub stop_precision: f64,
    /// Of the samples with `y_stop = 1`, the share where STOP was chosen.
    pub stop_recall: f64,
    /// Harmonic mean of stop precision and recall.
    pub stop_f1: f64,
    /// Share of the label pairs `(i, j)` (Algorithm 1's `P`) the scores order as `ρ` does.
    pub pairwise_accuracy: f64,
    /// Samples before a boundary that falls inside the chunk (`y_stop = 0`, `1 ≤ n* ≤ H`).
    pub before_boundary: u64,
    /// Of those, the share where the chosen prefix reaches the boundary (`n ≥ n*`).
    pub covering_rate: f64,
    /// Of the covering decisions, the mean of `n − n*`: actions past the boundary.
    pub mean_overshoot: f64,
    /// ROC AUC of `s_0 − max_n s_n` (valid prefixes) against `y_stop`: 0.5 is chance.
    pub stop_margin_auc: f64,
    /// ROC AUC of `s_0 − logsumexp_n s_n`, the quantity the stop loss trains.
    pub stop_logit_auc: f64,
    /// Stop accuracy with the best constant added to `s_0` (an upper bound for a
    /// recalibrated STOP score; reported, never applied).
    pub best_offset_stop_accuracy: f64,
    /// Stop accuracy of [`DecisionRule::StopProbability`]: STOP when
    /// `σ(s_0 − logsumexp_n s_n) > ½`.
    #[serde(default)]
    pub stop_probability_accuracy: f64,
    /// Chosen candidates: index 0 is STOP, index `n` prefix `n`.
    pub prefix_histogram: Vec<u64>,
}

impl OfflineAccumulator {
    /// An empty accumulator for horizon `H`.
    pub fn new(horizon: usize) -> Self {
        Self {
            horizon,
            samples: 0,
            stop_positive: 0,
            true_stop: 0,
            false_stop: 0,
            missed_stop: 0,
            correct: 0,
            pairs: 0,
            ordered_pairs: 0,
            before_boundary: 0,
            covering: 0,
            overshoot: 0,
            histogram: vec![0; horizon + 1],
            margins: Vec::new(),
            forced_right: 0,
            probability_correct: 0,
        }
    }

    /// Adds one decision: the scores `s_0..s_H` and the sample's labels.
    pub fn add(&mut self, scores: &[f32], labels: &Priorities) {
        assert_eq!(scores.len(), self.horizon + 1, "one score per candidate");
        let decision = DecisionRule::Argmax.decide(scores, &labels.valid);
        let probability_stops = DecisionRule::StopProbability.decide(scores, &labels.valid) == Decision::Stop;
        let chosen = match decision {
            Decision::Stop => 0,
            Decision::Prefix(n) => n,
        };
        self.samples += 1;
        self.histogram[chosen] += 1;
        let y = labels.targets.y_stop;
        let prefixes: Vec<f32> =
            scores.iter().zip(&labels.valid).skip(1).filter(|(_, ok)| **ok).map(|(s, _)| *s).collect();
        if !prefixes.is_empty() {
            let max = prefixes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let lse = max + prefixes.iter().map(|s| (s - max).exp()).sum::<f32>().ln();
            self.margins.push((scores[0] - max, scores[0] - lse, y));
        } else {
            self.forced_right += u64::from(y);
        }
        self.probability_correct += u64::from(probability_stops == y);
        let stopped = chosen == 0;
        self.stop_positive += u64::from(y);
        self.correct += u64::from(stopped == y);
        self.true_stop += u64::from(stopped && y);
        self.false_stop += u64::from(stopped && !y);
        self.missed_stop += u64::from(!stopped && y);
        for (i, j, i_first) in labels.pairs() {
            self.pairs += 1;
            self.ordered_pairs += u64::from((scores[i] > scores[j]) == i_first && scores[i] != scores[j]);
        }
        if let (false, Some(n_star)) = (y, labels.targets.n_star)
            && (1..=self.horizon as i64).contains(&n_star)
        {
            self.before_boundary += 1;
            if chosen as i64 >= n_star {
                self.covering += 1;
                self.overshoot += (chosen as i64 - n_star) as u64;
            }
        }
    }

    /// The metrics so far.
    pub fn finish(&self) -> OfflineMetrics {
        let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let precision = ratio(self.true_stop, self.true_stop + self.false_stop);
        let recall = ratio(self.true_stop, self.true_stop + self.missed_stop);
        let positive_rate = ratio(self.stop_positive, self.samples);
        OfflineMetrics {
            samples: self.samples,
            stop_accuracy: ratio(self.correct, self.samples),
            majority_rate: positive_rate.max(1.0 - positive_rate),
            stop_positive_rate: positive_rate,
            stop_precision: precision,
            stop_recall: recall,
            stop_f1: if precision + recall > 0.0 {
                2.0 * precision * recall / (precision + recall)
            } else {
                0.0
            },
            pairwise_accuracy: ratio(self.ordered_pairs, self.pairs),
            before_boundary: self.before_boundary,
            covering_rate: ratio(self.covering, self.before_boundary),
            mean_overshoot: ratio(self.overshoot, self.covering),
            stop_margin_auc: auc(self.margins.iter().map(|m| (m.0, m.2))),
            stop_logit_auc: auc(self.margins.iter().map(|m| (m.1, m.2))),
            best_offset_stop_accuracy: self.best_offset_accuracy(),
            stop_probability_accuracy: ratio(self.probability_correct, self.samples),
            prefix_histogram: self.histogram.clone(),
        }
    }

    /// The best stop accuracy over every threshold on `s_0 − max s_n`; samples with no
    /// valid prefix always stop.
    fn best_offset_accuracy(&self) -> f64 {
        if self.samples == 0 {
            return 0.0;
        }
        let mut sorted = self.margins.clone();
        sorted.sort_by(|a, b| b.0.total_cmp(&a.0));
        // Threshold below the i-th largest margin: the first i samples stop.
        let negatives = sorted.iter().filter(|m| !m.2).count() as u64;
        let (mut right, mut best) = (negatives, negatives);
        for (i, m) in sorted.iter().enumerate() {
            right = if m.2 { right + 1 } else { right - 1 };
            if sorted.get(i + 1).is_none_or(|next| next.0 != m.0) {
                best = best.max(right);
            }
        }
        (best + self.forced_right) as f64 / self.samples as f64
    }
}

/// ROC AUC of `score` for the positive class (Mann–Whitney, ties count half); 0.5
/// when a class is empty.
pub fn auc(pairs: impl Iterator<Item = (f32, bool)>) -> f64 {
    let mut pairs: Vec<(f32, bool)> = pairs.collect();
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let positives = pairs.iter().filter(|p| p.1).count() as f64;
    let negatives = pairs.len() as f64 - positives;
    if positives == 0.0 || negatives == 0.0 {
        return 0.5;
    }
    let (mut rank_sum, mut i) = (0.0f64, 0usize);
    while i < pairs.len() {
        let j = (i..pairs.len()).find(|&j| pairs[j].0 != pairs[i].0).unwrap_or(pairs.len());
        let mean_rank = (i + 1 + j) as f64 / 2.0;
        rank_sum += mean_rank * pairs[i..j].iter().filter(|p| p.1).count() as f64;
        i = j;
    }
    (rank_sum - positives * (positives + 1.0) / 2.0) / (positives * negatives)
}

impl OfflineMetrics {
    /// A Markdown table of the metrics.
    pub fn markdown(&self) -> String {
        let pct = |v: f64| format!("{:.1} %", 100.0 * v);
        let rows = [
            ("decision samples", self.samples.to_string()),
            ("Stop Acc.", pct(self.stop_accuracy)),
            ("majority-class rate", pct(self.majority_rate)),
            ("stop-positive share", pct(self.stop_positive_rate)),
            ("stop precision", pct(self.stop_precision)),
            ("stop recall", pct(self.stop_recall)),
            ("stop F1", pct(self.stop_f1)),
            ("pairwise ranking accuracy", pct(self.pairwise_accuracy)),
            ("covering rate (n ≥ n* before the boundary)", pct(self.covering_rate)),
            ("samples before an in-chunk boundary", self.before_boundary.to_string()),
            ("mean overshoot n − n* (covering decisions)", format!("{:.2} actions", self.mean_overshoot)),
            ("AUC of s_0 − max s_n for y_stop", format!("{:.3}", self.stop_margin_auc)),
            ("AUC of s_0 − logsumexp s_n for y_stop", format!("{:.3}", self.stop_logit_auc)),
            ("Stop Acc. at the best offset on s_0 (diagnostic)", pct(self.best_offset_stop_accuracy)),
            (
                "Stop Acc. of the stop-probability rule (σ(s_0 − logsumexp s_n) > ½)",
                pct(self.stop_probability_accuracy),
            ),
        ];
        let mut text = String::from("| metric | value |\n|---|---|\n");
        for (name, value) in rows {
            text.push_str(&format!("| {name} | {value} |\n"));
        }
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sparkvla_data::labels::{DecisionPoint, LabelConfig};

    fn labels(t: i64, tau: i64) -> Priorities {
        let config = LabelConfig { horizon: 4, ..LabelConfig::default() };
        Priorities::assign(DecisionPoint { t, episode_length: 100, tau: Some(tau) }, 0, &config)
    }

    #[test]
    fn stop_and_covering_are_counted_against_the_labels() {
        let mut acc = OfflineAccumulator::new(4);
        // Boundary in 2 actions; prefix 3 covers it with overshoot 1.
        acc.add(&[0.0, 0.1, 0.2, 0.9, 0.3], &labels(10, 12));
        // Past the boundary; STOP is right.
        acc.add(&[5.0, 0.1, 0.2, 0.3, 0.4], &labels(13, 12));
        // Before the boundary, STOP is wrong.
        acc.add(&[5.0, 0.1, 0.2, 0.3, 0.4], &labels(11, 12));
        let m = acc.finish();
        assert_eq!(m.samples, 3);
        assert!((m.stop_accuracy - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!((m.stop_precision, m.stop_recall), (0.5, 1.0));
        assert_eq!(m.before_boundary, 2);
        assert_eq!(m.covering_rate, 0.5);
        assert_eq!(m.mean_overshoot, 1.0);
        assert_eq!(m.prefix_histogram, vec![2, 0, 0, 1, 0]);
        assert!((m.majority_rate - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn auc_counts_ordered_pairs_and_half_the_ties() {
        assert_eq!(auc([(0.1, false), (0.9, true)].into_iter()), 1.0);
        assert_eq!(auc([(0.9, false), (0.1, true)].into_iter()), 0.0);
        assert_eq!(auc([(0.5, false), (0.5, true)].into_iter()), 0.5);
        assert_eq!(auc([(0.1, false), (0.3, true), (0.2, false), (0.4, false)].into_iter()), 2.0 / 3.0);
        assert_eq!(auc([(0.1, true)].into_iter()), 0.5);
    }

    #[test]
    fn a_stop_score_offset_from_the_right_one_is_found_by_the_diagnostic() {
        // Every decision stops (s_0 = 5), but s_0 − max s_n still orders the samples:
        // past the boundary the prefixes score lower.
        let mut acc = OfflineAccumulator::new(4);
        acc.add(&[5.0, 4.0, 4.0, 4.0, 4.0], &labels(13, 12));
        acc.add(&[5.0, 1.0, 1.0, 1.0, 1.0], &labels(14, 12));
        acc.add(&[5.0, 4.5, 4.5, 4.5, 4.5], &labels(10, 12));
        let m = acc.finish();
        assert!((m.stop_accuracy - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.stop_margin_auc, 1.0);
        assert_eq!(m.best_offset_stop_accuracy, 1.0);
    }

    #[test]
    fn the_stop_probability_rule_weighs_stop_against_all_prefixes() {
        // Before the boundary STOP beats each prefix but not the four together.
        let mut acc = OfflineAccumulator::new(4);
        acc.add(&[1.0, 0.5, 0.5, 0.5, 0.5], &labels(10, 12));
        let m = acc.finish();
        assert_eq!((m.stop_accuracy, m.stop_probability_accuracy), (0.0, 1.0));
    }

    #[test]
    fn scores_ordered_as_the_priorities_rank_every_pair_right() {
        let p = labels(10, 12);
        let scores: Vec<f32> = p.rho.iter().map(|&r| r as f32).collect();
        let mut acc = OfflineAccumulator::new(4);
        acc.add(&scores, &p);
        assert_eq!(acc.finish().pairwise_accuracy, 1.0);
        let reversed: Vec<f32> = scores.iter().map(|s| -s).collect();
        let mut acc = OfflineAccumulator::new(4);
        acc.add(&reversed, &p);
        assert_eq!(acc.finish().pairwise_accuracy, 0.0);
    }
}
