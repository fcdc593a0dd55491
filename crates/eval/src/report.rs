//! Closed-loop metrics and the report: success per condition and micro-average in the
//! paper's Table 2 layout, closed-loop stop accuracy / precision / recall, mean prefix
//! length, decision throughput, a prefix-length histogram and Fig. 3-style timelines.

use crate::condition::Condition;
use crate::results::EpisodeResult;
use crate::task::Split;
use serde::Serialize;
use sparkvla_data::plot::Histogram;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write;

/// Metrics of one policy on one condition (or on all of them).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Cell {
    /// Episodes.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// Episodes that ended in an error (counted as failures).
    pub errors: usize,
    /// Subtask goals reached in order, of all subtasks.
    pub subtasks_reached: usize,
    /// Subtasks of all episodes.
    pub subtasks: usize,
    /// Decisions.
    pub decisions: usize,
    /// Decisions that chose STOP.
    pub stops: usize,
    /// Decisions where the goal held.
    pub done: usize,
    /// STOP chosen where the goal held.
    pub true_stops: usize,
    /// Decisions whose STOP-or-not matched the goal.
    pub stop_correct: usize,
    /// Sum of chosen prefix lengths (non-STOP decisions).
    pub prefix_sum: usize,
    /// Non-STOP decisions with the gripper farther than [`FAR_METRES`] from what the
    /// subtask works towards, and the sum of their prefixes.
    pub far_prefixes: usize,
    /// See [`Cell::far_prefixes`].
    pub far_prefix_sum: usize,
    /// Non-STOP decisions within [`NEAR_METRES`], and the sum of their prefixes.
    pub near_prefixes: usize,
    /// See [`Cell::near_prefixes`].
    pub near_prefix_sum: usize,
    /// Seconds spent deciding.
    pub decision_seconds: f64,
}

impl Cell {
    fn add(&mut self, result: &EpisodeResult) {
        self.episodes += 1;
        self.successes += usize::from(result.success);
        self.errors += usize::from(result.error.is_some());
        self.subtasks_reached += result.reached;
        self.subtasks += result.subtasks;
        for d in &result.decisions {
            self.decisions += 1;
            let stop = d.chosen == 0;
            self.stops += usize::from(stop);
            self.done += usize::from(d.done);
            self.true_stops += usize::from(stop && d.done);
            self.stop_correct += usize::from(stop == d.done);
            if !stop {
                self.prefix_sum += d.chosen;
                match d.focus_distance {
                    Some(m) if m > FAR_METRES => {
                        self.far_prefixes += 1;
                        self.far_prefix_sum += d.chosen;
                    }
                    Some(m) if m <= NEAR_METRES => {
                        self.near_prefixes += 1;
                        self.near_prefix_sum += d.chosen;
                    }
                    _ => {}
                }
            }
        }
        self.decision_seconds += result.decision_seconds;
    }

    /// Success rate in percent.
    pub fn success_rate(&self) -> f64 {
        percent(self.successes, self.episodes)
    }

    /// Closed-loop stop accuracy, precision and recall in percent.
    pub fn stop_metrics(&self) -> (f64, f64, f64) {
        (
            percent(self.stop_correct, self.decisions),
            percent(self.true_stops, self.stops),
            percent(self.true_stops, self.done),
        )
    }

    /// Mean prefix length of non-STOP decisions.
    pub fn mean_prefix(&self) -> f64 {
        let prefixes = self.decisions - self.stops;
        if prefixes == 0 { 0.0 } else { self.prefix_sum as f64 / prefixes as f64 }
    }

    /// Mean prefix of non-STOP decisions far from and near what the subtask works towards
    /// (the paper's Fig. 3: long prefixes in free space, short ones at contact); `None`
    /// where no decision fell in the band.
    pub fn far_near_prefix(&self) -> (Option<f64>, Option<f64>) {
        let mean = |sum: usize, n: usize| (n > 0).then(|| sum as f64 / n as f64);
        (mean(self.far_prefix_sum, self.far_prefixes), mean(self.near_prefix_sum, self.near_prefixes))
    }

    /// Decisions per second of deciding time (`None` when too fast to time).
    pub fn decisions_per_second(&self) -> Option<f64> {
        (self.decision_seconds > 1e-6).then(|| self.decisions as f64 / self.decision_seconds)
    }
}

/// Beyond this distance (metres) the gripper is "far" from the subtask's object or target.
pub const FAR_METRES: f32 = 0.15;
/// Within this distance it is "near".
pub const NEAR_METRES: f32 = 0.05;

fn percent(part: usize, whole: usize) -> f64 {
    if whole == 0 { 0.0 } else { 100.0 * part as f64 / whole as f64 }
}

/// Per policy: per condition, and the micro-average over all episodes.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Report {
    /// `policy → condition → cell`.
    pub cells: BTreeMap<String, BTreeMap<String, Cell>>,
    /// `policy → all conditions`.
    pub overall: BTreeMap<String, Cell>,
    /// `policy → prefix length → count`.
    pub prefix_counts: BTreeMap<String, BTreeMap<usize, u64>>,
    /// The splits the cases come from (`test` alone for held-out figures).
    pub splits: BTreeSet<Split>,
    /// Set when a merge published fewer episodes than its settings call for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub partial: Option<Coverage>,
}

/// How many of the episodes an evaluation's settings call for a report holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Coverage {
    /// Episodes present.
    pub present: usize,
    /// Episodes the settings call for.
    pub expected: usize,
}

impl Report {
    /// Aggregates results.
    pub fn new(results: &[EpisodeResult]) -> Self {
        let mut report = Self::default();
        for result in results {
            let policy = result.policy.clone();
            report
                .cells
                .entry(policy.clone())
                .or_default()
                .entry(result.key.condition.name().into())
                .or_default()
                .add(result);
            report.overall.entry(policy.clone()).or_default().add(result);
            report.splits.insert(result.key.split);
            let counts = report.prefix_counts.entry(policy).or_default();
            for d in &result.decisions {
                *counts.entry(d.chosen).or_default() += 1;
            }
        }
        report
    }

    /// The success table (the paper's Table 2 layout) and the stop metrics, as Markdown.
    pub fn markdown(&self) -> String {
        let mut out = String::new();
        let w = &mut out;
        if let Some(Coverage { present, expected }) = self.partial {
            let _ =
                writeln!(w, "**partial: {present} of {expected} episodes** (merged with --allow-partial)\n");
        }
        let splits: Vec<&str> = self.splits.iter().map(|s| s.name()).collect();
        let _ = writeln!(
            w,
            "Success rate (%) per condition on {} cases, micro-averaged over all episodes:\n",
            splits.join(" + ")
        );
        let mut header = String::from("| Policy |");
        let mut rule = String::from("|---|");
        for c in Condition::ALL {
            let _ = write!(header, " {} |", c.title());
            rule.push_str("---:|");
        }
        let _ = writeln!(w, "{header} Avg. |\n{rule}---:|");
        for (policy, cells) in &self.cells {
            let mut row = format!("| {policy} |");
            for c in Condition::ALL {
                match cells.get(c.name()) {
                    Some(cell) => {
                        let _ = write!(
                            row,
                            " {:.1} ({}/{}) |",
                            cell.success_rate(),
                            cell.successes,
                            cell.episodes
                        );
                    }
                    None => row.push_str(" – |"),
                }
            }
            let all = &self.overall[policy];
            let _ = writeln!(w, "{row} {:.1} ({}/{}) |", all.success_rate(), all.successes, all.episodes);
        }
        let _ = writeln!(
            w,
            "\nClosed-loop decisions (the stop ground truth is the subtask's goal predicate at the decision):\n"
        );
        let _ = writeln!(
            w,
            "| Policy | Subtasks reached | Decisions | Stop Acc. | Stop Prec. | Stop Rec. | Mean prefix | Prefix far / near | Decisions/s | Errors |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
        );
        for (policy, all) in &self.overall {
            let (accuracy, precision, recall) = all.stop_metrics();
            let rate = all.decisions_per_second().map_or_else(|| "–".to_string(), |r| format!("{r:.1}"));
            let (far, near) = all.far_near_prefix();
            let band = |m: Option<f64>| m.map_or_else(|| "–".to_string(), |m| format!("{m:.1}"));
            let _ = writeln!(
                w,
                "| {policy} | {:.1} % ({}/{}) | {} | {accuracy:.1} | {precision:.1} | {recall:.1} | {:.1} | {} / {} | {rate} | {} |",
                percent(all.subtasks_reached, all.subtasks),
                all.subtasks_reached,
                all.subtasks,
                all.decisions,
                all.mean_prefix(),
                band(far),
                band(near),
                all.errors
            );
        }
        let _ = writeln!(
            w,
            "\nPrefix far / near: mean prefix of the decisions with the fingertips more than {:.0} cm from / within {:.0} cm of what the subtask works towards (its object or handle, then its target).",
            FAR_METRES * 100.0,
            NEAR_METRES * 100.0
        );
        out
    }

    /// The prefix-length histogram of one policy (STOP is bin "STOP").
    pub fn histogram(&self, policy: &str, horizon: usize) -> Histogram {
        let counts = self.prefix_counts.get(policy).cloned().unwrap_or_default();
        let mut bins = vec!["STOP".to_string()];
        let mut values = vec![counts.get(&0).copied().unwrap_or(0)];
        // Bins of 5 actions keep the plot readable at H = 50.
        let width = 5;
        for start in (1..=horizon).step_by(width) {
            let end = (start + width - 1).min(horizon);
            bins.push(format!("{start}-{end}"));
            values.push((start..=end).map(|n| counts.get(&n).copied().unwrap_or(0)).sum());
        }
        Histogram {
            title: format!("{policy}: chosen candidate per decision"),
            x_label: "prefix length".into(),
            bins,
            counts: values,
        }
    }
}

/// A Fig. 3-style timeline of one episode: the softmax over `[STOP, 1..H]` per decision as
/// a heat map (candidates up, decisions across), the chosen candidate marked, and the steps
/// where a subtask ended. Needs an episode whose decisions kept their softmax.
pub fn timeline_svg(result: &EpisodeResult) -> Option<String> {
    let rows: Vec<&Vec<f32>> = result.decisions.iter().map(|d| d.softmax.as_ref()).collect::<Option<_>>()?;
    let candidates = rows.first()?.len();
    // Results from elsewhere (a merge) may not fit a plot of this width.
    if rows.iter().any(|r| r.len() != candidates) || result.decisions.iter().any(|d| d.chosen >= candidates) {
        return None;
    }
    let (cell_w, cell_h) = (8.0f64, 4.0f64);
    let (left, top) = (60.0, 40.0);
    let width = left + cell_w * rows.len() as f64 + 20.0;
    let height = top + cell_h * candidates as f64 + 60.0;
    let mut svg = String::new();
    let _ = writeln!(
        svg,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" font-size="11">"#
    );
    let _ = writeln!(
        svg,
        r#"<text x="{left}" y="16">{} {} case {} — {} ({})</text>"#,
        result.policy,
        result.key.condition.name(),
        result.key.case,
        if result.success { "success" } else { "failure" },
        xml(&result.instruction)
    );
    let y_of = |candidate: usize| top + cell_h * (candidates - 1 - candidate) as f64;
    for (i, (row, decision)) in rows.iter().zip(&result.decisions).enumerate() {
        let x = left + cell_w * i as f64;
        for (candidate, p) in row.iter().enumerate() {
            let shade = (255.0 * (1.0 - f64::from(p.clamp(0.0, 1.0)).sqrt())) as u8;
            let _ = writeln!(
                svg,
                r#"<rect x="{x}" y="{}" width="{cell_w}" height="{cell_h}" fill="rgb({shade},{shade},255)"/>"#,
                y_of(candidate)
            );
        }
        let colour = if decision.chosen == 0 { "#d62728" } else { "#111" };
        let _ = writeln!(
            svg,
            r#"<rect x="{x}" y="{}" width="{cell_w}" height="{cell_h}" fill="none" stroke="{colour}" stroke-width="1.5"/>"#,
            y_of(decision.chosen)
        );
        if i > 0 && result.decisions[i - 1].subtask != decision.subtask {
            let bottom = top + cell_h * candidates as f64;
            let _ = writeln!(
                svg,
                r##"<line x1="{x}" y1="{top}" x2="{x}" y2="{bottom}" stroke="#2ca02c" stroke-width="2"/>"##
            );
        }
    }
    let bottom = top + cell_h * candidates as f64;
    let _ = writeln!(svg, r#"<text x="4" y="{}">STOP</text>"#, y_of(0) + cell_h);
    let _ = writeln!(svg, r#"<text x="4" y="{}">n = {}</text>"#, top + cell_h, candidates - 1);
    let _ = writeln!(
        svg,
        r##"<text x="{left}" y="{}">decisions →  (outlined: chosen, red = STOP; green lines: subtask switches)</text>"##,
        bottom + 20.0
    );
    svg.push_str("</svg>\n");
    Some(svg)
}

fn xml(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::results::{DecisionRecord, EpisodeKey};

    fn episode(condition: Condition, success: bool, decisions: &[(usize, bool)]) -> EpisodeResult {
        let key = EpisodeKey { condition, case: 0, rollout: 0, split: Split::Test };
        let mut r = EpisodeResult::new(key, "selector".into(), &condition.task(Split::Test, 0), 0);
        r.success = success;
        r.decisions = decisions
            .iter()
            .enumerate()
            .map(|(i, &(chosen, done))| DecisionRecord {
                step: i,
                subtask: 0,
                chosen,
                done,
                focus_distance: Some(if i == 0 { 0.3 } else { 0.01 }),
                softmax: None,
            })
            .collect();
        r
    }

    #[test]
    fn success_and_stop_metrics_count_what_happened() {
        let results = [
            episode(Condition::Ideal, true, &[(10, false), (0, true)]),
            episode(Condition::Ideal, false, &[(0, false), (20, true)]),
            episode(Condition::Mix, true, &[(0, true)]),
        ];
        let report = Report::new(&results);
        let ideal = &report.cells["selector"]["ideal"];
        assert_eq!((ideal.episodes, ideal.successes), (2, 1));
        let all = &report.overall["selector"];
        assert_eq!(all.success_rate(), 100.0 * 2.0 / 3.0);
        let (accuracy, precision, recall) = all.stop_metrics();
        // Decisions: (10,F) ok, (0,T) ok, (0,F) wrong, (20,T) wrong, (0,T) ok.
        assert_eq!(accuracy, 60.0);
        assert!((precision - 200.0 / 3.0).abs() < 1e-9);
        assert!((recall - 200.0 / 3.0).abs() < 1e-9);
        assert_eq!(all.mean_prefix(), 15.0);
        // The first decision of each episode is 30 cm away, the others 1 cm.
        assert_eq!(all.far_near_prefix(), (Some(10.0), Some(20.0)));
        let table = report.markdown();
        assert!(table.contains("| 15.0 | 10.0 / 20.0 |"), "{table}");
        // A timeline needs every decision's softmax, and a chosen candidate inside it.
        let mut timeline = episode(Condition::Ideal, true, &[(1, false), (0, true)]);
        assert!(timeline_svg(&timeline).is_none());
        for d in &mut timeline.decisions {
            d.softmax = Some(vec![0.5, 0.5]);
        }
        assert!(timeline_svg(&timeline).unwrap().contains("<svg"));
        timeline.decisions[0].chosen = 7;
        assert!(timeline_svg(&timeline).is_none(), "a chosen candidate outside the softmax");
        assert!(
            table.contains("| selector | 50.0 (1/2) | – | – | – | – | 100.0 (1/1) | 66.7 (2/3) |"),
            "{table}"
        );
    }
}
