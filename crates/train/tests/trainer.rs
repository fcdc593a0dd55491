//! The training loop on a generated mini dataset: resuming is exact, non-finite
//! values stop the run with the last checkpoint intact, and bad inputs are refused
//! before any compute.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

use sparkvla_data::Dataset;
use sparkvla_data::labels::{LabelBuilder, LabelConfig, LabelSet};
use sparkvla_data::synth::{self, SynthConfig, SynthKind};
use sparkvla_train::checkpoint::{self, step_name};
use sparkvla_train::metrics::{self, Record, StepRecord};
use sparkvla_train::{Monitor, Phase, RunConfig, TrainError};

/// Writes a small mixed dataset and its labels (horizon `horizon`) under `root`.
fn fixture(root: &Path, horizon: usize) -> PathBuf {
    let data = root.join("data");
    let config = SynthConfig { episodes: 6, kind: SynthKind::Mixed, seed: 11, ..SynthConfig::default() };
    synth::write_dataset(&data, &config, &|| {}).unwrap();
    let datasets = vec![Dataset::open(&data).unwrap()];
    let label_config = LabelConfig { horizon, ..LabelConfig::default() };
    let report = LabelBuilder::new(&label_config).build(&datasets).unwrap();
    let labels = root.join(format!("labels-h{horizon}"));
    LabelSet::from_build(report, &label_config, &datasets, &[data.display().to_string()])
        .write(&labels)
        .unwrap();
    labels
}

fn config(labels: &Path, run_dir: &Path, extra: &[&str]) -> RunConfig {
    let mut overrides = vec![
        format!("data.labels={}", labels.display()),
        format!("data.validation={}", labels.display()),
        format!("train.run_dir={}", run_dir.display()),
        "train.pretrain.steps=4".into(),
        "train.pretrain.batch=4".into(),
        "train.pretrain.warmup=1".into(),
        "train.planner.steps=4".into(),
        "train.planner.batch=4".into(),
        "train.planner.warmup=1".into(),
        "train.selector.steps=4".into(),
        "train.selector.batch=4".into(),
        "train.selector.accumulation=2".into(),
        "train.selector.warmup=1".into(),
        "train.checkpoint_every=2".into(),
        "train.validate_every=0".into(),
        "train.validation_samples=8".into(),
    ];
    overrides.extend(extra.iter().map(|s| s.to_string()));
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/mini.toml");
    RunConfig::load(&path, &overrides).unwrap()
}

/// Records the steps and raises the stop flag after the listed ones.
struct StopAfter {
    at: Vec<(Phase, u64)>,
    flag: AtomicBool,
    seen: Mutex<Vec<(Phase, u64)>>,
}

impl StopAfter {
    fn new(at: &[(Phase, u64)]) -> Self {
        Self { at: at.to_vec(), flag: AtomicBool::new(false), seen: Mutex::new(Vec::new()) }
    }
}

impl Monitor for StopAfter {
    fn phase_started(&self, _phase: Phase, _done: u64, _total: u64) {}
    fn step(&self, record: &StepRecord) {
        self.seen.lock().unwrap().push((record.phase, record.step));
        if self.at.contains(&(record.phase, record.step)) {
            self.flag.store(true, Ordering::SeqCst);
        }
    }
    fn message(&self, _text: &str) {}
    fn phase_finished(&self, _phase: Phase) {}
}

/// burn seeds its CPU backend's generator process-wide, so two of these tests training at
/// once would draw each other's initial weights: one run at a time.
static ONE_RUN_AT_A_TIME: Mutex<()> = Mutex::new(());

fn train(config: &RunConfig, monitor: &StopAfter) -> sparkvla_train::Result<sparkvla_train::RunSummary> {
    let _alone = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    sparkvla_train::train(config, monitor, &monitor.flag)
}

fn resume(run_dir: &Path, monitor: &StopAfter) -> sparkvla_train::Result<sparkvla_train::RunSummary> {
    let _alone = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    sparkvla_train::resume(run_dir, &[], monitor, &monitor.flag)
}

fn losses(phase_dir: &Path) -> Vec<(u64, f64)> {
    metrics::read(&phase_dir.join(metrics::METRICS))
        .unwrap()
        .into_iter()
        .filter_map(|r| match r {
            Record::Train(r) => Some((r.step, r.loss)),
            Record::Validation(_) => None,
        })
        .collect()
}

/// Every tensor of a safetensors file by name: dtype, shape and raw bytes.
fn tensors(file: &[u8]) -> std::collections::BTreeMap<String, (String, Vec<usize>, Vec<u8>)> {
    safetensors::SafeTensors::deserialize(file)
        .unwrap()
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            (name, (format!("{:?}", view.dtype()), view.shape().to_vec(), view.data().to_vec()))
        })
        .collect()
}

fn bytes(path: PathBuf) -> Vec<u8> {
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn interrupted_and_resumed_runs_match_a_straight_run_bit_for_bit() {
    let root = tempfile::tempdir().unwrap();
    let labels = fixture(root.path(), 50);
    let straight = root.path().join("straight");
    let summary = train(&config(&labels, &straight, &[]), &StopAfter::new(&[])).unwrap();
    assert!(!summary.interrupted());
    assert_eq!(summary.phases.len(), 3);

    // Stopped after pretraining step 2, then after planner step 2, then after selector
    // step 2 (mid-way through its accumulation-sized batches), and resumed each time.
    let pieces = root.path().join("pieces");
    let first = train(&config(&labels, &pieces, &[]), &StopAfter::new(&[(Phase::Pretrain, 2)])).unwrap();
    assert!(first.interrupted());
    assert_eq!(first.phases[0].step, 2);
    for phase in [Phase::Planner, Phase::Selector] {
        let next = resume(&pieces, &StopAfter::new(&[(phase, 2)])).unwrap();
        assert!(next.interrupted());
    }
    let monitor = StopAfter::new(&[]);
    let third = resume(&pieces, &monitor).unwrap();
    assert!(!third.interrupted());
    assert_eq!(*monitor.seen.lock().unwrap(), vec![(Phase::Selector, 3), (Phase::Selector, 4)]);

    for phase in ["pretrain", "planner", "selector"] {
        let (a, b) = (straight.join(phase), pieces.join(phase));
        assert_eq!(losses(&a), losses(&b), "{phase} losses differ");
        assert_eq!(losses(&a).len(), 4);
        // The optimizer's file lists parameters in hash order, so it is checked through
        // what it determines: the losses of the steps after resuming, and these weights.
        let weights =
            |dir: &Path| bytes(checkpoint::checkpoints_dir(dir).join(step_name(4)).join(checkpoint::WEIGHTS));
        assert_eq!(tensors(&weights(&a)), tensors(&weights(&b)), "{phase} weights differ after resuming");
        assert!(a.join(metrics::LOSS_PLOT).is_file());
    }
    let saved = RunConfig::load(&straight.join("config.toml"), &[]).unwrap();
    assert_eq!(saved, config(&labels, &straight, &[]));

    // A finished run resumes to nothing.
    let monitor = StopAfter::new(&[]);
    resume(&straight, &monitor).unwrap();
    assert!(monitor.seen.lock().unwrap().is_empty());
    assert!(matches!(
        train(&config(&labels, &straight, &[]), &StopAfter::new(&[])),
        Err(TrainError::Config { .. })
    ));
}

#[test]
fn a_diverging_run_stops_naming_the_step_and_keeps_its_last_checkpoint() {
    let root = tempfile::tempdir().unwrap();
    let labels = fixture(root.path(), 50);
    let run = root.path().join("run");
    let overrides = [
        "train.planner.steps=1",
        "train.selector.steps=6",
        "train.selector.warmup=0",
        "train.selector.lr.heads=1e30",
        "train.selector.lr.coordinates=1e30",
        "train.checkpoint_every=1",
    ];
    let error = train(&config(&labels, &run, &overrides), &StopAfter::new(&[])).unwrap_err();
    let TrainError::NonFinite { step, ref last_checkpoint, .. } = error else {
        panic!("expected a non-finite stop, got {error}");
    };
    assert!(step >= 2, "the first step starts from finite weights");
    let dir = checkpoint::last(&run.join("selector")).unwrap().expect("a checkpoint before the failure");
    assert_eq!(checkpoint::read_state(&dir).unwrap().step, step - 1);
    assert_eq!(last_checkpoint, &dir.display().to_string());
    assert!(error.to_string().contains(&format!("step {step}")), "{error}");
    assert!(dir.join(checkpoint::WEIGHTS).is_file() && dir.join(checkpoint::OPTIMIZER).is_file());
}

#[test]
fn labels_of_another_horizon_are_refused_before_any_compute() {
    let root = tempfile::tempdir().unwrap();
    let labels = fixture(root.path(), 10);
    let run = root.path().join("run");
    let error = train(&config(&labels, &run, &[]), &StopAfter::new(&[])).unwrap_err();
    let message = error.to_string();
    assert!(message.contains("horizon 10") && message.contains("model.horizon"), "{message}");
    assert!(!run.join("planner").exists(), "nothing ran");
}

#[test]
fn scene_questions_on_datasets_without_simulator_state_are_refused_before_any_compute() {
    let root = tempfile::tempdir().unwrap();
    let labels = fixture(root.path(), 50);
    let run = root.path().join("run");
    let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/scene.robocerebra-mini.toml");
    let overrides = [
        "train.planner.question_share=0.25".to_owned(),
        format!("train.planner.scene_questions={}", scene.display()),
    ];
    let overrides: Vec<&str> = overrides.iter().map(String::as_str).collect();
    let message = train(&config(&labels, &run, &overrides), &StopAfter::new(&[])).unwrap_err().to_string();
    assert!(
        message.contains("names no object") && message.contains("scene.robocerebra-mini.toml"),
        "{message}"
    );
    assert!(!run.join("pretrain").exists(), "nothing ran");
}

#[test]
fn a_lora_planner_phase_saves_its_adapters_and_feeds_the_selector_phase() {
    let root = tempfile::tempdir().unwrap();
    let labels = fixture(root.path(), 50);
    let run = root.path().join("run");
    let overrides = [
        "train.phases=[\"planner\", \"selector\"]",
        "train.planner.mode=lora",
        "train.planner.steps=2",
        "train.selector.steps=2",
    ];
    let summary = train(&config(&labels, &run, &overrides), &StopAfter::new(&[])).unwrap();
    assert_eq!(summary.phases.len(), 2);
    let planner = checkpoint::last(&run.join("planner")).unwrap().unwrap();
    let weights = bytes(planner.join(checkpoint::WEIGHTS));
    let names: Vec<String> = safetensors::SafeTensors::deserialize(&weights)
        .unwrap()
        .names()
        .into_iter()
        .map(String::from)
        .collect();
    assert!(names.iter().any(|n| n.contains(".lora.")), "no adapters saved: {names:?}");
    let selector = checkpoint::last(&run.join("selector")).unwrap().unwrap();
    // The run's own planner is recorded relative to the run, so the run can move.
    let state = checkpoint::read_state(&selector).unwrap();
    assert!(state.planner_weights.as_deref().is_some_and(Path::is_relative), "{state:?}");
    assert_eq!(state.planner(&selector).unwrap(), Some(planner));
}

/// f32 values of a safetensors file by name.
fn floats(file: &[u8]) -> std::collections::BTreeMap<String, Vec<f32>> {
    tensors(file)
        .into_iter()
        .map(|(name, (_, _, data))| {
            (name, data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
        })
        .collect()
}

#[test]
fn the_planner_phase_starts_from_the_pretrained_weights() {
    let root = tempfile::tempdir().unwrap();
    let labels = fixture(root.path(), 50);
    let run = root.path().join("run");
    // A learning rate too small to move anything: the planner ends where it started.
    let overrides =
        ["train.phases=[\"pretrain\", \"planner\"]", "train.planner.steps=1", "train.planner.lr=1e-20"];
    let summary = train(&config(&labels, &run, &overrides), &StopAfter::new(&[])).unwrap();
    assert_eq!(summary.phases.len(), 2);
    let last = |phase: &str| checkpoint::last(&run.join(phase)).unwrap().unwrap().join(checkpoint::WEIGHTS);
    let pretrained = floats(&bytes(last("pretrain")));
    let planner = floats(&bytes(last("planner")));
    assert!(pretrained.keys().any(|k| k.starts_with("action_head.")), "the pretraining head is saved");
    let mut compared = 0;
    for (name, values) in &planner {
        let from =
            pretrained.get(&format!("planner.{name}")).unwrap_or_else(|| panic!("{name} not pretrained"));
        let worst = values.iter().zip(from).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "{name} differs from its pretrained value by {worst}");
        compared += 1;
    }
    assert!(compared > 10, "only {compared} tensors compared");
    // And pretraining moved them away from a fresh start (seeded, so a second run starts alike).
    let fresh = root.path().join("fresh");
    let fresh_overrides = ["train.phases=[\"planner\"]", "train.planner.steps=1", "train.planner.lr=1e-20"];
    train(&config(&labels, &fresh, &fresh_overrides), &StopAfter::new(&[])).unwrap();
    let fresh =
        floats(&bytes(checkpoint::last(&fresh.join("planner")).unwrap().unwrap().join(checkpoint::WEIGHTS)));
    let patch = "vision_tower.embeddings.patch_embedding.weight";
    assert_ne!(fresh[patch], planner[patch], "pretraining changed the vision tower");
}

#[test]
fn every_selector_checkpoint_carries_a_policy_bundle_normalised_by_the_whole_mix() {
    use sparkvla_data::stats::NormStats;
    use sparkvla_model::bundle::PolicyBundle;
    let root = tempfile::tempdir().unwrap();
    // Two datasets whose states and actions spread differently.
    let mut datasets = Vec::new();
    let mut paths = Vec::new();
    for (name, seed, frames) in [("narrow", 11, (8, 14)), ("wide", 97, (20, 40))] {
        let data = root.path().join(name);
        let synth = SynthConfig {
            episodes: 4,
            kind: SynthKind::Mixed,
            seed,
            subtask_frames: frames,
            ..SynthConfig::default()
        };
        synth::write_dataset(&data, &synth, &|| {}).unwrap();
        datasets.push(Dataset::open(&data).unwrap());
        paths.push(data.display().to_string());
    }
    let label_config = LabelConfig { horizon: 50, ..LabelConfig::default() };
    let report = LabelBuilder::new(&label_config).build(&datasets).unwrap();
    let labels = root.path().join("labels");
    LabelSet::from_build(report, &label_config, &datasets, &paths).write(&labels).unwrap();
    let run = root.path().join("run");
    train(&config(&labels, &run, &[]), &StopAfter::new(&[])).unwrap();

    // As written to disk, so the comparison is exact.
    let mix = root.path().join("mix.json");
    NormStats::compute(&datasets).unwrap().write(&mix).unwrap();
    let mix = NormStats::read(&mix).unwrap();
    for dataset in &datasets {
        assert_ne!(
            NormStats::compute(std::slice::from_ref(dataset)).unwrap().state(),
            mix.state(),
            "the ranges differ"
        );
    }
    let device = burn::tensor::Device::flex();
    // Building the models to load them draws from burn's process-wide generator too.
    let _alone = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    for step in [2, 4] {
        let checkpoint = checkpoint::checkpoints_dir(&run.join("selector")).join(step_name(step));
        let policy = PolicyBundle::load(&checkpoint.join("policy"), &device).unwrap();
        assert_eq!(policy.manifest.step, step);
        assert!(
            policy.manifest.source_checkpoint.ends_with(&step_name(step)),
            "{}",
            policy.manifest.source_checkpoint
        );
        // The normaliser the closed loop reads is the one training used: the whole mix's.
        assert_eq!(policy.stats, mix);
    }
    assert_eq!(
        sparkvla_train::export::resolve_policy(&run).unwrap(),
        checkpoint::checkpoints_dir(&run.join("selector")).join(step_name(4)).join("policy")
    );
}
