//! `sparkvla train` and `sparkvla eval offline` end to end on a generated mini dataset:
//! a signal writes a checkpoint and exits 0, `--resume` finishes the run, the offline
//! report lands on disk, and configuration mistakes are one-line errors.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{copy_dir, ok, sparkvla, train_mini_args};

/// A mixed synthetic dataset and its labels; returns the label directory.
fn labels(dir: &Path, name: &str, seed: &str) -> String {
    let data = dir.join(format!("{name}-data")).display().to_string();
    ok(&["dataset", "synth", "--out", &data, "--episodes", "6", "--kind", "mixed", "--seed", seed]);
    let out = dir.join(name).display().to_string();
    ok(&["labels", "build", "--dataset", &data, "--out", &out, "--config", "configs/labels.toml"]);
    out
}

fn base_overrides(train: &str, validation: &str, run: &Path) -> Vec<String> {
    [
        format!("data.labels={train}"),
        format!("data.validation={validation}"),
        format!("train.run_dir={}", run.display()),
        "train.pretrain.steps=2".into(),
        "train.pretrain.batch=4".into(),
        "train.pretrain.warmup=1".into(),
        "train.planner.steps=2".into(),
        "train.planner.batch=4".into(),
        "train.planner.warmup=1".into(),
        "train.selector.batch=4".into(),
        "train.selector.warmup=1".into(),
        "train.validation_samples=16".into(),
    ]
    .into_iter()
    .collect()
}

fn last_step(phase_dir: &Path) -> u64 {
    let name = std::fs::read_to_string(phase_dir.join("checkpoints/last")).unwrap();
    name.trim().trim_start_matches("step-").parse().unwrap()
}

#[test]
fn sigint_checkpoints_and_resume_then_offline_evaluation_finish_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let train = labels(dir.path(), "labels", "5");
    let validation = labels(dir.path(), "labels-val", "6");
    let run = dir.path().join("run");
    let mut sets = base_overrides(&train, &validation, &run);
    sets.extend([
        "train.selector.steps=100000".into(),
        "train.checkpoint_every=100000".into(),
        "train.validate_every=0".into(),
        // Not the default, so a bundle that lost it would score with another loss.
        "train.selector.lambda_stop=2".into(),
    ]);
    let args = train_mini_args(&sets);
    let mut child = Command::new(env!("CARGO_BIN_EXE_sparkvla"))
        .args(&args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until the selector has logged a few steps, then interrupt it.
    let metrics = run.join("selector/metrics.jsonl");
    let began = Instant::now();
    while std::fs::read_to_string(&metrics).map_or(0, |t| t.lines().count()) < 3 {
        assert!(began.elapsed() < Duration::from_secs(300), "the selector never started");
        assert!(child.try_wait().unwrap().is_none(), "training exited early");
        std::thread::sleep(Duration::from_millis(100));
    }
    let status = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "exit {:?}: {}", out.status, String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("stopped on request"), "{stdout}");
    let stopped = last_step(&run.join("selector"));
    assert!((3..100000).contains(&stopped), "checkpoint at step {stopped}");

    // Finish the run two steps later.
    let run_str = run.display().to_string();
    let target = format!("train.selector.steps={}", stopped + 2);
    let out = ok(&["train", "--resume", &run_str, "--set", &target]);
    assert!(out.contains("run finished"), "{out}");
    assert_eq!(last_step(&run.join("selector")), stopped + 2);
    for phase in ["pretrain", "planner", "selector"] {
        assert!(run.join(phase).join("loss.svg").is_file(), "{phase} has no loss plot");
    }

    let out = ok(&["eval", "offline", "--checkpoint", &run_str, "--labels", &validation, "--batch", "16"]);
    assert!(out.contains("Stop Acc.") && out.contains("AUC of s_0 − max s_n"), "{out}");
    assert!(out.contains("command swap") && out.contains("pruning coordinates"), "{out}");
    let report = run.join(format!("eval/offline-step-{:07}", stopped + 2));
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["scoring"]["lambda_stop"], 2.0);
    let accuracy = metrics["metrics"]["stop_accuracy"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&accuracy));
    let histogram: u64 =
        metrics["metrics"]["prefix_histogram"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(histogram, metrics["metrics"]["samples"].as_u64().unwrap());
    assert!(report.join("report.md").is_file() && report.join("prefix_histogram.svg").is_file());

    // The checkpoint's bundle, copied away from the run, scores the same on its own.
    let checkpoint = run.join(format!("selector/checkpoints/step-{:07}", stopped + 2));
    let moved = dir.path().join("elsewhere/policy");
    copy_dir(&checkpoint.join("policy"), &moved);
    let moved_str = moved.display().to_string();
    let refused = sparkvla(&["eval", "offline", "--policy", &moved_str, "--labels", &validation]);
    let stderr = String::from_utf8(refused.stderr).unwrap();
    assert!(!refused.status.success() && stderr.trim_end().lines().count() == 1, "{stderr}");
    assert!(stderr.contains("a policy bundle needs --out"), "{stderr}");
    let bundled = dir.path().join("offline-bundle");
    let bundled_str = bundled.display().to_string();
    let args = ["eval", "offline", "--policy", &moved_str, "--labels", &validation, "--batch", "16"];
    let out = ok(&[&args[..], &["--out", &bundled_str]].concat());
    assert!(out.contains(&format!("policy `{moved_str}`")), "{out}");
    let from_bundle: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bundled.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(from_bundle["metrics"], metrics["metrics"]);
    assert_eq!(from_bundle["loss"], metrics["loss"]);
    assert_eq!(from_bundle["step"], metrics["step"]);

    // Without its bundle the checkpoint is scored from its run, and scores the same too.
    std::fs::remove_dir_all(checkpoint.join("policy")).unwrap();
    let from_run_dir = dir.path().join("offline-run");
    let from_run_str = from_run_dir.display().to_string();
    ok(&[
        "eval",
        "offline",
        "--checkpoint",
        &run_str,
        "--labels",
        &validation,
        "--batch",
        "16",
        "--out",
        &from_run_str,
    ]);
    let from_run: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(from_run_dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(from_run["metrics"], metrics["metrics"]);
    assert_eq!(from_run["loss"], metrics["loss"]);
    assert!(from_run["policy"].is_null() && !metrics["policy"].is_null());

    // The run moved to another path resumes there: its selector names its own planner
    // relative to the run.
    let moved_run = dir.path().join("moved-run");
    std::fs::rename(&run, &moved_run).unwrap();
    let target = format!("train.selector.steps={}", stopped + 3);
    let out = ok(&["train", "--resume", moved_run.to_str().unwrap(), "--set", &target]);
    assert!(out.contains("run finished"), "{out}");
    assert_eq!(last_step(&moved_run.join("selector")), stopped + 3);
}

#[test]
fn configuration_mistakes_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    let run: PathBuf = dir.path().join("run");
    let cases: [(&[&str], &str); 4] = [
        (&["--set", "train.selector.step=3"], "did you mean `train.selector.steps`"),
        (&["--set", "data.labels=/nonexistent"], "not a label directory"),
        (&["--set", "train.phases=[\"selector\"]"], "train.selector.planner"),
        (&["--devices", "cuda:0,flex"], "CUDA devices only"),
    ];
    for (extra, expected) in cases {
        let mut args = vec!["train", "--config", "configs/mini.toml"];
        let run_set = format!("train.run_dir={}", run.display());
        args.extend(["--set", &run_set]);
        args.extend(extra);
        let out = sparkvla(&args);
        assert!(!out.status.success(), "{extra:?} should fail");
        let stderr = String::from_utf8(out.stderr).unwrap();
        assert_eq!(stderr.trim_end().lines().count(), 1, "one line: {stderr}");
        assert!(stderr.contains(expected), "{extra:?}: {stderr}");
    }
    assert!(!run.exists(), "a refused configuration leaves no run folder");

    // A run another process holds (this test, standing for a running trainer) is refused
    // at once by a second trainer and by `--plot`, naming the holder.
    std::fs::create_dir_all(&run).unwrap();
    let _held = sparkvla_data::lock::OutputLock::beside(&run).unwrap();
    let run_set = format!("train.run_dir={}", run.display());
    let holder = format!("another process (pid {})", std::process::id());
    for args in [
        vec!["train", "--config", "configs/mini.toml", "--set", &run_set],
        vec!["train", "--plot", run.to_str().unwrap()],
    ] {
        let out = sparkvla(&args);
        let stderr = String::from_utf8(out.stderr).unwrap();
        assert!(!out.status.success() && stderr.contains(&holder), "{args:?}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "one line: {stderr}");
    }
}

/// A dataset the `lerobot` package wrote itself (one camera as AV1 video, 64×48 frames,
/// 2-wide state and action), annotated with subtasks: its labels build, every phase trains
/// on its decoded frames (resized to the preset's 64²) and the offline report lands.
#[test]
fn a_dataset_lerobot_wrote_with_av1_video_labels_trains_and_evaluates() {
    use sparkvla_data::segments::write_segments;
    use sparkvla_data::{EpisodeIndex, FrameIndex, RecordKind, Segment, SegmentIndex};
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("lerobot-av1");
    copy_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("crates/data/tests/fixtures/lerobot/av1"), &data);
    let segment = |episode: i64, index: i64, command: &str, onset: i64, tau: i64| Segment {
        episode: EpisodeIndex(episode),
        index: SegmentIndex(index),
        command: command.into(),
        onset: FrameIndex(onset),
        tau: Some(FrameIndex(tau)),
        success: true,
        kind: RecordKind::Demo,
    };
    let segments = [
        segment(0, 0, "move right", 0, 7),
        segment(0, 1, "move further", 7, 13),
        segment(1, 0, "move right", 0, 6),
        segment(1, 1, "move further", 6, 13),
    ];
    write_segments(&data.join("meta/segments.parquet"), &segments).unwrap();
    // The episodes are 15 frames long: a horizon of 4.
    let label_config = dir.path().join("labels.toml");
    let paper = std::fs::read_to_string("configs/labels.toml").unwrap();
    std::fs::write(&label_config, paper.replace("horizon = 50", "horizon = 4")).unwrap();
    let labels = dir.path().join("labels").display().to_string();
    let data_arg = data.display().to_string();
    let built = ok(&[
        "labels",
        "build",
        "--dataset",
        &data_arg,
        "--out",
        &labels,
        "--config",
        label_config.to_str().unwrap(),
    ]);
    assert!(built.contains("from 2 records"), "{built}");

    let run = dir.path().join("run");
    let mut sets = base_overrides(&labels, &labels, &run);
    sets.extend([
        "model.horizon=4".into(),
        "model.state_dim=2".into(),
        "model.action_dim=2".into(),
        "model.environment_dim=0".into(),
        "model.cameras=1".into(),
        "train.pretrain.actions=4".into(),
        "train.selector.steps=2".into(),
        "train.checkpoint_every=2".into(),
        "train.validate_every=2".into(),
    ]);
    let args = train_mini_args(&sets);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&args);
    assert_eq!(last_step(&run.join("selector")), 2);
    let report = dir.path().join("offline");
    ok(&[
        "eval",
        "offline",
        "--checkpoint",
        run.to_str().unwrap(),
        "--labels",
        &labels,
        "--out",
        report.to_str().unwrap(),
    ]);
    assert!(report.join("metrics.json").is_file());
}
