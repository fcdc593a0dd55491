//! The planner's greedy commands against the annotated ones, once per segment from its
//! onset. The planner phase validates teacher-forced tokens; the closed loop executes what
//! greedy decoding writes, and a command that is not the suite's leaves the executor still.
//! The history in each prompt is the annotated one, so a mistake here is the planner's
//! alone, not one carried over from an earlier subtask as in the loop.

use std::collections::{BTreeMap, HashMap};

use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};
use sparkvla_data::SampleId;
use sparkvla_data::loader::ChunkSource;
use sparkvla_model::planner::Planner;
use sparkvla_model::preset::ModelPreset;
use sparkvla_model::tokenizer::CommandTokenizer;

use crate::batch::{onset_prompt, pixels};
use crate::corpus::Corpus;
use crate::error::Result;
use crate::trainer::for_each_batch;

/// Mistakes listed in a report, most frequent first.
const LISTED_MISTAKES: usize = 10;

/// How often the planner writes the annotated command.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GenerationReport {
    /// Segments whose onset was decoded.
    pub segments: u64,
    /// Share of them whose generated command is the annotated one, token for token.
    pub exact_match: f64,
    /// The same by the subtask's place in its episode (0: the first subtask).
    pub by_subtask: Vec<SubtaskMatch>,
    /// The most frequent wrong commands.
    pub mistakes: Vec<Mistake>,
}

/// Exact match of the segments at one place in their episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SubtaskMatch {
    /// The subtask's index `k` in its episode.
    pub subtask: usize,
    /// Segments at that index.
    pub segments: u64,
    /// Share of them generated exactly.
    pub exact_match: f64,
}

/// One wrong command and how often it was written.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Mistake {
    /// The annotated command.
    pub expected: String,
    /// What the planner wrote instead.
    pub generated: String,
    /// Segments with this pair.
    pub count: u64,
}

/// Running counts behind a [`GenerationReport`].
#[derive(Clone, Debug, Default)]
pub struct GenerationAccumulator {
    by_subtask: BTreeMap<usize, (u64, u64)>,
    mistakes: HashMap<(String, String), u64>,
}

impl GenerationAccumulator {
    /// Adds one segment: its index in the episode and the two commands as text.
    pub fn add(&mut self, subtask: usize, expected: &str, generated: &str, exact: bool) {
        let (segments, hits) = self.by_subtask.entry(subtask).or_default();
        *segments += 1;
        *hits += u64::from(exact);
        if !exact {
            *self.mistakes.entry((expected.to_owned(), generated.to_owned())).or_default() += 1;
        }
    }

    /// The report.
    pub fn finish(&self) -> GenerationReport {
        let segments: u64 = self.by_subtask.values().map(|(n, _)| n).sum();
        let hits: u64 = self.by_subtask.values().map(|(_, h)| h).sum();
        let share = |hits: u64, n: u64| if n == 0 { 0.0 } else { hits as f64 / n as f64 };
        let mut mistakes: Vec<Mistake> = self
            .mistakes
            .iter()
            .map(|((expected, generated), &count)| Mistake {
                expected: expected.clone(),
                generated: generated.clone(),
                count,
            })
            .collect();
        // Ties in a fixed order, so two runs of one checkpoint print one report.
        mistakes.sort_by(|a, b| {
            b.count.cmp(&a.count).then_with(|| (&a.expected, &a.generated).cmp(&(&b.expected, &b.generated)))
        });
        mistakes.truncate(LISTED_MISTAKES);
        GenerationReport {
            segments,
            exact_match: share(hits, segments),
            by_subtask: self
                .by_subtask
                .iter()
                .map(|(&subtask, &(n, h))| SubtaskMatch { subtask, segments: n, exact_match: share(h, n) })
                .collect(),
            mistakes,
        }
    }
}

impl GenerationReport {
    /// The report as a Markdown section body.
    pub fn markdown(&self) -> String {
        let mut out = format!(
            "greedy commands from each segment's onset, annotated history: **{:.1} %** exact ({} segments)\n\n| subtask k | segments | exact |\n|---:|---:|---:|\n",
            100.0 * self.exact_match,
            self.segments
        );
        for row in &self.by_subtask {
            out.push_str(&format!(
                "| {} | {} | {:.1} % |\n",
                row.subtask,
                row.segments,
                100.0 * row.exact_match
            ));
        }
        if !self.mistakes.is_empty() {
            out.push_str("\n| annotated | generated | segments |\n|---|---|---:|\n");
            for m in &self.mistakes {
                out.push_str(&format!("| {} | {} | {} |\n", m.expected, m.generated, m.count));
            }
        }
        out
    }
}

/// Decodes the planner's command greedily at the onset of every segment of `corpus`.
/// `progress` gets the segments per batch.
pub fn generate_commands(
    planner: &Planner,
    corpus: &Corpus,
    tokenizer: &CommandTokenizer,
    preset: &ModelPreset,
    episode_cache: usize,
    device: &Device,
    mut progress: impl FnMut(usize),
) -> Result<GenerationReport> {
    let loader = corpus.loader(episode_cache, ChunkSource::Recorded)?;
    let mut accumulator = GenerationAccumulator::default();
    // Greedy decoding takes one observation at a time; batches only bound the loads.
    for_each_batch(&loader, &segment_onsets(corpus), 16, |samples| {
        for sample in &samples {
            let pixels =
                pixels(&[sample.onset.images.as_slice()], preset.cameras, preset.vision.image_size, device)?;
            let prompt = onset_prompt(sample, tokenizer, preset.planner.state_bins)?;
            let prompt = Tensor::<2, Int>::from_data(
                TensorData::new(prompt.iter().map(|&t| i64::from(t)).collect::<Vec<_>>(), [1, prompt.len()]),
                device,
            );
            let generation =
                planner.generate(pixels, prompt, tokenizer.eos, preset.planner.max_command_tokens);
            let expected = tokenizer.command(&sample.command)?;
            let generated = tokenizer.decode(&generation.tokens)?;
            accumulator.add(
                sample.sample.segment_index.get() as usize,
                &tokenizer.decode(&expected)?,
                &generated,
                generation.tokens == expected,
            );
        }
        progress(samples.len());
        Ok(())
    })?;
    Ok(accumulator.finish())
}

/// One sample of each segment of `corpus` (its first in the table), in sample order: every
/// sample of a segment shares the onset the planner reads.
pub fn segment_onsets(corpus: &Corpus) -> Vec<SampleId> {
    let table = &corpus.labels.table;
    let mut firsts: HashMap<(u32, i64, i64), SampleId> = HashMap::new();
    for row in 0..table.len() {
        let key = (table.dataset_index[row], table.episode_index[row], table.segment_index[row]);
        firsts.entry(key).or_insert(SampleId(table.sample_id[row]));
    }
    let mut ids: Vec<SampleId> = firsts.into_values().collect();
    ids.sort_unstable_by_key(|id| id.0);
    ids
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_match_is_counted_per_subtask_and_mistakes_by_frequency() {
        let mut acc = GenerationAccumulator::default();
        acc.add(0, "open the left drawer", "open the left drawer", true);
        acc.add(1, "close the left drawer", "open the left drawer", false);
        acc.add(1, "close the left drawer", "open the left drawer", false);
        acc.add(1, "close the left drawer", "close the left drawer", true);
        acc.add(2, "put the red cube in the left compartment", "put the red cube in the", false);
        let report = acc.finish();
        assert_eq!(report.segments, 5);
        assert!((report.exact_match - 0.4).abs() < 1e-12);
        let by: Vec<_> = report.by_subtask.iter().map(|r| (r.subtask, r.segments)).collect();
        assert_eq!(by, [(0, 1), (1, 3), (2, 1)]);
        assert!((report.by_subtask[1].exact_match - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(report.mistakes[0].count, 2);
        assert_eq!(report.mistakes[0].expected, "close the left drawer");
        assert_eq!(report.mistakes.len(), 2);
        assert!(report.markdown().contains("| 1 | 3 | 33.3 % |"));
    }
}
