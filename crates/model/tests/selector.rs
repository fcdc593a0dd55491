//! The whole selector on the mini preset: shapes, the anchor cache path, LoRA
//! starting as the identity, which parameters train in selector mode, and the
//! trainable-weight file round trip.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use sparkvla_model::context::Commands;
use sparkvla_model::selector::LoraConfig;
use sparkvla_model::weights::{export_merged, is_trainable, load_merged, load_trainable, save_trainable};
use sparkvla_model::{Selector, SelectorConfig, SelectorInput, decide_batch};

mod common;
use common::{preset, uniform};

struct Batch {
    input: SelectorInput,
    pool: Tensor<3>,
}

fn batch(config: &SelectorConfig, b: usize, device: &Device) -> Batch {
    let h = config.horizon();
    let image = config.vision.image_size;
    let d = config.context.backbone.hidden_size;
    let valid: Vec<bool> = (0..b).flat_map(|row| (0..=h).map(move |n| n <= h - row * 7)).collect();
    let commands = Commands::from_ids(&[vec![5, 6, 7], vec![8, 9]], 0, device);
    Batch {
        input: SelectorInput {
            images: uniform([b, config.cameras, 3, image, image], 1, device),
            state: uniform([b, config.context.state_dim], 2, device),
            commands,
            anchor: Tensor::zeros([b, d], device),
            actions: uniform([b, h, config.scorer.action_dim], 3, device),
            valid: Tensor::<2, Bool>::from_data(TensorData::new(valid, [b, h + 1]), device),
            environment: None,
        },
        pool: uniform([b, 3, d], 4, device),
    }
}

#[test]
fn scores_stop_and_every_prefix() {
    let device = Device::flex();
    let config = preset().selector_config();
    let selector = config.init(&device);
    let mut batch = batch(&config, 2, &device);
    batch.input.anchor = selector.anchor(batch.pool, &[3, 1]);
    let valid = batch.input.valid.clone();
    let out = selector.forward(batch.input);
    assert_eq!(out.scores.dims(), [2, config.horizon() + 1]);
    assert_eq!(out.coordinates.dims(), [2, config.cameras, config.pruning.tokens, 2]);
    let decisions = decide_batch(&out.scores, &valid);
    assert_eq!(decisions.len(), 2);
}

#[test]
fn the_privileged_probe_reads_the_simulator_state() {
    let device = Device::flex();
    let config = preset().selector_config().with_environment_dim(5);
    let selector = config.init(&device);
    let scores = |environment: Tensor<2>| {
        let mut batch = batch(&config, 2, &device);
        batch.input.anchor = selector.anchor(batch.pool, &[3, 1]);
        batch.input.environment = Some(environment);
        selector.forward(batch.input).scores
    };
    let a = scores(uniform([2, 5], 11, &device));
    let b = scores(uniform([2, 5], 12, &device));
    assert_eq!(a.dims(), [2, config.horizon() + 1]);
    let change: f32 = (a - b).abs().max().into_scalar();
    assert!(change > 1e-4, "the simulator state reaches the scores (max change {change})");
    assert!(preset().selector_config().init(&device).environment.is_none(), "the policy has no such input");
}

fn context_hidden(selector: &Selector, config: &SelectorConfig, device: &Device) -> Tensor<2> {
    let batch = batch(config, 2, device);
    let visual =
        uniform([2, config.cameras * config.pruning.tokens, config.context.backbone.hidden_size], 9, device);
    selector.context.forward(visual, batch.input.state, &batch.input.commands)
}

#[test]
fn lora_starts_as_the_identity_and_merges_back() {
    let device = Device::flex().autodiff();
    let config = preset().selector_config();
    let selector = config.init(&device);
    let frozen = context_hidden(&selector, &config, &device);
    let adapted = selector.with_lora(&LoraConfig::new());
    let with_adapters = context_hidden(&adapted, &config, &device);
    let diff = (frozen - with_adapters.clone()).abs().max().into_scalar::<f32>();
    assert!(diff < 1e-6, "fresh LoRA changed m_t by {diff}");
    let merged = context_hidden(&adapted.materialize(), &config, &device);
    let diff = (merged - with_adapters).abs().max().into_scalar::<f32>();
    assert!(diff < 1e-5, "merging LoRA changed m_t by {diff}");
}

/// Collects which float parameters got a gradient, by module path.
struct GradientReport<'a> {
    grads: &'a burn::tensor::Gradients,
    path: Vec<String>,
    with: Vec<String>,
    without: Vec<String>,
}

impl ModuleVisitor for GradientReport<'_> {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_owned());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let path = self.path.join(".");
        let has = param.val().grad(self.grads).is_some_and(|g| g.abs().sum().into_scalar::<f32>() > 0.0);
        if has { self.with.push(path) } else { self.without.push(path) }
    }
}

#[test]
fn selector_mode_trains_only_lora_and_heads() {
    let device = Device::flex().autodiff();
    let config = preset().selector_config();
    let selector = config.init(&device).with_lora(&LoraConfig::new());
    let mut batch = batch(&config, 2, &device);
    batch.input.anchor = selector.anchor(batch.pool.clone(), &[3, 2]);
    let out = selector.forward(batch.input);
    let grads = out.scores.sum().backward();
    let mut report =
        GradientReport { grads: &grads, path: Vec::new(), with: Vec::new(), without: Vec::new() };
    selector.visit(&mut report);
    let frozen_got_gradient: Vec<_> = report
        .with
        .iter()
        .filter(|p| p.starts_with("vision") || (p.starts_with("context.backbone") && !p.contains("lora")))
        .collect();
    assert!(frozen_got_gradient.is_empty(), "frozen parameters received gradients: {frozen_got_gradient:?}");
    for part in ["anchor.", "pruning.coord_mlp", "pruning.w_v", "scorer.", "context.state_mlp", "lora"] {
        assert!(
            report.with.iter().any(|p| p.starts_with(part) || p.contains(part)),
            "no gradient reached {part}: {:?}",
            report.with
        );
    }
}

/// Shifts every trainable parameter, as training would.
struct Perturb {
    path: Vec<String>,
}

impl ModuleMapper for Perturb {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_owned());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if is_trainable(&self.path.join(".")) { param.map(|t| t.clone() + t.cos() * 0.05) } else { param }
    }
}

#[test]
fn trainable_weights_round_trip() {
    let device = Device::flex();
    let config = preset().selector_config();
    let base = config.init(&device);
    let trained = base.clone().with_lora(&LoraConfig::new()).map(&mut Perturb { path: Vec::new() });
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("selector.safetensors");
    save_trainable(&trained, &file).unwrap();

    // Same frozen weights, fresh heads and adapters: only the file can make it agree.
    let mut fresh =
        Selector { anchor: config.anchor.init(&device), scorer: config.scorer.init(&device), ..base }
            .with_lora(&LoraConfig::new());
    let scores = |selector: &Selector| selector.forward(batch(&config, 2, &device).input).scores;
    let before = (scores(&trained) - scores(&fresh)).abs().max().into_scalar::<f32>();
    assert!(before > 1e-3, "the copies must differ before loading");
    let report = load_trainable(&mut fresh, &file).unwrap();
    assert!(report.applied.iter().any(|p| p.ends_with(".lora.b")), "LoRA factors are part of the file");
    let keys = sparkvla_model::weights::checkpoint_keys(&file).unwrap();
    assert!(keys.iter().all(|k| is_trainable(k)), "frozen weights were written: {keys:?}");
    assert!(
        keys.iter().any(|k| k.starts_with("context.state_mlp."))
            && keys.iter().any(|k| k.starts_with("pruning."))
    );
    let after = (scores(&trained) - scores(&fresh)).abs().max().into_scalar::<f32>();
    assert!(after < 1e-6, "reloaded selector differs by {after}");
}

#[test]
fn the_anchor_cache_fuses_the_history_once_per_subtask() {
    let device = Device::flex();
    let config = preset().selector_config();
    let selector = config.init(&device);
    let d = config.context.backbone.hidden_size;
    let states: Vec<Tensor<2>> = (0..3).map(|k| uniform([1, d], 30 + k, &device)).collect();
    let mut cache = sparkvla_model::AnchorCache::default();
    assert!(cache.current().is_none());
    let mut fused = Vec::new();
    for state in &states {
        fused.push(cache.begin_subtask(&selector, state.clone()));
    }
    assert_eq!(cache.len(), 3);
    let pool = Tensor::cat(states.iter().map(|s| s.clone().reshape([1, 1, d])).collect(), 1);
    let batched = selector.anchor(pool, &[3]);
    let diff = (batched - fused[2].clone()).abs().max().into_scalar::<f32>();
    assert!(diff < 1e-5, "cached α_3 differs from the batched one by {diff}");
    let diff = (cache.current().unwrap().clone() - fused[2].clone()).abs().max().into_scalar::<f32>();
    assert_eq!(diff, 0.0);
}

#[test]
fn merged_export_needs_no_adapters() {
    let device = Device::flex();
    let config = preset().selector_config();
    let trained = config.init(&device).with_lora(&LoraConfig::new()).map(&mut Perturb { path: Vec::new() });
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("merged.safetensors");
    export_merged(&trained, &file).unwrap();
    let keys = sparkvla_model::weights::checkpoint_keys(&file).unwrap();
    assert!(keys.iter().all(|k| !k.contains("lora")), "merged export still holds adapters");
    let mut plain = config.init(&device);
    load_merged(&mut plain, &file).unwrap();
    let scores = |selector: &Selector| selector.forward(batch(&config, 2, &device).input).scores;
    let diff = (scores(&trained) - scores(&plain)).abs().max().into_scalar::<f32>();
    assert!(diff < 1e-4, "merged selector differs by {diff}");
}

#[test]
fn adapters_offered_to_a_selector_without_them_are_refused() {
    let device = Device::flex();
    let config = preset().selector_config();
    let trained = config.init(&device).with_lora(&LoraConfig::new());
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("selector.safetensors");
    save_trainable(&trained, &file).unwrap();
    let mut plain = config.init(&device);
    let error = load_trainable(&mut plain, &file).unwrap_err().to_string();
    assert!(error.contains("lora") && error.contains("with_lora"), "{error}");
}

#[test]
fn context_ignores_command_padding() {
    let device = Device::flex();
    let config = preset().selector_config();
    let selector = config.init(&device);
    let d = config.context.backbone.hidden_size;
    let visual = uniform([1, config.cameras * config.pruning.tokens, d], 40, &device);
    let state = uniform([1, config.context.state_dim], 41, &device);
    let alone = selector.context.forward(
        visual.clone(),
        state.clone(),
        &Commands::from_ids(&[vec![5, 6]], 0, &device),
    );
    let padded = selector.context.forward(
        Tensor::cat(vec![visual.clone(), visual], 0),
        Tensor::cat(vec![state.clone(), state], 0),
        &Commands::from_ids(&[vec![5, 6], vec![7, 8, 9, 10, 11]], 3, &device),
    );
    let diff = (alone - padded.narrow(0, 0, 1)).abs().max().into_scalar::<f32>();
    assert!(diff < 1e-5, "m_t moved by {diff} when padded beside a longer command");
}

#[test]
fn a_selector_built_on_a_planner_shares_its_frozen_weights() {
    let device = Device::flex();
    let preset = preset();
    let planner = preset.planner_config().init(&device);
    let selector = Selector::from_planner(&preset.selector_config(), &planner, &device);
    assert_eq!(selector.context.backbone.layers.len(), preset.context_layers);
    let same = |a: Tensor<2>, b: Tensor<2>| (a - b).abs().max().into_scalar::<f32>() == 0.0;
    assert!(same(
        selector.context.backbone.layers[1].self_attn.q_proj.weight.val(),
        planner.language_model.layers[1].self_attn.q_proj.weight.val()
    ));
    assert!(same(
        selector.vision.post_layernorm.gamma.val().unsqueeze(),
        planner.vision_tower.post_layernorm.gamma.val().unsqueeze()
    ));
}

#[test]
fn teacher_forced_anchor_sources_match_generation() {
    let device = Device::flex();
    let preset = preset();
    let planner = preset.planner_config().init(&device);
    let image = preset.vision.image_size;
    let prompts = [vec![2u32, 11, 12, 13], vec![2, 14, 15]];
    let mut sources = Vec::new();
    let mut commands = Vec::new();
    for (i, prompt) in prompts.iter().enumerate() {
        let pixels = uniform([1, preset.cameras, 3, image, image], 10 + i as u64, &device);
        let ids = prompt.iter().map(|&t| i64::from(t)).collect::<Vec<_>>();
        let ids = Tensor::from_data(TensorData::new(ids, [1, prompt.len()]), &device);
        let generation = planner.generate(pixels, ids, 1, 6);
        sources.push(generation.penultimate);
        commands.push(generation.tokens);
    }
    let pixels = Tensor::cat(
        (0..2).map(|i| uniform([1, preset.cameras, 3, image, image], 10 + i, &device)).collect(),
        0,
    );
    let forced = planner.anchor_sources(pixels, &prompts, &commands, 0);
    let diff = (forced - Tensor::cat(sources, 0)).abs().max().into_scalar::<f32>();
    assert!(diff < 1e-4, "teacher-forced anchor sources differ from generation by {diff}");
}

#[test]
fn planner_lora_trains_only_adapters() {
    let device = Device::flex().autodiff();
    let preset = preset();
    let planner = preset.planner_config().init(&device).with_lora(&LoraConfig::new().with_rank(2));
    struct Trainable(Vec<String>, Vec<String>);
    impl ModuleVisitor for Trainable {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.1.push(name.to_owned());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.1.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.val().is_require_grad() {
                self.0.push(self.1.join("."));
            }
        }
    }
    let mut trainable = Trainable(Vec::new(), Vec::new());
    planner.visit(&mut trainable);
    assert!(!trainable.0.is_empty());
    assert!(trainable.0.iter().all(|p| p.contains(".lora.")), "{:?}", trainable.0);
}
