//! `PHASE/metrics.jsonl`: one line per logged optimizer step and per validation;
//! and the loss-curve plot drawn from it.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::config::Phase;
use crate::error::{Result, TrainError};
use sparkvla_data::plot::{LineChart, Series};

/// File name of the metrics log in a phase directory.
pub const METRICS: &str = "metrics.jsonl";
/// File name of the loss-curve plot in a phase directory.
pub const LOSS_PLOT: &str = "loss.svg";

/// One line of the log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Record {
    /// An optimizer step.
    Train(StepRecord),
    /// A validation pass after a step.
    Validation(ValidationRecord),
}

impl Record {
    /// The optimizer step the record belongs to.
    pub fn step(&self) -> u64 {
        match self {
            Self::Train(r) => r.step,
            Self::Validation(r) => r.step,
        }
    }
}

/// What one optimizer step measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    /// Phase.
    pub phase: Phase,
    /// Optimizer steps done, this one included.
    pub step: u64,
    /// Total loss, averaged over the micro-batches.
    pub loss: f64,
    /// `L_rank` (selector).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub rank: Option<f64>,
    /// `L_stop` (selector).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub stop: Option<f64>,
    /// Teacher-forced next-token accuracy (planner).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub token_accuracy: Option<f64>,
    /// Learning rate of the default group (the planner's; the selector's heads).
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Training throughput of this step.
    pub samples_per_s: f64,
}

/// Validation metrics after a step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValidationRecord {
    /// Phase.
    pub phase: Phase,
    /// Optimizer steps done.
    pub step: u64,
    /// The metrics, by name.
    pub metrics: serde_json::Map<String, serde_json::Value>,
}

/// Appends records to a phase's `metrics.jsonl`.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens the log of `phase_dir`, keeping only the records up to `step` (those a
    /// resumed run has already produced).
    pub fn open(phase_dir: &Path, step: u64) -> Result<Self> {
        let path = phase_dir.join(METRICS);
        let kept: Vec<Record> = read(&path)?.into_iter().filter(|r| r.step() <= step).collect();
        let mut text = String::new();
        for record in &kept {
            text.push_str(&serde_json::to_string(record).expect("records serialise"));
            text.push('\n');
        }
        std::fs::write(&path, text).map_err(|e| TrainError::io(&path, e))?;
        let file =
            std::fs::OpenOptions::new().append(true).open(&path).map_err(|e| TrainError::io(&path, e))?;
        Ok(Self { path, file })
    }

    /// Appends one record.
    pub fn append(&mut self, record: &Record) -> Result<()> {
        let mut line = serde_json::to_string(record).expect("records serialise");
        line.push('\n');
        self.file.write_all(line.as_bytes()).map_err(|e| TrainError::io(&self.path, e))
    }
}

/// Reads a metrics log; a missing file is an empty log.
pub fn read(path: &Path) -> Result<Vec<Record>> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(TrainError::io(path, e)),
    };
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line).map_err(|e| TrainError::config(path, format!("line {}: {e}", i + 1)))
        })
        .collect()
}

/// Draws `loss.svg` of a phase directory from its log; returns its path.
pub fn plot_losses(phase_dir: &Path, phase: Phase) -> Result<PathBuf> {
    let records = read(&phase_dir.join(METRICS))?;
    let mut loss = Vec::new();
    let mut rank = Vec::new();
    let mut stop = Vec::new();
    let mut validation = Vec::new();
    for record in &records {
        match record {
            Record::Train(r) => {
                let x = r.step as f64;
                loss.push((x, r.loss));
                rank.extend(r.rank.map(|v| (x, v)));
                stop.extend(r.stop.map(|v| (x, v)));
            }
            Record::Validation(r) => {
                if let Some(v) = r.metrics.get("loss").and_then(serde_json::Value::as_f64) {
                    validation.push((r.step as f64, v));
                }
            }
        }
    }
    let mut series = vec![Series { name: "loss".into(), points: loss }];
    for (name, points) in [("L_rank", rank), ("L_stop", stop), ("validation loss", validation)] {
        if !points.is_empty() {
            series.push(Series { name: name.into(), points });
        }
    }
    let chart = LineChart {
        title: format!("{phase} phase: training loss"),
        x_label: "optimizer step".into(),
        y_label: "loss".into(),
        series,
    };
    let path = phase_dir.join(LOSS_PLOT);
    std::fs::write(&path, chart.to_svg()).map_err(|e| TrainError::io(&path, e))?;
    Ok(path)
}
