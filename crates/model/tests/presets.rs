//! The shipped presets parse, derive consistent module configurations and have the
//! paper's sizes; bad presets fail with the field named. The paper preset is only
//! configured here, never allocated.

use std::path::{Path, PathBuf};

use sparkvla_model::{ModelError, ModelPreset};

fn preset_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(format!("{name}.toml"))
}

#[test]
fn paper_preset_has_table_5_sizes() {
    let preset = ModelPreset::from_file(&preset_path("paper")).unwrap();
    let config = preset.selector_config();
    assert_eq!(config.horizon(), 50);
    assert_eq!(config.vision.tokens_per_image(), 256);
    assert_eq!(config.pruning.grid_side, 16);
    assert_eq!((config.pruning.tokens, config.pruning.queries, config.pruning.width), (32, 4, 512));
    assert_eq!(
        (config.scorer.d_model, config.scorer.num_layers, config.scorer.num_heads, config.scorer.d_ff),
        (1024, 2, 8, 4096)
    );
    assert_eq!(config.context.layers, 8);
    assert_eq!(config.anchor.d_model, 2048);
    assert_eq!((config.lora.rank, config.lora.alpha), (16, 16.0));
    // SigLIP So400m/14 and Gemma-2B (PaliGemma's language model) by parameter count.
    let vision = config.vision.num_params();
    assert!((400_000_000..430_000_000).contains(&vision), "SigLIP So400m has {vision} parameters");
    let gemma = preset.backbone.num_params(18);
    assert!((2_400_000_000..2_600_000_000).contains(&gemma), "Gemma-2B has {gemma} parameters");
    let scorer = config.scorer.num_params();
    assert!((20_000_000..40_000_000).contains(&scorer), "scorer has {scorer} parameters");
}

#[test]
fn the_paper_file_is_the_paper_preset() {
    assert_eq!(ModelPreset::from_file(&preset_path("paper")).unwrap(), ModelPreset::paper());
}

#[test]
fn mini_preset_builds_the_same_graph_small() {
    let preset = ModelPreset::from_file(&preset_path("mini")).unwrap();
    let config = preset.selector_config();
    assert_eq!(config.horizon(), 50);
    assert_eq!(config.pruning.grid_side * config.pruning.grid_side, config.vision.tokens_per_image());
    assert!(preset.backbone.num_params(preset.backbone.num_hidden_layers) < 2_000_000);
    let planner = preset.planner_config();
    assert_eq!(planner.backbone, preset.backbone);
}

fn parse(text: &str) -> Result<ModelPreset, ModelError> {
    ModelPreset::from_toml_str(text, Path::new("edited.toml"))
}

#[test]
fn unknown_keys_are_rejected_with_the_nearest_name() {
    let text =
        std::fs::read_to_string(preset_path("mini")).unwrap().replace("d_ff = 256", "d_ff = 256\nd_fff = 3");
    let message = parse(&text).unwrap_err().to_string();
    assert!(message.contains("model.scorer.d_fff") && message.contains("model.scorer.d_ff"), "{message}");
    let text =
        std::fs::read_to_string(preset_path("mini")).unwrap().replace("num_layers = 2", "num_layer = 2");
    let message = parse(&text).unwrap_err().to_string();
    assert!(
        message.contains("unknown key `model.scorer.num_layer`; did you mean `model.scorer.num_layers`"),
        "{message}"
    );
}

#[test]
fn inconsistent_values_name_the_field() {
    let text = std::fs::read_to_string(preset_path("mini"))
        .unwrap()
        .replace("context_layers = 2", "context_layers = 9");
    let message = parse(&text).unwrap_err().to_string();
    assert!(message.contains("model.context_layers"), "{message}");
    let text =
        std::fs::read_to_string(preset_path("mini")).unwrap().replace("patch_size = 8", "patch_size = 7");
    let message = parse(&text).unwrap_err().to_string();
    assert!(message.contains("model.vision.image_size"), "{message}");
    let text = std::fs::read_to_string(preset_path("mini")).unwrap().replace("horizon = 50\n", "");
    let message = parse(&text).unwrap_err().to_string();
    assert!(message.contains("missing key `model.horizon`"), "{message}");
    let text = std::fs::read_to_string(preset_path("mini")).unwrap().replace("rank = 4", "rank = \"four\"");
    let message = parse(&text).unwrap_err().to_string();
    assert!(message.contains("edited.toml") && message.contains("invalid type"), "{message}");
}
