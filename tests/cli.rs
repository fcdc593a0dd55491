//! End-to-end tests of the `sparkvla` binary on small generated datasets.

use std::path::Path;

mod common;
use common::{copy_dir, ok, sparkvla};

fn fails(args: &[&str]) -> String {
    let out = sparkvla(args);
    assert!(!out.status.success(), "sparkvla {args:?} should fail");
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert_eq!(stderr.trim_end().lines().count(), 1, "one-line error expected: {stderr}");
    stderr
}

fn synth(dir: &Path, name: &str, episodes: &str) -> String {
    let path = dir.join(name).display().to_string();
    ok(&["dataset", "synth", "--out", &path, "--episodes", episodes, "--image-size", "16"]);
    path
}

#[test]
fn labels_build_and_show_on_two_datasets() {
    let dir = tempfile::tempdir().unwrap();
    let a = synth(dir.path(), "a", "4");
    let b = synth(dir.path(), "b", "3");
    let out = dir.path().join("labels").display().to_string();
    let summary = ok(&[
        "labels",
        "build",
        "--dataset",
        &a,
        "--dataset",
        &b,
        "--out",
        &out,
        "--config",
        "configs/labels.toml",
    ]);
    assert!(summary.contains("of 2 datasets"), "{summary}");

    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("labels/labels.json")).unwrap())
            .unwrap();
    let samples = manifest["samples"].as_u64().unwrap();
    assert_eq!(manifest["datasets"].as_array().unwrap().len(), 2);
    let counted: u64 = manifest["counts"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(counted, samples);

    // The last sample belongs to the second dataset: ids are unique across datasets.
    let last = (samples - 1).to_string();
    let json: serde_json::Value =
        serde_json::from_str(&ok(&["labels", "show", "--labels", &out, "--sample", &last, "--json"]))
            .unwrap();
    assert_eq!(json["sample_id"], samples - 1);
    assert_eq!(json["dataset_index"], 1);
    for key in [
        "episode_index",
        "segment_index",
        "t",
        "episode_length",
        "delta",
        "tau_prime",
        "n_star",
        "y_stop",
        "w_rank",
        "w_stop",
    ] {
        assert!(json.get(key).is_some(), "{key} missing from {json}");
    }
    assert_eq!(json["rho"].as_array().unwrap().len(), 51);
    assert_eq!(json["valid"].as_array().unwrap().len(), 51);

    // Sample 0 is frame 0 of a successful demo subtask; with Δ = +2 and Δ = −2 its n* moves by 4.
    let show = |delta: &str| -> serde_json::Value {
        serde_json::from_str(&ok(&[
            "labels", "show", "--labels", &out, "--sample", "0", "--json", "--delta", delta,
        ]))
        .unwrap()
    };
    let (late, early) = (show("2"), show("-2"));
    assert_eq!(late["n_star"].as_i64().unwrap() - early["n_star"].as_i64().unwrap(), 4);
    assert_eq!(late["delta"], 2);
    let text = ok(&["labels", "show", "--labels", &out, "--sample", "0"]);
    assert!(text.contains("rho") && text.contains("valid"), "{text}");
}

#[test]
fn labels_build_is_deterministic_and_does_not_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "data", "5");
    let first = dir.path().join("one").display().to_string();
    let second = dir.path().join("two").display().to_string();
    ok(&["labels", "build", "--dataset", &data, "--out", &first]);
    ok(&["labels", "build", "--dataset", &data, "--out", &second, "--threads", "1"]);
    for file in ["labels.parquet", "labels.json"] {
        assert_eq!(
            std::fs::read(Path::new(&first).join(file)).unwrap(),
            std::fs::read(Path::new(&second).join(file)).unwrap(),
            "{file}"
        );
    }
    let err = fails(&["labels", "build", "--dataset", &data, "--out", &first]);
    assert!(err.contains("--force"), "{err}");
    ok(&["labels", "build", "--dataset", &data, "--out", &first, "--force"]);
    // --force replaces a label set, never the other files of a folder it sits in.
    std::fs::write(Path::new(&first).join("notes.txt"), "mine").unwrap();
    let err = fails(&["labels", "build", "--dataset", &data, "--out", &first, "--force"]);
    assert!(err.contains("refusing to replace it"), "{err}");
    assert_eq!(std::fs::read_to_string(Path::new(&first).join("notes.txt")).unwrap(), "mine");
}

#[test]
fn bad_input_exits_non_zero_with_one_line_and_skip_invalid_lists_it() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing").display().to_string();
    let out = dir.path().join("labels").display().to_string();
    let err = fails(&["labels", "build", "--dataset", &missing, "--out", &out]);
    assert!(err.contains("meta/info.json: file not found"), "{err}");

    // Two data files; truncating the second breaks only its records.
    let data = dir.path().join("data");
    let good = synth(dir.path(), "good", "6");
    copy_dir(Path::new(&good), &data);
    let file = data.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() - 100]).unwrap();
    let data = data.display().to_string();
    let err = fails(&["labels", "build", "--dataset", &data, "--out", &out]);
    assert!(err.contains("file-000.parquet, episode 0"), "{err}");
    let err = fails(&["labels", "build", "--dataset", &data, "--out", &out, "--skip-invalid"]);
    assert!(
        err.contains("no decision samples") && err.contains("6 records and 0 sidecar rows skipped"),
        "{err}"
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(Path::new(&out).join("labels.json")).unwrap()).unwrap();
    assert_eq!(manifest["skipped"].as_array().unwrap().len(), 6);

    let err = fails(&[
        "labels",
        "show",
        "--labels",
        &dir.path().join("nothing").display().to_string(),
        "--sample",
        "0",
    ]);
    assert!(err.contains("labels.json: file not found"), "{err}");
}

#[test]
fn an_unknown_label_config_key_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "data", "2");
    let config = dir.path().join("labels.toml");
    std::fs::write(&config, "horizn = 10\n").unwrap();
    let out = dir.path().join("labels").display().to_string();
    let err = fails(&[
        "labels",
        "build",
        "--dataset",
        &data,
        "--out",
        &out,
        "--config",
        &config.display().to_string(),
    ]);
    assert!(err.contains("horizn"), "{err}");
}

#[test]
fn import_mcap_then_labels() {
    use sparkvla_data::import::synthetic::{RecordingSpec, recording};
    let dir = tempfile::tempdir().unwrap();
    let recordings = dir.path().join("recordings");
    std::fs::create_dir_all(&recordings).unwrap();
    for name in ["a.mcap", "b.mcap"] {
        std::fs::write(recordings.join(name), recording(&RecordingSpec::default()).unwrap()).unwrap();
    }
    let shipped = std::fs::read_to_string("configs/mcap-map.synthetic.toml").unwrap();
    let map = dir.path().join("map.toml");
    std::fs::write(&map, &shipped).unwrap();
    let data = dir.path().join("data").display().to_string();
    let (recordings, map_arg) = (recordings.display().to_string(), map.display().to_string());
    let import = ["import", "mcap", "--input", &recordings, "--map", &map_arg, "--out", &data];
    let summary = ok(&import);
    assert!(summary.contains("2 episodes, 160 frames, 4 segments"), "{summary}");
    let info = ok(&["dataset", "info", "--dataset", &data]);
    assert!(info.contains("observation.images.cam0") && info.contains("4 segments (4 completed"), "{info}");
    let labels = dir.path().join("labels").display().to_string();
    let built = ok(&["labels", "build", "--dataset", &data, "--out", &labels]);
    assert!(built.contains("wrote 260 decision samples"), "{built}");
    // The same recordings with the cameras stored as video.
    let video = dir.path().join("video").display().to_string();
    ok(&["import", "mcap", "--input", &recordings, "--map", &map_arg, "--out", &video, "--video", "av1"]);
    let info = ok(&["dataset", "info", "--dataset", &video]);
    assert!(info.contains("camera observation.images.cam0: video, av1 yuv420p"), "{info}");
    // Labels read no pixels: without the videos they build, and say training will need them.
    std::fs::remove_dir_all(Path::new(&video).join("videos")).unwrap();
    let video_labels = dir.path().join("video-labels").display().to_string();
    let built = sparkvla(&["labels", "build", "--dataset", &video, "--out", &video_labels]);
    let warned = String::from_utf8(built.stderr).unwrap();
    assert!(built.status.success() && warned.contains("2 video files absent"), "{warned}");
    let mut vp9 = import.to_vec();
    vp9.extend(["--video", "vp9"]);
    let refused = sparkvla(&vp9);
    let err = String::from_utf8(refused.stderr).unwrap();
    assert!(!refused.status.success() && err.contains("unknown codec \"vp9\""), "{err}");

    std::fs::write(&map, shipped.replace("fps = 20", "fps = 20\nfsp = 3")).unwrap();
    let err = fails(&import);
    assert!(err.contains("fsp"), "{err}");
}

#[test]
fn import_segments_from_robocerebra() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "data", "1");
    let file = dir.path().join("task_description.txt");
    std::fs::write(&file, "Task: t\nStep: first half\n[0, 9]\nStep: second half\n[10, 19]\n").unwrap();
    let file = file.display().to_string();
    let err = fails(&["import", "segments", "--from", "robocerebra", "--dataset", &data, "--input", &file]);
    assert!(err.contains("already has a segments sidecar"), "{err}");
    let out = ok(&[
        "import",
        "segments",
        "--from",
        "robocerebra",
        "--dataset",
        &data,
        "--input",
        &file,
        "--replace",
    ]);
    assert!(out.contains("wrote 2 segments of 1 episodes"), "{out}");
    let info = ok(&["dataset", "info", "--dataset", &data]);
    assert!(info.contains("2 segments (2 completed, 0 not)"), "{info}");
}

#[test]
fn dataset_stats_recomputes_only_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let data = synth(dir.path(), "data", "2");
    let stats = Path::new(&data).join("meta/stats.json");
    let written = std::fs::read_to_string(&stats).unwrap();
    let err = fails(&["dataset", "stats", "--dataset", &data]);
    assert!(err.contains("--force"), "{err}");
    std::fs::remove_file(&stats).unwrap();
    ok(&["dataset", "stats", "--dataset", &data]);
    let recomputed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).unwrap()).unwrap();
    let original: serde_json::Value = serde_json::from_str(&written).unwrap();
    assert_eq!(recomputed["action"]["q99"], original["action"]["q99"]);
    assert_eq!(recomputed["observation.state"]["count"], original["observation.state"]["count"]);
}

#[test]
fn model_benches_run_on_the_mini_preset() {
    let scorer = ok(&[
        "bench",
        "scorer",
        "--preset",
        "mini",
        "--batch",
        "2",
        "--steps",
        "1",
        "--warmup",
        "0",
        "--no-reference",
    ]);
    assert!(scorer.contains("samples/s") && scorer.contains("53 tokens per decision"), "{scorer}");
    let selector =
        ok(&["bench", "selector", "--preset", "mini", "--batch", "2", "--steps", "1", "--decisions", "2"]);
    assert!(selector.contains("training step") && selector.contains("one decision"), "{selector}");
}

#[test]
fn an_unbuilt_device_or_a_bad_preset_is_a_one_line_error() {
    if !cfg!(feature = "cuda") {
        let error = fails(&["bench", "scorer", "--preset", "mini", "--device", "cuda:0", "--no-reference"]);
        assert!(error.contains("--features cuda"), "{error}");
    }
    let dir = tempfile::tempdir().unwrap();
    let preset = dir.path().join("preset.toml");
    let mini =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/mini.toml")).unwrap();
    std::fs::write(&preset, mini.replace("num_layers = 2", "num_layer = 2")).unwrap();
    let error = fails(&["bench", "scorer", "--preset", preset.to_str().unwrap(), "--no-reference"]);
    assert!(error.contains("model.scorer.num_layer") && error.contains("model.scorer.num_layers"), "{error}");
}

#[test]
fn dataset_frame_writes_a_decoded_video_frame_and_info_names_the_storage() {
    let fixture = "crates/data/tests/fixtures/lerobot/hevc";
    let info = ok(&["dataset", "info", "--dataset", fixture]);
    assert!(info.contains("camera observation.images.front: video, hevc yuv420p, 64×48"), "{info}");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("frame.png").display().to_string();
    let args = ["dataset", "frame", "--dataset", fixture, "--episode", "1", "--frame", "9", "--out", &out];
    let written = ok(&args);
    assert!(written.contains("episode 1, frame 9, 64×48"), "{written}");
    let png = std::fs::read(&out).unwrap();
    let reference = std::fs::read(format!("{fixture}/expected/frame-001-009.png")).unwrap();
    assert_eq!(image_rgb(&png), image_rgb(&reference), "the frame LeRobot's pyav backend decodes");
    let err = fails(&args);
    assert!(err.contains("already exists"), "{err}");
    let other = dir.path().join("other.png").display().to_string();
    let frame = |episode: &str, frame: &str, camera: &[&str]| {
        let mut args = vec!["dataset", "frame", "--dataset", fixture, "--episode", episode, "--frame", frame];
        args.extend(camera);
        args.extend(["--out", &other]);
        fails(&args)
    };
    let err = frame("1", "15", &[]);
    assert!(err.contains("frame 15 outside the episode (length 15)"), "{err}");
    let err = frame("0", "0", &["--camera", "wrist"]);
    assert!(err.contains("no camera \"wrist\""), "{err}");
}

fn image_rgb(bytes: &[u8]) -> Vec<u8> {
    sparkvla_data::camera::decode_png("c", bytes).unwrap().rgb
}
