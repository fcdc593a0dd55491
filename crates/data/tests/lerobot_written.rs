//! Datasets written by the `lerobot` package 0.4.4 itself (`scripts/make_lerobot_fixtures.py`
//! made `tests/fixtures/lerobot`; its v2.1 one laid out by hand, as 0.4.4 writes only v3.0):
//! they open, their statistics read, and their cameras decode, from PNG and from AV1, H.264
//! and HEVC video, to what LeRobot's own `pyav` backend returns.

use sparkvla_data::camera::{CameraImage, CameraStorage, decode_png};
use sparkvla_data::{Dataset, EpisodeIndex};
use std::path::{Path, PathBuf};

const CAMERA: &str = "observation.images.front";
const WIDTH: u32 = 64;
const HEIGHT: u32 = 48;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot").join(name)
}

/// The generator's picture of frame `t` of `episode`: a gradient and a moving square.
fn picture(episode: usize, t: usize) -> Vec<u8> {
    let mut rgb = Vec::with_capacity((WIDTH * HEIGHT * 3) as usize);
    let (left, top) = (4 + 3 * t, 10 + 6 * episode);
    for y in 0..HEIGHT as usize {
        for x in 0..WIDTH as usize {
            if (top..top + 12).contains(&y) && (left..left + 12).contains(&x) {
                rgb.extend([250, 250, 40]);
            } else {
                rgb.extend([(x * 4) as u8, (y * 5) as u8, (60 + 90 * episode) as u8]);
            }
        }
    }
    rgb
}

fn mean_abs(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(&x, &y)| f64::from(x.abs_diff(y))).sum::<f64>() / a.len() as f64
}

fn max_abs(a: &[u8], b: &[u8]) -> u8 {
    a.iter().zip(b).map(|(&x, &y)| x.abs_diff(y)).max().unwrap_or(0)
}

fn frame(dataset: &Dataset, episode: i64, t: usize) -> CameraImage {
    let mut images = dataset.read_camera_images(EpisodeIndex(episode), &[t]).unwrap();
    assert_eq!(images.len(), 1);
    images.remove(0).remove(0)
}

#[test]
fn an_image_dataset_opens_with_its_nested_camera_statistics() {
    let dataset = Dataset::open(fixture("images")).unwrap();
    assert_eq!(dataset.cameras(), &[CAMERA.to_string()]);
    assert_eq!(dataset.camera_storage(CAMERA), Some(CameraStorage::Image));
    assert_eq!(dataset.episodes().len(), 2);
    assert_eq!(
        dataset.tasks().values().cloned().collect::<Vec<_>>(),
        ["move the square, take 0", "move the square, take 1"]
    );
    let stats = dataset.stats().expect("stats.json");
    // LeRobot writes a camera's statistics per channel as [3][1][1], `count` as a list.
    let camera = stats.feature(CAMERA, Path::new("stats.json")).unwrap();
    assert_eq!((camera.mean.len(), camera.count.len()), (3, 1));
    assert_eq!(stats.feature("observation.state", Path::new("stats.json")).unwrap().q99.len(), 2);
    let frames = dataset.read_episode(EpisodeIndex(1)).unwrap();
    assert_eq!(frames.state_at(9), [9.0, 1.0]);
    for (episode, t) in [(0, 0), (1, 14)] {
        let image = frame(&dataset, episode, t);
        assert_eq!((image.width, image.height), (WIDTH, HEIGHT));
        assert_eq!(image.rgb, picture(episode as usize, t), "PNG storage is lossless");
    }
}

/// The frames LeRobot's `pyav` backend decoded for the fixture, by (episode, frame).
fn expected(name: &str) -> Vec<((i64, usize), CameraImage)> {
    let dir = fixture(name).join("expected");
    let mut out: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|entry| {
            let path = entry.unwrap().path();
            let stem = path.file_stem().unwrap().to_str().unwrap().to_string();
            let parts: Vec<&str> = stem.split('-').collect();
            let key = (parts[1].parse().unwrap(), parts[2].parse().unwrap());
            (key, decode_png(CAMERA, &std::fs::read(&path).unwrap()).unwrap())
        })
        .collect();
    out.sort_by_key(|(key, _)| *key);
    assert_eq!(out.len(), 6, "{}", dir.display());
    out
}

fn decodes_as_lerobot_does(name: &str, codec: &str, pixel_format: &str) {
    let dataset = Dataset::open(fixture(name)).unwrap();
    assert_eq!(dataset.cameras(), &[CAMERA.to_string()]);
    assert_eq!(
        dataset.camera_storage(CAMERA),
        Some(CameraStorage::Video { codec: codec.into(), pixel_format: pixel_format.into() })
    );
    let stream = dataset.video_stream(EpisodeIndex(1), CAMERA).unwrap();
    assert_eq!((stream.codec.as_str(), stream.pixel_format.as_str()), (codec, pixel_format));
    assert_eq!((stream.width, stream.height), (WIDTH, HEIGHT));
    for ((episode, t), reference) in expected(name) {
        let image = frame(&dataset, episode, t);
        assert_eq!((image.width, image.height), (WIDTH, HEIGHT));
        let (max, mean) = (max_abs(&image.rgb, &reference.rgb), mean_abs(&image.rgb, &reference.rgb));
        assert!(
            max <= 1 && mean <= 0.1,
            "{name} episode {episode} frame {t}: max {max}, mean {mean:.3} from LeRobot's"
        );
        // The right frame, not a neighbour: the square's left edge moves 3 px a frame.
        let found = square_left(&image, episode as usize);
        let wanted = (4 + 3 * t) as f64;
        assert!(
            (found - wanted).abs() < 1.5,
            "{name} episode {episode} frame {t}: the square is at x = {found:.1}, not {wanted}"
        );
    }
}

/// The mean x of the square's yellow pixels in its rows (where the gradient's green stays
/// below 200), minus half its width: its left edge.
fn square_left(image: &CameraImage, episode: usize) -> f64 {
    let (mut sum, mut n) = (0.0, 0.0);
    let top = 10 + 6 * episode;
    for y in top + 2..top + 10 {
        for x in 0..image.width as usize {
            let px = &image.rgb[(y * image.width as usize + x) * 3..][..3];
            if px[0] > 200 && px[1] > 200 && px[2] < 120 {
                sum += x as f64;
                n += 1.0;
            }
        }
    }
    assert!(n > 0.0, "no square in the frame");
    sum / n - 5.5
}

#[test]
fn av1_video_decodes_as_lerobot_does() {
    decodes_as_lerobot_does("av1", "av1", "yuv420p");
}

#[test]
fn h264_video_decodes_as_lerobot_does() {
    decodes_as_lerobot_does("h264", "h264", "yuv420p");
}

#[test]
fn hevc_video_decodes_as_lerobot_does() {
    decodes_as_lerobot_does("hevc", "hevc", "yuv420p");
}

#[test]
fn yuv444p_video_decodes_as_lerobot_does() {
    decodes_as_lerobot_does("h264-yuv444p", "h264", "yuv444p");
}

#[test]
fn v21_per_episode_video_decodes_as_lerobot_does() {
    decodes_as_lerobot_does("h264-v2.1", "h264", "yuv420p");
    let dataset = Dataset::open(fixture("h264-v2.1")).unwrap();
    let file = dataset.video_file(EpisodeIndex(1), CAMERA).unwrap();
    assert!(
        file.ends_with("videos/chunk-000/observation.images.front/episode_000001.mp4"),
        "{}",
        file.display()
    );
}

#[test]
fn v21_statistics_combine_the_episodes_as_lerobot_does() {
    // The fixture has episodes_stats.jsonl (LeRobot's compute_episode_stats) and no stats.json.
    let dataset = Dataset::open(fixture("h264-v2.1")).unwrap();
    let here = Path::new("stats");
    let combined = dataset.stats().expect("combined from episodes_stats.jsonl");
    let state = combined.feature("observation.state", here).unwrap();
    let exact = dataset.compute_stats().unwrap();
    let exact = exact.feature("observation.state", here).unwrap();
    // state = [t, episode] for t in 0..15 of episodes 0 and 1.
    assert_eq!(state.count, vec![30]);
    assert_eq!((state.min.as_slice(), state.max.as_slice()), ([0.0, 0.0].as_slice(), [14.0, 1.0].as_slice()));
    for d in 0..2 {
        assert!((state.mean[d] - exact.mean[d]).abs() < 1e-9, "mean {d}");
        assert!(
            (state.std[d] - exact.std[d]).abs() < 1e-6,
            "pooled std {d}: {} vs {}",
            state.std[d],
            exact.std[d]
        );
    }
    // Quantiles average over episodes, weighted by count, as LeRobot combines them.
    assert_eq!(state.q99.len(), 2);
    assert!((state.q50[0] - 7.0).abs() < 0.01);
}

#[test]
fn frames_come_back_in_the_order_asked_across_episodes_of_one_file() {
    let dataset = Dataset::open(fixture("av1")).unwrap();
    // Episode 1 starts 1.5 s into the file both episodes share; ask out of order, with a
    // repeat, so one request needs two seeks.
    let asked = [14, 0, 14, 7];
    let images = dataset.read_camera_images(EpisodeIndex(1), &asked).unwrap().remove(0);
    for (image, &t) in images.iter().zip(&asked) {
        assert_eq!(*image, frame(&dataset, 1, t));
        assert!((square_left(image, 1) - (4 + 3 * t) as f64).abs() < 1.5);
        assert!(mean_abs(&image.rgb, &picture(1, t)) < mean_abs(&image.rgb, &picture(0, t)));
    }
    assert!(dataset.read_images(EpisodeIndex(1), &[0]).unwrap_err().to_string().contains("stored as video"));
}

#[test]
fn a_timestamp_between_frames_names_the_file_episode_frame_and_nearest_frames() {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&fixture("h264"), dir.path());
    // At 20 fps frame 3 falls at 0.15 s, between the file's frames at 0.1 s and 0.2 s.
    let info_path = dir.path().join("meta/info.json");
    let info = std::fs::read_to_string(&info_path).unwrap().replace("\"fps\": 10", "\"fps\": 20");
    std::fs::write(&info_path, info).unwrap();
    let dataset = Dataset::open(dir.path()).unwrap();
    assert!(dataset.read_camera_images(EpisodeIndex(0), &[2]).is_ok(), "0.1 s is a frame");
    let error = dataset.read_camera_images(EpisodeIndex(0), &[3]).unwrap_err().to_string();
    for part in ["file-000.mp4", "episode 0", CAMERA, "frame 3", "0.150000 s", "0.100000 s and 0.200000 s"] {
        assert!(error.contains(part), "{part:?} missing from: {error}");
    }
}

/// Writes a segments sidecar for the fixture copied to `root`: one subtask in episode 0,
/// two in episode 1.
fn annotate(root: &Path) {
    use sparkvla_data::segments::write_segments;
    use sparkvla_data::{FrameIndex, RecordKind, Segment, SegmentIndex};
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
        segment(0, 0, "move right", 0, 14),
        segment(1, 0, "move on", 0, 6),
        segment(1, 1, "move further", 6, 14),
    ];
    write_segments(&root.join("meta/segments.parquet"), &segments).unwrap();
}

#[test]
fn a_video_of_another_size_than_info_json_declares_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&fixture("hevc"), dir.path());
    let info_path = dir.path().join("meta/info.json");
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    info["features"][CAMERA]["shape"] = serde_json::json!([96, 64, 3]);
    std::fs::write(&info_path, info.to_string()).unwrap();
    let dataset = Dataset::open(dir.path()).unwrap();
    let error = dataset.read_camera_images(EpisodeIndex(0), &[5]).unwrap_err().to_string();
    for part in ["file-000.mp4", "episode 0", CAMERA, "frame 5 is 64×48, info.json declares 64×96"] {
        assert!(error.contains(part), "{part:?} missing from: {error}");
    }
}

fn copy_dir(from: &Path, to: &Path) {
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            std::fs::create_dir_all(&target).unwrap();
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// The AV1 fixture with its subtask annotations, and its labels at horizon 4.
fn annotated_av1() -> (tempfile::TempDir, Dataset, sparkvla_data::labels::LabelSet) {
    use sparkvla_data::labels::{LabelBuilder, LabelConfig, LabelSet};
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&fixture("av1"), dir.path());
    annotate(dir.path());
    let dataset = Dataset::open(dir.path()).unwrap();
    let config = LabelConfig { horizon: 4, ..LabelConfig::default() };
    let report = LabelBuilder::new(&config).build(std::slice::from_ref(&dataset)).unwrap();
    let labels = LabelSet::from_build(report, &config, std::slice::from_ref(&dataset), &["x".into()]);
    (dir, dataset, labels)
}

/// A loader over that fixture at 32², its inputs perturbed by `augmentation`.
fn augmented_loader<'a>(
    dataset: &'a Dataset,
    labels: &'a sparkvla_data::labels::LabelSet,
    augmentation: sparkvla_data::loader::Augmentation,
) -> sparkvla_data::loader::DecisionLoader<'a> {
    use sparkvla_data::loader::{DecisionLoader, LoaderConfig};
    let config = LoaderConfig { image_size: Some(32), augmentation, ..LoaderConfig::default() };
    DecisionLoader::new(std::slice::from_ref(dataset), labels, config).unwrap()
}

#[test]
fn decision_samples_of_a_video_dataset_carry_its_frames_at_the_model_size() {
    use sparkvla_data::SampleId;
    use sparkvla_data::loader::{DecisionLoader, LoaderConfig};

    let (_dir, dataset, labels) = annotated_av1();
    let loader = augmented_loader(&dataset, &labels, Default::default());
    let id = (0..labels.table.len())
        .find(|&i| {
            labels.table.episode_index[i] == 1 && labels.table.segment_index[i] == 1 && labels.table.t[i] == 9
        })
        .expect("episode 1, segment 1, frame 9 is a decision sample");
    let sample = loader.load_one(SampleId(labels.table.sample_id[id]), 0).unwrap();
    assert_eq!((sample.command.as_str(), sample.onset.frame), ("move further", 6));
    for (image, t) in [(&sample.images[0], 9), (&sample.onset.images[0], 6)] {
        assert_eq!((image.width, image.height, image.rgb.len()), (32, 32, 32 * 32 * 3));
        let full = frame(&dataset, 1, t).fit_square(32);
        assert_eq!(*image, full, "frame {t}, resized");
    }
    // Every sample again, its onset now from the loader's cache, against a loader without one.
    let uncached = DecisionLoader::new(
        std::slice::from_ref(&dataset),
        &labels,
        LoaderConfig { image_size: Some(32), onset_cache: 0, ..LoaderConfig::default() },
    )
    .unwrap();
    let draws: Vec<(SampleId, u64)> = labels.table.sample_id.iter().map(|&id| (SampleId(id), 0)).collect();
    let (cached, fresh) = (loader.load(&draws).unwrap(), uncached.load(&draws).unwrap());
    for (a, b) in cached.iter().zip(&fresh) {
        assert_eq!((&a.images, &a.onset.images), (&b.images, &b.onset.images), "{}", a.sample.sample_id);
    }
}

#[test]
fn an_image_shift_moves_both_frames_of_a_sample_alike_and_differs_by_epoch() {
    use sparkvla_data::SampleId;
    use sparkvla_data::loader::Augmentation;

    let (_dir, dataset, labels) = annotated_av1();
    let loader =
        |image_shift| augmented_loader(&dataset, &labels, Augmentation { image_shift, state_noise: 0.0 });
    let (plain, shifting) = (loader(0), loader(2));
    let draws = |epoch| -> Vec<(SampleId, u64)> {
        labels.table.sample_id.iter().map(|&id| (SampleId(id), epoch)).collect()
    };
    let recorded = plain.load(&draws(0)).unwrap();
    let epoch_zero = shifting.load(&draws(0)).unwrap();
    assert_eq!(epoch_zero, shifting.load(&draws(0)).unwrap(), "the same draw, the same shift");
    let offsets = (-2..=2).flat_map(|dx| (-2..=2).map(move |dy| (dx, dy)));
    let mut moved = 0;
    for (a, b) in recorded.iter().zip(&epoch_zero) {
        assert_eq!((&a.state, &a.chunk, &a.command), (&b.state, &b.chunk, &b.command));
        let (now, onset) = (&a.images[0], &a.onset.images[0]);
        let shift = offsets.clone().find(|&(dx, dy)| {
            now.shifted(dx, dy) == b.images[0] && onset.shifted(dx, dy) == b.onset.images[0]
        });
        let shift =
            shift.unwrap_or_else(|| panic!("{}: no shift within 2 px gives both frames", a.sample.sample_id));
        moved += usize::from(shift != (0, 0));
    }
    assert!(moved * 2 > recorded.len(), "{moved} of {} samples moved", recorded.len());
    let epoch_one = shifting.load(&draws(1)).unwrap();
    assert!(epoch_zero.iter().zip(&epoch_one).any(|(a, b)| a.images != b.images), "a new epoch, new shifts");
}

#[test]
fn state_noise_moves_both_states_of_a_sample_alike_and_nothing_else() {
    use sparkvla_data::SampleId;
    use sparkvla_data::loader::Augmentation;

    let (_dir, dataset, labels) = annotated_av1();
    let loader =
        |state_noise| augmented_loader(&dataset, &labels, Augmentation { image_shift: 0, state_noise });
    let draws: Vec<(SampleId, u64)> = labels.table.sample_id.iter().map(|&id| (SampleId(id), 3)).collect();
    let recorded = loader(0.0).load(&draws).unwrap();
    let noisy = loader(0.1).load(&draws).unwrap();
    assert_eq!(noisy, loader(0.1).load(&draws).unwrap(), "the same draw, the same noise");
    let mut deltas = Vec::new();
    for (a, b) in recorded.iter().zip(&noisy) {
        assert_eq!((&a.images, &a.chunk, &a.onset.images), (&b.images, &b.chunk, &b.onset.images));
        for d in 0..a.state.len() {
            let delta = b.state[d] - a.state[d];
            let onset_delta = b.onset.state[d] - a.onset.state[d];
            assert!((delta - onset_delta).abs() < 1e-5, "{}: dimension {d}", a.sample.sample_id);
            deltas.push(f64::from(delta));
        }
    }
    let n = deltas.len() as f64;
    let mean = deltas.iter().sum::<f64>() / n;
    let std = (deltas.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / n).sqrt();
    assert!(
        n >= 20.0 && mean.abs() < 0.05 && (0.07..0.13).contains(&std),
        "{n} draws: mean {mean}, std {std}"
    );
}

#[test]
fn a_missing_or_corrupt_video_is_an_error_naming_it_and_labels_need_no_pixels() {
    use sparkvla_data::labels::{LabelBuilder, LabelConfig};
    let video = "videos/observation.images.front/chunk-000/file-000.mp4";
    for damage in ["missing", "truncated", "garbage"] {
        let dir = tempfile::tempdir().unwrap();
        copy_dir(&fixture("h264"), dir.path());
        let path = dir.path().join(video);
        match damage {
            "missing" => std::fs::remove_file(&path).unwrap(),
            "truncated" => {
                let bytes = std::fs::read(&path).unwrap();
                std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
            }
            _ => std::fs::write(&path, vec![0x5a; 4096]).unwrap(),
        }
        annotate(dir.path());
        let dataset = Dataset::open(dir.path()).unwrap();
        // Labels read no pixels.
        let records = LabelBuilder::new(&LabelConfig::default()).build(std::slice::from_ref(&dataset));
        assert!(records.is_ok(), "{damage}: {:?}", records.err());
        let error = dataset.read_camera_images(EpisodeIndex(1), &[14]).unwrap_err().to_string();
        for part in ["file-000.mp4", "episode 1", CAMERA] {
            assert!(error.contains(part), "{damage}: {part:?} missing from: {error}");
        }
        assert_eq!(error.lines().count(), 1, "{damage}: {error}");
    }
}
