//! The crate's writer and reader agree, and label stores are deterministic.

use sparkvla_data::labels::{LabelBuilder, LabelConfig, LabelSet};
use sparkvla_data::lerobot::{DatasetSpec, DatasetWriter};
use sparkvla_data::loader::decode_png;
use sparkvla_data::synth::{self, SynthConfig, SynthKind};
use sparkvla_data::{DataError, Dataset, EpisodeIndex, FrameIndex, RecordKind};

fn small() -> SynthConfig {
    SynthConfig { episodes: 6, image_size: 16, ..SynthConfig::default() }
}

#[test]
fn writer_output_reads_back_frame_for_frame() {
    let dir = tempfile::tempdir().unwrap();
    let config = small();
    let root = synth::write_dataset(&dir.path().join("ds"), &config, &|| {}).unwrap();
    let dataset = Dataset::open(&root).unwrap();
    assert_eq!(dataset.episodes().len(), config.episodes);
    let mut global = 0;
    for i in 0..config.episodes {
        let expected = synth::episode(&config, i).unwrap();
        let index = EpisodeIndex(i as i64);
        let frames = dataset.read_episode(index).unwrap();
        assert_eq!(frames.state, expected.state);
        assert_eq!(frames.action, expected.action);
        assert_eq!(frames.frame_index, (0..frames.len() as i64).collect::<Vec<_>>());
        let last = frames.len() - 1;
        let images = dataset.read_images(index, &[last, 0]).unwrap();
        for (camera, frames_of_camera) in images.iter().enumerate() {
            assert_eq!(frames_of_camera[0], expected.images[camera][last]);
            assert_eq!(frames_of_camera[1], expected.images[camera][0]);
        }
        let segments = dataset.segments(index);
        assert_eq!(segments.len(), expected.segments.len());
        for (got, want) in segments.iter().zip(&expected.segments) {
            assert_eq!(
                (got.command.as_str(), got.onset, got.tau.map(FrameIndex::get)),
                (want.command.as_str(), FrameIndex(want.onset), want.tau)
            );
            assert_eq!(got.kind, expected.kind.unwrap());
        }
        assert_eq!(dataset.episodes()[i].tasks, vec![expected.task.clone()]);
        global += frames.len();
    }
    let info = dataset.info();
    assert_eq!(info.total_frames as usize, global);
    let stats = dataset.stats().expect("stats.json is written");
    let action = &stats.0["action"];
    assert_eq!(action.count, vec![global as u64]);
    assert!(action.q01.iter().zip(&action.q99).all(|(lo, hi)| lo < hi));
    let decoded = decode_png("c", &dataset.read_images(EpisodeIndex(0), &[0]).unwrap()[0][0]).unwrap();
    assert_eq!((decoded.width, decoded.height, decoded.rgb.len()), (16, 16, 16 * 16 * 3));
}

#[test]
fn environment_state_is_written_read_back_and_normalised_by_the_mix() {
    let dir = tempfile::tempdir().unwrap();
    let config = small();
    let mut spec = synth::spec(&config);
    spec.environment_names = vec!["object_x".into(), "drawer_opening".into()];
    let mut writer = DatasetWriter::create(dir.path().join("ds"), spec).unwrap();
    let mut written = Vec::new();
    for i in 0..config.episodes {
        let mut episode = synth::episode(&config, i).unwrap();
        let frames = episode.action.len() / config.action_dim;
        episode.environment_state = (0..frames * 2).map(|v| (v + i) as f32 * 0.01).collect();
        written.push(episode.environment_state.clone());
        writer.add_episode(&episode).unwrap();
    }
    // An episode without the declared feature is refused, naming it.
    let mut bare = synth::episode(&config, 0).unwrap();
    bare.environment_state.clear();
    let message = writer.add_episode(&bare).unwrap_err().to_string();
    assert!(message.contains("observation.environment_state"), "{message}");
    let dataset = Dataset::open(&writer.finish().unwrap()).unwrap();
    assert_eq!(dataset.environment_dim(), 2);
    for (i, want) in written.iter().enumerate() {
        let frames = dataset.read_episode(EpisodeIndex(i as i64)).unwrap();
        assert_eq!(&frames.environment, want);
        assert_eq!(frames.environment_at(1), &want[2..4]);
    }
    let stats = sparkvla_data::stats::NormStats::compute(std::slice::from_ref(&dataset)).unwrap();
    let environment = stats.norm_stats.environment_state.as_ref().expect("the mix records it");
    assert_eq!(environment.count, vec![written.iter().map(|w| w.len() as u64 / 2).sum::<u64>()]);
    assert!(stats.environment().is_some());
    // Datasets without the feature keep norm_stats.json to openpi's two entries.
    let plain = synth::write_dataset(&dir.path().join("plain"), &config, &|| {}).unwrap();
    let plain = sparkvla_data::stats::NormStats::compute(&[Dataset::open(&plain).unwrap()]).unwrap();
    assert!(plain.norm_stats.environment_state.is_none());
    assert!(!serde_json::to_string(&plain).unwrap().contains("environment"));
}

#[test]
fn data_files_are_split_at_the_configured_size() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { episodes: 10, image_size: 32, ..SynthConfig::default() };
    let mut spec = synth::spec(&config);
    spec.data_files_size_in_mb = 0.05;
    spec.chunks_size = 3;
    let mut writer = DatasetWriter::create(dir.path().join("ds"), spec).unwrap();
    for i in 0..config.episodes {
        writer.add_episode(&synth::episode(&config, i).unwrap()).unwrap();
    }
    let root = writer.finish().unwrap();
    let dataset = Dataset::open(&root).unwrap();
    let mut files: Vec<_> =
        dataset.episodes().iter().map(|e| dataset.data_file(e.index).unwrap().to_path_buf()).collect();
    files.dedup();
    assert!(files.len() > 3, "{files:?}");
    assert!(
        files.iter().any(|f| f.to_string_lossy().contains("chunk-001")),
        "chunks_size = 3 starts chunk 1: {files:?}"
    );
    for i in 0..config.episodes {
        let frames = dataset.read_episode(EpisodeIndex(i as i64)).unwrap();
        assert_eq!(frames.action, synth::episode(&config, i).unwrap().action);
    }
}

#[test]
fn a_loader_refuses_datasets_that_changed_since_the_labels() {
    use sparkvla_data::loader::{DecisionLoader, LoaderConfig};
    let dir = tempfile::tempdir().unwrap();
    let a = synth::write_dataset(&dir.path().join("a"), &small(), &|| {}).unwrap();
    let b =
        synth::write_dataset(&dir.path().join("b"), &SynthConfig { episodes: 3, ..small() }, &|| {}).unwrap();
    let config = LabelConfig::default();
    let built_on = [Dataset::open(&a).unwrap()];
    let report = LabelBuilder::new(&config).build(&built_on).unwrap();
    let labels = LabelSet::from_build(report, &config, &built_on, &["a".into()]);
    let other = [Dataset::open(&b).unwrap()];
    let err = DecisionLoader::new(&other, &labels, LoaderConfig::default()).unwrap_err().to_string();
    assert!(err.contains("rebuild the labels"), "{err}");
    assert!(DecisionLoader::new(&built_on, &labels, LoaderConfig::default()).is_ok());
}

#[test]
fn the_writer_refuses_a_non_empty_folder() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keep.txt"), "x").unwrap();
    let err = DatasetWriter::create(dir.path(), DatasetSpec::new(20, 2, 2, vec![])).unwrap_err();
    assert!(err.to_string().contains("not empty"), "{err}");
    assert!(dir.path().join("keep.txt").exists());
}

#[test]
fn a_second_writer_of_one_dataset_is_refused_and_leaves_the_first_whole() {
    let dir = tempfile::tempdir().unwrap();
    let config = small();
    let root = dir.path().join("ds");
    let mut first = DatasetWriter::create(&root, synth::spec(&config)).unwrap();
    first.add_episode(&synth::episode(&config, 0).unwrap()).unwrap();
    // Before the lock, the second writer removed the first's staging folder to start afresh.
    let refused = DatasetWriter::create(&root, synth::spec(&config)).unwrap_err();
    assert!(matches!(refused, DataError::Locked { .. }), "{refused}");
    assert!(refused.to_string().contains("another process"), "{refused}");
    first.add_episode(&synth::episode(&config, 1).unwrap()).unwrap();
    let dataset = Dataset::open(&first.finish().unwrap()).unwrap();
    assert_eq!(dataset.episodes().len(), 2);
}

#[test]
fn label_stores_are_byte_identical_across_builds_and_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { kind: SynthKind::Mixed, ..small() };
    let root = synth::write_dataset(&dir.path().join("ds"), &config, &|| {}).unwrap();
    let label_config = LabelConfig::default();
    let mut outputs = Vec::new();
    for name in ["a", "b"] {
        let dataset = Dataset::open(&root).unwrap();
        let datasets = [dataset];
        let report = LabelBuilder::new(&label_config).build(&datasets).unwrap();
        let set = LabelSet::from_build(report, &label_config, &datasets, &["ds".into()]);
        set.write(&dir.path().join(name)).unwrap();
        outputs.push(set);
    }
    for file in ["labels.parquet", "labels.json"] {
        let a = std::fs::read(dir.path().join("a").join(file)).unwrap();
        let b = std::fs::read(dir.path().join("b").join(file)).unwrap();
        assert_eq!(a, b, "{file} differs between builds");
    }
    let read = LabelSet::read(&dir.path().join("a")).unwrap();
    assert_eq!(read, outputs[0]);
    assert!(read.table.kind.contains(&RecordKind::Rollout) && read.table.kind.contains(&RecordKind::Demo));
}
