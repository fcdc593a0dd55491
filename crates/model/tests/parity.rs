//! Parity with HF `transformers` 4.57.1 on tiny random models: SigLIP tokens, Gemma
//! hidden states of every layer under a prefix-LM mask, greedy generation with and
//! without a bidirectional prompt, and the PaliGemma planner loaded from both the
//! HF and the LeRobot π0.5 key layouts. The goldens and the script that makes them
//! are described in `tests/goldens/README.md`; tolerance 1e-4 absolute.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Int, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors};
use sparkvla_model::ModelError;
use sparkvla_model::backbone::{BackboneConfig, BackboneInput, GenerationOptions};
use sparkvla_model::layers::prefix_lm_mask;
use sparkvla_model::planner::{FIRST_POSITION, PlannerConfig};
use sparkvla_model::vision::VisionConfig;
use sparkvla_model::weights::{checkpoint_keys, load_backbone, load_planner, load_vision};

const TOLERANCE: f32 = 1e-4;

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/goldens").join(name)
}

/// Tensors of one golden file, by name.
struct Golden {
    bytes: Vec<u8>,
}

impl Golden {
    fn open(name: &str) -> Self {
        Self { bytes: std::fs::read(golden(name)).unwrap_or_else(|e| panic!("{name}: {e}")) }
    }

    fn view(&self, key: &str) -> (Vec<usize>, Dtype, Vec<u8>) {
        let tensors = SafeTensors::deserialize(&self.bytes).expect("golden parses");
        let view = tensors.tensor(key).unwrap_or_else(|_| panic!("golden has no `{key}`"));
        (view.shape().to_vec(), view.dtype(), view.data().to_vec())
    }

    fn float<const D: usize>(&self, key: &str, device: &Device) -> Tensor<D> {
        let (shape, dtype, data) = self.view(key);
        assert_eq!(dtype, Dtype::F32, "{key}");
        let values: Vec<f32> =
            data.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect();
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    fn ints(&self, key: &str) -> (Vec<usize>, Vec<i64>) {
        let (shape, dtype, data) = self.view(key);
        assert_eq!(dtype, Dtype::I64, "{key}");
        (shape, data.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect())
    }

    fn int_tensor(&self, key: &str, device: &Device) -> Tensor<2, Int> {
        let (shape, values) = self.ints(key);
        Tensor::from_data(TensorData::new(values, shape), device)
    }
}

fn assert_close<const D: usize>(what: &str, ours: Tensor<D>, reference: Tensor<D>) {
    assert_eq!(ours.dims(), reference.dims(), "{what}: shape");
    let diff = (ours - reference).abs().max().into_scalar::<f32>();
    assert!(diff <= TOLERANCE, "{what}: max |Δ| = {diff} > {TOLERANCE}");
}

fn siglip_config() -> VisionConfig {
    VisionConfig::new()
        .with_hidden_size(32)
        .with_intermediate_size(64)
        .with_num_hidden_layers(2)
        .with_num_attention_heads(4)
        .with_image_size(32)
        .with_patch_size(8)
}

fn gemma_config() -> BackboneConfig {
    BackboneConfig::new()
        .with_vocab_size(128)
        .with_hidden_size(32)
        .with_intermediate_size(64)
        .with_num_hidden_layers(3)
        .with_num_attention_heads(4)
        .with_num_key_value_heads(1)
        .with_head_dim(8)
}

#[test]
fn siglip_tokens_match() {
    let device = Device::flex();
    let mut vision = siglip_config().init(&device);
    let report = load_vision(&mut vision, &golden("siglip.safetensors")).unwrap();
    assert_eq!(report.prefix, "vision_model.");
    assert!(report.unused.is_empty(), "{:?}", report.unused);
    let io = Golden::open("siglip_io.safetensors");
    let tokens = vision.forward(io.float(&"pixel_values", &device));
    assert_close("SigLIP last_hidden_state", tokens, io.float("last_hidden_state", &device));
}

#[test]
fn gemma_hidden_states_match_under_a_prefix_lm_mask() {
    let device = Device::flex();
    let mut gemma = gemma_config().init(&device);
    let report = load_backbone(&mut gemma, &golden("gemma.safetensors")).unwrap();
    assert_eq!(report.prefix, "model.");
    let io = Golden::open("gemma_io.safetensors");
    let (_, prefix) = io.ints("prefix_len");
    let prefix: Vec<usize> = prefix.iter().map(|&p| p as usize).collect();
    let blocked = prefix_lm_mask(&prefix, &[10, 10], 10, &device);
    let embeds = gemma.embed(io.int_tensor("input_ids", &device));
    let out = gemma.forward(BackboneInput::new(embeds).blocked(blocked).keep_hidden_states());
    // HF's hidden_states: the input of each layer, then the final-norm output.
    for (i, ours) in out.hidden_states.iter().take(3).enumerate() {
        assert_close(
            &format!("hidden_states_{i}"),
            ours.clone(),
            io.float(&format!("hidden_states_{i}"), &device),
        );
    }
    assert_close(
        "hidden_states_3",
        gemma.norm.forward(out.last.clone()),
        io.float("hidden_states_3", &device),
    );
    assert_close("logits", gemma.logits(out.last), io.float("logits", &device));
}

fn tokens(values: &[i64]) -> Vec<u32> {
    values.iter().map(|&t| t as u32).collect()
}

#[test]
fn gemma_greedy_generation_matches_causal_and_prefix_lm() {
    let device = Device::flex();
    let mut gemma = gemma_config().init(&device);
    load_backbone(&mut gemma, &golden("gemma.safetensors")).unwrap();
    let io = Golden::open("gemma_generate.safetensors");
    let prompt = gemma.embed(io.int_tensor("prompt_ids", &device));
    let options = |bidirectional| GenerationOptions {
        first_position: 0,
        bidirectional_prompt: bidirectional,
        eos: None,
        max_tokens: 8,
    };
    let causal = gemma.generate_greedy(prompt.clone(), &options(false));
    assert_eq!(causal.tokens, tokens(&io.ints("causal_tokens").1), "causal greedy tokens (KV cache)");
    let prefix_lm = gemma.generate_greedy(prompt, &options(true));
    assert_eq!(prefix_lm.tokens, tokens(&io.ints("prefix_lm_tokens").1), "prefix-LM greedy tokens");
    assert_close(
        "penultimate state of the last token",
        prefix_lm.penultimate,
        io.float("prefix_lm_penultimate", &device),
    );
}

fn planner_config() -> PlannerConfig {
    PlannerConfig::new(siglip_config(), gemma_config())
}

fn check_planner(checkpoint: &str) -> Vec<String> {
    let device = Device::flex();
    let mut planner = planner_config().init(&device);
    let report = load_planner(&mut planner, &golden(checkpoint)).unwrap();
    let io = Golden::open("paligemma_io.safetensors");
    let pixels = io.float::<4>("pixel_values", &device).unsqueeze_dim::<5>(1); // one camera
    // HF's image features carry the 1/√d that the decoder's √d input scaling undoes.
    let features = io.float::<3>("image_features", &device) * 32f32.sqrt();
    assert_close("image features", planner.image_embeddings(pixels.clone()), features);
    let ids = io.int_tensor("input_ids", &device).narrow(1, 16, 5);
    let prompt = planner.prompt_embeddings(pixels.clone(), ids.clone());
    let out = planner.language_model.forward(BackboneInput::new(prompt).first_position(FIRST_POSITION));
    assert_close(
        "prefix logits",
        planner.language_model.logits(out.last),
        io.float("prefix_logits", &device),
    );
    // Teacher forcing over a ragged batch: each row predicts its command from its own prompt.
    let prompt: Vec<u32> = tokens(&io.ints("input_ids").1[16..]);
    let generated = tokens(&io.ints("generated_tokens").1);
    let short_prompt = prompt[..3].to_vec();
    let both = Tensor::cat(vec![pixels.clone(), pixels.clone()], 0);
    let batched = planner.command_logits(
        both,
        &[prompt.clone(), short_prompt.clone()],
        &[generated[..4].to_vec(), generated[..2].to_vec()],
        0,
    );
    let first = planner.command_logits(pixels.clone(), &[prompt.clone()], &[generated[..4].to_vec()], 0);
    let second = planner.command_logits(pixels.clone(), &[short_prompt], &[generated[..2].to_vec()], 0);
    assert_close("ragged row 0", batched.clone().narrow(0, 0, 1), first.clone());
    assert_close("ragged row 1", batched.narrow(0, 1, 1).narrow(1, 0, 2), second);
    // Its first prediction is the prompt's last position.
    let last_prompt = io.float::<3>("prefix_logits", &device).narrow(1, 20, 1);
    assert_close("first command logits", first.narrow(1, 0, 1), last_prompt);

    let stops_early = planner.generate(pixels.clone(), ids.clone(), generated[0], 6);
    assert_eq!(stops_early.tokens, vec![generated[0]], "generation ends at the end-of-sequence token");
    let generation = planner.generate(pixels, ids, 2, 6);
    assert_eq!(generation.tokens, tokens(&io.ints("generated_tokens").1), "PaliGemma greedy tokens");
    assert_close("anchor source", generation.penultimate, io.float("generated_penultimate", &device));
    report.unclaimed
}

#[test]
fn paligemma_planner_matches_from_hf_keys() {
    let unclaimed = check_planner("paligemma.safetensors");
    assert_eq!(unclaimed, vec!["lm_head.weight".to_owned()]);
}

#[test]
fn paligemma_planner_matches_from_lerobot_pi05_keys() {
    let mut unclaimed = check_planner("pi05.safetensors");
    unclaimed.sort();
    assert_eq!(
        unclaimed,
        [
            "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.weight",
            "paligemma_with_expert.gemma_expert.model.norm.weight",
            "paligemma_with_expert.paligemma.lm_head.weight",
        ]
    );
}

#[test]
fn a_shallow_backbone_loads_only_its_layers() {
    let device = Device::flex();
    // A planner must hold every layer of its checkpoint: a shallower one is refused.
    let mut truncated =
        PlannerConfig::new(siglip_config(), gemma_config().with_num_hidden_layers(2)).init(&device);
    let error = load_planner(&mut truncated, &golden("paligemma.safetensors")).unwrap_err().to_string();
    assert!(error.contains("layers.2."), "{error}");

    let mut shallow = gemma_config().init_layers(2, &device);
    let report = load_backbone(&mut shallow, &golden("gemma.safetensors")).unwrap();
    assert!(
        !report.unused.is_empty() && report.unused.iter().all(|k| k.starts_with("model.layers.2.")),
        "{:?}",
        report.unused
    );
    let io = Golden::open("gemma_io.safetensors");
    let blocked = prefix_lm_mask(&[6, 4], &[10, 10], 10, &device);
    let out = shallow
        .forward(BackboneInput::new(shallow.embed(io.int_tensor("input_ids", &device))).blocked(blocked));
    assert_close("output of layer 1", out.last, io.float("hidden_states_2", &device));

    // The same through a layer range of the full decoder.
    let mut full = gemma_config().init(&device);
    load_backbone(&mut full, &golden("gemma.safetensors")).unwrap();
    let blocked = prefix_lm_mask(&[6, 4], &[10, 10], 10, &device);
    let input =
        BackboneInput::new(full.embed(io.int_tensor("input_ids", &device))).blocked(blocked).layers(0..2);
    assert_close("layers 0..2", full.forward(input).last, io.float("hidden_states_2", &device));
}

#[test]
fn the_embedding_is_read_from_a_tied_head_when_it_is_absent() {
    let bytes = std::fs::read(golden("gemma.safetensors")).unwrap();
    let tensors = SafeTensors::deserialize(&bytes).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView<'_>)> =
        tensors.tensors().into_iter().filter(|(name, _)| name != "model.embed_tokens.weight").collect();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("head-only.safetensors");
    safetensors::serialize_to_file(kept, None, &file).unwrap();
    assert!(!checkpoint_keys(&file).unwrap().contains(&"model.embed_tokens.weight".to_owned()));
    let device = Device::flex();
    let mut gemma = gemma_config().init(&device);
    load_backbone(&mut gemma, &file).unwrap();
    let mut reference = gemma_config().init(&device);
    load_backbone(&mut reference, &golden("gemma.safetensors")).unwrap();
    assert_close("embedding", gemma.embed_tokens.weight.val(), reference.embed_tokens.weight.val());
}

#[test]
fn shape_mismatches_and_wrong_files_are_named() {
    let device = Device::flex();
    let mut wider = gemma_config().with_intermediate_size(48).init(&device);
    let error = load_backbone(&mut wider, &golden("gemma.safetensors")).unwrap_err();
    match &error {
        ModelError::Shape { key, .. } => {
            assert!(key.starts_with("model.layers.") && key.contains("mlp"), "{error}")
        }
        other => panic!("expected a shape error, got {other}"),
    }
    let mut gemma = gemma_config().init(&device);
    let error = load_backbone(&mut gemma, &golden("siglip.safetensors")).unwrap_err().to_string();
    assert!(error.contains("siglip.safetensors") && error.contains("Backbone"), "{error}");
    let error = load_backbone(&mut gemma, &golden("absent.safetensors")).unwrap_err().to_string();
    assert!(error.contains("absent.safetensors"), "{error}");
}

#[test]
fn half_precision_checkpoints_load_into_the_run_dtype() {
    // bf16 by truncating each f32 to its upper 16 bits, as a bf16 export stores it.
    let bytes = std::fs::read(golden("siglip.safetensors")).unwrap();
    let tensors = SafeTensors::deserialize(&bytes).unwrap();
    let halves: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .tensors()
        .into_iter()
        .map(|(name, view)| {
            let data = view.data().chunks_exact(4).flat_map(|b| [b[2], b[3]]).collect();
            (name, view.shape().to_vec(), data)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = halves
        .iter()
        .map(|(name, shape, data)| {
            (name.clone(), safetensors::tensor::TensorView::new(Dtype::BF16, shape.clone(), data).unwrap())
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("siglip-bf16.safetensors");
    safetensors::serialize_to_file(views, None, &file).unwrap();

    let device = Device::flex();
    let mut vision = siglip_config().init(&device);
    load_vision(&mut vision, &file).unwrap();
    assert_eq!(vision.post_layernorm.gamma.val().dtype(), burn::tensor::DType::F32);
    let io = Golden::open("siglip_io.safetensors");
    let tokens = vision.forward(io.float(&"pixel_values", &device));
    let diff = (tokens - io.float::<3>("last_hidden_state", &device)).abs().max().into_scalar::<f32>();
    assert!(diff < 0.2, "bf16 weights drift too far: {diff}");
}
