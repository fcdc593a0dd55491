//! The policy bundle: written, copied elsewhere and loaded back, it scores as the models it
//! was written from; an unknown format version, a missing file and a tensor of the wrong
//! shape are refused with an error naming the file.

use std::path::Path;

use burn::module::Module;

use burn::tensor::{Bool, Device, Tensor, TensorData};
use sparkvla_data::loader::ChunkSource;
use sparkvla_data::stats::{FeatureStats, NormStats, NormStatsEntries};
use sparkvla_model::bundle::{
    self, BUILD_REVISION, BundleContents, BundlePlanner, FORMAT_VERSION, MODEL_TOML, POLICY_JSON,
    PlannerWeights, PolicyBundle, PolicyManifest, SELECTOR_WEIGHTS, SelectorWeights,
};
use sparkvla_model::context::Commands;
use sparkvla_model::selector::SelectorObjective;
use sparkvla_model::tokenizer::CommandTokenizer;
use sparkvla_model::{ModelPreset, Selector, SelectorInput};

mod common;
use common::{preset, uniform};

fn stats(dim: usize, seed: u64) -> FeatureStats {
    let values: Vec<f32> = (0..dim * 10).map(|i| ((i as u64 * 31 + seed) % 17) as f32 / 4.0).collect();
    FeatureStats::compute(&values, dim)
}

fn manifest(preset: &ModelPreset, selector_weights: SelectorWeights) -> PolicyManifest {
    PolicyManifest {
        format_version: FORMAT_VERSION,
        preset: preset.name.clone(),
        objective: SelectorObjective::Unified,
        lambda_stop: Some(1.0),
        chunk: Some(ChunkSource::Recorded),
        cameras: vec!["observation.images.agentview".into(), "observation.images.wrist".into()],
        image_size: preset.vision.image_size,
        horizon: preset.horizon,
        state_dim: preset.state_dim,
        action_dim: preset.action_dim,
        planner_weights: PlannerWeights::Full,
        selector_weights,
        labels_hash: bundle::fingerprint("labels"),
        git_revision: BUILD_REVISION.into(),
        source_checkpoint: "runs/test/selector/checkpoints/step-0000001".into(),
        step: 1,
    }
}

/// Scores of one fixed decision.
fn scores(selector: &Selector, preset: &ModelPreset, device: &Device) -> Vec<f32> {
    let (h, image, d) = (preset.horizon, preset.vision.image_size, preset.backbone.hidden_size);
    let anchor = selector.anchor(uniform([1, 2, d], 4, device), &[2]);
    let output = selector.forward(SelectorInput {
        images: uniform([1, preset.cameras, 3, image, image], 1, device),
        state: uniform([1, preset.state_dim], 2, device),
        commands: Commands::from_ids(&[vec![5, 6, 7, 1]], 0, device),
        anchor,
        actions: uniform([1, h, preset.action_dim], 3, device),
        valid: Tensor::<2, Bool>::from_data(TensorData::new(vec![true; h + 1], [1, h + 1]), device),
        environment: None,
    });
    output.scores.into_data().convert::<f32>().try_to_vec::<f32>().unwrap()
}

/// A bundle written from fresh models (heads and LoRA moved off their initial values, so a
/// bundle that dropped them would score differently), and the scores of those models.
fn written(dir: &Path, selector_weights: SelectorWeights, device: &Device) -> Vec<f32> {
    let preset = preset();
    let planner = preset.planner_config().init(device);
    let config = preset.selector_config();
    let mut selector = Selector::from_planner(&config, &planner, device).with_lora(&config.lora);
    if selector_weights == SelectorWeights::TrainableWithVision {
        selector.vision = selector.vision.set_require_grad(true);
    }
    let selector = nudge(selector);
    let tokenizer =
        CommandTokenizer::build_word_level(["open the left drawer"], preset.planner.state_bins).unwrap();
    let stats = NormStats {
        norm_stats: NormStatsEntries {
            state: stats(preset.state_dim, 1),
            actions: stats(preset.action_dim, 2),
            environment_state: None,
        },
    };
    let contents = BundleContents {
        manifest: manifest(&preset, selector_weights),
        preset: &preset,
        tokenizer: &tokenizer,
        stats: &stats,
        planner: BundlePlanner::Module(&planner),
        selector: &selector,
    };
    bundle::write_bundle(dir, &contents).unwrap();
    scores(&selector, &preset, device)
}

/// Adds a small constant to every trained float (LoRA factors included); the frozen ones
/// stay the planner's.
fn nudge(selector: Selector) -> Selector {
    use burn::module::{Module, ModuleMapper, Param};
    struct Nudge;
    impl ModuleMapper for Nudge {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if param.is_require_grad() { param.map(|t| t.add_scalar(0.01)) } else { param }
        }
    }
    selector.map(&mut Nudge)
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

#[test]
fn a_bundle_copied_elsewhere_scores_as_the_models_it_was_written_from() {
    let device = Device::flex();
    let root = tempfile::tempdir().unwrap();
    for weights in [SelectorWeights::Trainable, SelectorWeights::TrainableWithVision, SelectorWeights::Merged]
    {
        let dir = root.path().join(format!("{weights:?}"));
        let expected = written(&dir, weights, &device);
        assert!(!root.path().join(format!(".{weights:?}.partial")).exists(), "the staging folder is gone");
        let moved = root.path().join(format!("moved-{weights:?}"));
        copy_dir(&dir, &moved);
        std::fs::remove_dir_all(&dir).unwrap();
        let loaded = PolicyBundle::load(&moved, &device).unwrap();
        assert_eq!(loaded.manifest.selector_weights, weights);
        let got = scores(&loaded.selector, &loaded.preset, &device);
        let diff = got.iter().zip(&expected).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "{weights:?}: scores differ by {diff} after the round trip");
        assert_eq!(loaded.stats.state().dim(), loaded.preset.state_dim);
    }
}

#[test]
fn unknown_versions_missing_files_and_wrong_shapes_are_refused_naming_the_file() {
    let device = Device::flex();
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("policy");
    written(&dir, SelectorWeights::Trainable, &device);
    let error = |dir: &Path| PolicyBundle::load(dir, &device).unwrap_err().to_string();

    let other = root.path().join("version");
    copy_dir(&dir, &other);
    let json = std::fs::read_to_string(other.join(POLICY_JSON)).unwrap();
    std::fs::write(other.join(POLICY_JSON), json.replace("\"format_version\": 1", "\"format_version\": 7"))
        .unwrap();
    let message = error(&other);
    assert!(message.contains("policy.json") && message.contains("format version 7"), "{message}");

    let missing = root.path().join("missing");
    copy_dir(&dir, &missing);
    std::fs::remove_file(missing.join(SELECTOR_WEIGHTS)).unwrap();
    let message = error(&missing);
    assert!(message.contains("selector.safetensors") && message.contains("missing"), "{message}");
    let message = error(root.path());
    assert!(message.contains("policy.json") && message.contains("not a policy bundle"), "{message}");

    // A model.toml with a wider scorer than the weights were written for.
    let shapes = root.path().join("shapes");
    copy_dir(&dir, &shapes);
    let toml = std::fs::read_to_string(shapes.join(MODEL_TOML)).unwrap();
    let scorer = toml.find("[model.scorer]").unwrap();
    let d_ff = scorer + toml[scorer..].find("d_ff = 256").unwrap();
    let wider = format!("{}d_ff = 320{}", &toml[..d_ff], &toml[d_ff + "d_ff = 256".len()..]);
    std::fs::write(shapes.join(MODEL_TOML), wider).unwrap();
    let message = error(&shapes);
    assert!(message.contains("selector.safetensors"), "{message}");

    // The manifest's widths must be the model's.
    let widths = root.path().join("widths");
    copy_dir(&dir, &widths);
    let json = std::fs::read_to_string(widths.join(POLICY_JSON)).unwrap();
    std::fs::write(widths.join(POLICY_JSON), json.replace("\"horizon\": 50", "\"horizon\": 10")).unwrap();
    let message = error(&widths);
    assert!(message.contains("policy.json") && message.contains("`horizon` is 10"), "{message}");

    // A bundle replaces only a bundle: a folder of other files is kept as it was.
    let foreign = root.path().join("notes");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("keep.txt"), "mine").unwrap();
    let message = bundle::copy_bundle(&dir, &foreign).unwrap_err().to_string();
    assert!(message.contains("not a policy bundle; refusing to replace it"), "{message}");
    assert_eq!(std::fs::read_to_string(foreign.join("keep.txt")).unwrap(), "mine");
    bundle::copy_bundle(&dir, &widths).unwrap();
    assert!(PolicyBundle::load(&widths, &device).is_ok(), "an earlier bundle is replaced");
    std::fs::write(widths.join("notes.txt"), "mine").unwrap();
    assert!(bundle::copy_bundle(&dir, &widths).is_err(), "a bundle with other files beside it is kept");
    assert!(widths.join("notes.txt").is_file());
}
