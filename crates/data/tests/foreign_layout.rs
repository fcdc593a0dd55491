//! Datasets written without this crate's writer, in LeRobot's own layouts, read and label
//! correctly.

mod common;

use common::{ACTION_DIM, CAMERA, ForeignEpisode, STATE_DIM, action_value, state_value, write_v3, write_v21};
use sparkvla_data::labels::{LabelBuilder, LabelConfig, LabelSet};
use sparkvla_data::loader::{ChunkSource, DecisionLoader, LoaderConfig};
use sparkvla_data::{Dataset, EpisodeIndex, SampleId};

fn episodes() -> Vec<ForeignEpisode> {
    let mut rollout =
        ForeignEpisode::new(40, &[("open the drawer", 0, Some(15)), ("store the cup", 16, None)]);
    rollout.kind = "rollout";
    vec![
        ForeignEpisode::new(30, &[("pick up the cup", 0, Some(29))]),
        ForeignEpisode::new(25, &[("pick up the bowl", 0, Some(10)), ("place the bowl", 11, Some(24))]),
        rollout,
    ]
}

fn check_dataset(dataset: &Dataset) {
    assert_eq!(dataset.episodes().len(), 3);
    assert_eq!((dataset.state_dim(), dataset.action_dim()), (STATE_DIM, ACTION_DIM));
    assert_eq!(dataset.cameras(), &[CAMERA.to_string()]);
    assert_eq!(dataset.tasks().values().next().map(String::as_str), Some("tidy the table"));
    for (ep, length) in [(0usize, 30usize), (1, 25), (2, 40)] {
        let frames = dataset.read_episode(EpisodeIndex(ep as i64)).unwrap();
        assert_eq!(frames.len(), length);
        assert_eq!(frames.state_at(7)[2], state_value(ep, 7, 2));
        assert_eq!(frames.action_at(length - 1)[6], action_value(ep, length - 1, 6));
    }
    let images = dataset.read_images(EpisodeIndex(1), &[3, 0]).unwrap();
    let decoded = sparkvla_data::loader::decode_png(CAMERA, &images[0][0]).unwrap();
    assert_eq!(decoded.rgb[0], (31 + 3) as u8, "episode 1, frame 3");

    // 30 + (11 + 14) + (16 + 24) decision samples: every frame of each successful segment up
    // to the end of its record, and the failed segment's 24 frames.
    let config = LabelConfig::default();
    let report = LabelBuilder::new(&config).build(std::slice::from_ref(dataset)).unwrap();
    let labels = LabelSet::from_build(report, &config, std::slice::from_ref(dataset), &["x".into()]);
    assert_eq!(labels.table.len(), 30 + 25 + 14 + 40 + 24);
    assert_eq!(labels.manifest.counts["rollout/failure"], 24);
    let loader = DecisionLoader::new(
        std::slice::from_ref(dataset),
        &labels,
        LoaderConfig { normalize: false, ..LoaderConfig::default() },
    )
    .unwrap();
    // Episode 0 gives samples 0..30, episode 1's first segment 30..55 (t = 0..=24), so
    // sample 55 is episode 1, segment 1, t = 11.
    let sample = loader.load_one(SampleId(55), 0).unwrap();
    assert_eq!((sample.sample.episode_index, sample.sample.t), (EpisodeIndex(1), 11));
    assert_eq!(sample.command, "place the bowl");
    assert_eq!(sample.history, vec!["pick up the bowl".to_string()]);
    assert_eq!(sample.onset.frame, 11);
    assert_eq!(sample.chunk[0], action_value(1, 11, 0));
    // 25 − 11 = 14 recorded actions remain; the rest of the chunk is padding.
    assert_eq!(sample.chunk_valid.iter().filter(|v| **v).count(), 14);
    assert!(sample.chunk[14 * ACTION_DIM..].iter().all(|v| *v == 0.0));
    assert_eq!(sample.labels.valid.iter().filter(|v| **v).count(), 15);
    assert_eq!(sample.images[0].rgb[0], (31 + 11) as u8);
    // A dataset from elsewhere records no executor proposals: asking for them says so.
    let message = DecisionLoader::new(
        std::slice::from_ref(dataset),
        &labels,
        LoaderConfig { normalize: false, chunk: ChunkSource::Proposal, ..LoaderConfig::default() },
    )
    .unwrap_err()
    .to_string();
    assert!(message.contains("meta/proposals.parquet") && message.contains("missing"), "{message}");
}

#[test]
fn a_lerobot_v3_dataset_with_list_columns_split_over_files_reads_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    write_v3(dir.path(), &episodes(), 2);
    let dataset = Dataset::open(dir.path()).unwrap();
    assert_eq!(dataset.info().codebase_version, sparkvla_data::lerobot::CodebaseVersion::V3_0);
    assert_ne!(dataset.data_file(EpisodeIndex(0)).unwrap(), dataset.data_file(EpisodeIndex(2)).unwrap());
    check_dataset(&dataset);
}

#[test]
fn episodes_spanning_several_row_groups_read_exactly() {
    let dir = tempfile::tempdir().unwrap();
    // 7-row groups: every episode starts and ends inside a group and spans several.
    common::ROW_GROUP_ROWS.with(|r| r.set(Some(7)));
    write_v3(dir.path(), &episodes(), 1);
    common::ROW_GROUP_ROWS.with(|r| r.set(None));
    let file = std::fs::File::open(dir.path().join("data/chunk-000/file-000.parquet")).unwrap();
    let groups = parquet::file::reader::FileReader::num_row_groups(
        &parquet::file::reader::SerializedFileReader::new(file).unwrap(),
    );
    assert_eq!(groups, (30 + 25 + 40usize).div_ceil(7));
    let dataset = Dataset::open(dir.path()).unwrap();
    check_dataset(&dataset);
}

#[test]
fn a_lerobot_v21_dataset_reads_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    write_v21(dir.path(), &episodes());
    let dataset = Dataset::open(dir.path()).unwrap();
    assert_eq!(dataset.info().codebase_version, sparkvla_data::lerobot::CodebaseVersion::V2_1);
    assert!(dataset.info().extra.contains_key("total_chunks"), "unknown keys are kept");
    check_dataset(&dataset);

    // v2.1 has no stats.json: compute one, and the normalising loader works.
    let stats = dataset.compute_stats().unwrap();
    assert_eq!(stats.0["action"].count, vec![95]);
    assert_eq!(stats.0["observation.state"].min[0], state_value(0, 0, 0) as f64);
    stats.write(&dir.path().join("meta/stats.json")).unwrap();
    let dataset = Dataset::open(dir.path()).unwrap();
    let config = LabelConfig::default();
    let report = LabelBuilder::new(&config).build(std::slice::from_ref(&dataset)).unwrap();
    let labels = LabelSet::from_build(report, &config, std::slice::from_ref(&dataset), &["x".into()]);
    let loader =
        DecisionLoader::new(std::slice::from_ref(&dataset), &labels, LoaderConfig::default()).unwrap();
    let sample = loader.load_one(SampleId(0), 0).unwrap();
    assert!(sample.state.iter().chain(&sample.chunk).all(|v| (-1.0..=1.0).contains(v)));
}
