//! What `eval offline` reports besides the metrics, to tell why a selector decides as it
//! does: where the pruning looks, and whether the command is read at all.
//!
//! - **coordinate spread**: the pruning coordinates over the scored samples — their
//!   standard deviation across samples (does the anchor or the image move them?) and the
//!   box they cover (do they look beyond the centre of the grid?);
//! - **command swap**: each sample scored again with `c_k` replaced by the record's next
//!   command `c_{k+1}` (same images, state, chunk and anchor): a selector that binds the
//!   command to the scene changes its stop margin `s_0 − max s_n`, and some decisions.

use serde::{Deserialize, Serialize};

/// Running sums of the diagnostics.
#[derive(Clone, Debug, Default)]
pub struct DiagnosticsAccumulator {
    coordinate_sum: Vec<f64>,
    coordinate_square_sum: Vec<f64>,
    coordinate_rows: u64,
    low: [f64; 2],
    high: [f64; 2],
    swapped: u64,
    margin_change: f64,
    margin_magnitude: f64,
    flipped: u64,
}

/// The diagnostics of one evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// Standard deviation of each pruning coordinate across samples, averaged over
    /// cameras, points and axes (0: the coordinates ignore their inputs).
    pub coordinate_std: f64,
    /// Smallest and largest `x` of any pruning coordinate, in `[0, 1]`.
    pub coordinate_x_range: [f64; 2],
    /// Smallest and largest `y`.
    pub coordinate_y_range: [f64; 2],
    /// Samples whose record has a next command, scored again with it.
    pub swapped_samples: u64,
    /// Mean `|Δ(s_0 − max s_n)|` under the swap.
    pub swap_margin_change: f64,
    /// Mean `|s_0 − max s_n|` of the same samples, for scale.
    pub mean_abs_margin: f64,
    /// Share of swapped samples whose decision (STOP or not) flips.
    pub swap_flip_rate: f64,
}

impl DiagnosticsAccumulator {
    /// An empty accumulator.
    pub fn new() -> Self {
        Self { low: [f64::INFINITY; 2], high: [f64::NEG_INFINITY; 2], ..Self::default() }
    }

    /// Adds the coordinates of one batch, `[b, c, K, 2]` flattened row-major with
    /// `per_sample = c·K·2` values per sample.
    pub fn add_coordinates(&mut self, values: &[f32], per_sample: usize) {
        if self.coordinate_sum.is_empty() {
            self.coordinate_sum = vec![0.0; per_sample];
            self.coordinate_square_sum = vec![0.0; per_sample];
        }
        assert_eq!(self.coordinate_sum.len(), per_sample, "one coordinate layout per evaluation");
        for row in values.chunks(per_sample) {
            for (i, &v) in row.iter().enumerate() {
                let v = f64::from(v);
                self.coordinate_sum[i] += v;
                self.coordinate_square_sum[i] += v * v;
                self.low[i % 2] = self.low[i % 2].min(v);
                self.high[i % 2] = self.high[i % 2].max(v);
            }
            self.coordinate_rows += 1;
        }
    }

    /// Adds one swapped sample: its stop margin before and after the swap.
    pub fn add_swap(&mut self, margin: f32, swapped_margin: f32) {
        self.swapped += 1;
        self.margin_change += f64::from((swapped_margin - margin).abs());
        self.margin_magnitude += f64::from(margin.abs());
        // STOP wins ties, as in `decide`.
        self.flipped += u64::from((margin >= 0.0) != (swapped_margin >= 0.0));
    }

    /// The diagnostics so far.
    pub fn finish(&self) -> Diagnostics {
        let n = self.coordinate_rows.max(1) as f64;
        let std = if self.coordinate_sum.is_empty() {
            0.0
        } else {
            let variances = self.coordinate_sum.iter().zip(&self.coordinate_square_sum).map(|(s, q)| {
                let mean = s / n;
                (q / n - mean * mean).max(0.0).sqrt()
            });
            variances.sum::<f64>() / self.coordinate_sum.len() as f64
        };
        let range = |axis: usize| {
            if self.coordinate_rows == 0 { [0.0, 0.0] } else { [self.low[axis], self.high[axis]] }
        };
        let swapped = self.swapped.max(1) as f64;
        Diagnostics {
            coordinate_std: std,
            coordinate_x_range: range(0),
            coordinate_y_range: range(1),
            swapped_samples: self.swapped,
            swap_margin_change: self.margin_change / swapped,
            mean_abs_margin: self.margin_magnitude / swapped,
            swap_flip_rate: self.flipped as f64 / swapped,
        }
    }
}

/// `s_0 − max s_n` over the valid prefixes; `+∞` when STOP is the only valid candidate.
pub fn stop_margin(scores: &[f32], valid: &[bool]) -> f32 {
    let best = scores
        .iter()
        .zip(valid)
        .skip(1)
        .filter(|(_, ok)| **ok)
        .map(|(s, _)| *s)
        .fold(f32::NEG_INFINITY, f32::max);
    scores[0] - best
}

impl Diagnostics {
    /// A Markdown table.
    pub fn markdown(&self) -> String {
        let rows = [
            ("pruning coordinates: std across samples", format!("{:.4}", self.coordinate_std)),
            (
                "pruning coordinates: x and y ranges",
                format!(
                    "[{:.2}, {:.2}] × [{:.2}, {:.2}]",
                    self.coordinate_x_range[0],
                    self.coordinate_x_range[1],
                    self.coordinate_y_range[0],
                    self.coordinate_y_range[1]
                ),
            ),
            ("command swap (c_k → c_k+1): samples", self.swapped_samples.to_string()),
            (
                "command swap: mean |Δ(s_0 − max s_n)| (mean |s_0 − max s_n|)",
                format!("{:.3} ({:.3})", self.swap_margin_change, self.mean_abs_margin),
            ),
            ("command swap: decisions flipped", format!("{:.1} %", 100.0 * self.swap_flip_rate)),
        ];
        let mut text = String::from("| diagnostic | value |\n|---|---|\n");
        for (name, value) in rows {
            text.push_str(&format!("| {name} | {value} |\n"));
        }
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coordinates_that_never_move_have_no_spread() {
        let mut acc = DiagnosticsAccumulator::new();
        acc.add_coordinates(&[0.2, 0.8, 0.2, 0.8], 2);
        let still = acc.finish();
        assert_eq!(still.coordinate_std, 0.0);
        let (x, y) = (f64::from(0.2f32), f64::from(0.8f32));
        assert_eq!((still.coordinate_x_range, still.coordinate_y_range), ([x, x], [y, y]));
        acc.add_coordinates(&[0.4, 0.8], 2);
        let moved = acc.finish();
        // x is 0.2, 0.2, 0.4: std √(0.08/9) ≈ 0.0943; y never moves. Averaged over the axes.
        assert!(
            (moved.coordinate_std - (0.08f64 / 9.0).sqrt() / 2.0).abs() < 1e-6,
            "{}",
            moved.coordinate_std
        );
    }

    #[test]
    fn a_swap_that_crosses_zero_flips_the_decision() {
        let mut acc = DiagnosticsAccumulator::new();
        acc.add_swap(1.0, -0.5);
        acc.add_swap(2.0, 2.0);
        let d = acc.finish();
        assert_eq!(d.swapped_samples, 2);
        assert_eq!(d.swap_flip_rate, 0.5);
        assert_eq!(d.swap_margin_change, 0.75);
        assert_eq!(stop_margin(&[1.0, 3.0, 0.5], &[true, false, true]), 0.5);
    }
}
