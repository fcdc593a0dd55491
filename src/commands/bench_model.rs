//! `sparkvla bench scorer|selector`: training-step throughput of the scoring head
//! (against the PyTorch eager reference `scripts/bench_reference.py`, run as a child
//! process with the same shapes and threads) and of the whole selector (against
//! `scripts/bench_selector_reference.py`, which first shows it computes burn's loss on
//! burn's weights and batch), and the latency of one closed-loop decision.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context as _;
use burn::module::Module;
use burn::tensor::{Bool, Device, Tensor, TensorData};
use clap::Args;
use serde::Deserialize;
use sparkvla_model::context::Commands;
use sparkvla_model::device::DeviceKind;
use sparkvla_model::selector::SelectorConfig;
use sparkvla_model::selector::SelectorVision;
use sparkvla_model::weights::save_module;
use sparkvla_model::{ModelPreset, SelectorInput};
use sparkvla_train::RunConfig;
use sparkvla_train::loss::{SelectorTargets, selector_loss};
use sparkvla_train::micro_batch::{self, StepLoss};
use sparkvla_train::optim::adamw;

use super::bench::{ReferenceArgs, repo_file, run_reference};

#[derive(Debug, Args)]
pub struct ScorerBench {
    /// Preset name (`mini`, `paper`) or a preset file.
    #[arg(long, default_value = "paper")]
    preset: String,
    /// Decisions per step.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Timed steps (after the warm-up).
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// Untimed warm-up steps.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Compute device: flex, libtorch (feature tch) or cuda[:N] (feature cuda).
    #[arg(long, default_value = "flex")]
    device: DeviceKind,
    /// Parts each step's batch is split into, their forward and backward passes run at
    /// once on threads of their own, as training does (`train.micro_batch_parts`); 0 = one
    /// per core on flex, one elsewhere. One by default, as configs/paper.toml: the paper
    /// preset's operations spread over the cores themselves.
    #[arg(long, default_value_t = 1)]
    parts: usize,
    #[command(flatten)]
    reference: ReferenceArgs,
}

#[derive(Debug, Args)]
pub struct SelectorBench {
    /// Preset name (`mini`, `paper`) or a preset file.
    #[arg(long, default_value = "mini")]
    preset: String,
    /// Decisions per training step.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Timed training steps.
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Timed single decisions.
    #[arg(long, default_value_t = 20)]
    decisions: usize,
    /// Compute device: flex, libtorch (feature tch) or cuda[:N] (feature cuda).
    #[arg(long, default_value = "flex")]
    device: DeviceKind,
    /// Parts each step's batch is split into, their forward and backward passes run at
    /// once on threads of their own, as training does (`train.micro_batch_parts`); 0 = one
    /// per core on flex, one elsewhere (as configs/mini.toml).
    #[arg(long, default_value_t = 0)]
    parts: usize,
    /// Whether the step trains the vision tower or keeps it frozen
    /// (`train.selector.vision`); by default what the preset file says (configs/mini.toml
    /// trains it, configs/paper.toml keeps it frozen).
    #[arg(long, value_enum)]
    vision: Option<VisionChoice>,
    #[command(flatten)]
    reference: ReferenceArgs,
}

/// `train.selector.vision` as a flag.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum VisionChoice {
    Frozen,
    Trained,
}

/// The file a `--preset` names: a shipped preset's config, or a path.
fn preset_path(name: &str) -> PathBuf {
    match name {
        "mini" | "paper" => repo_file(&format!("configs/{name}.toml")),
        other => PathBuf::from(other),
    }
}

fn load_preset(name: &str) -> anyhow::Result<ModelPreset> {
    Ok(ModelPreset::from_file(&preset_path(name))?)
}

fn uniform<const D: usize>(shape: [usize; D], seed: u64, device: &Device) -> Tensor<D> {
    let mut state = seed;
    let count: usize = shape.iter().product();
    let values = (0..count)
        .map(|_| {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Validity with the first row running past its episode end half-way, as the reference.
fn validity(batch: usize, horizon: usize, device: &Device) -> Tensor<2, Bool> {
    Tensor::from_data(TensorData::new(validity_rows(batch, horizon), [batch, horizon + 1]), device)
}

fn validity_rows(batch: usize, horizon: usize) -> Vec<bool> {
    (0..batch).flat_map(|row| (0..=horizon).map(move |n| row != 0 || n <= horizon / 2)).collect()
}

/// Algorithm 3 targets for the bench's batch, kept on the host so that each part of a
/// step takes its rows: priorities that rise to a peak prefix and fall after it, half the
/// rows labelled STOP (STOP ranked first there, last elsewhere), and unequal weights.
struct BenchTargets {
    candidates: usize,
    rho: Vec<i64>,
    valid: Vec<bool>,
    y_stop: Vec<f32>,
    w_rank: Vec<f32>,
    w_stop: Vec<f32>,
}

impl BenchTargets {
    fn new(batch: usize, horizon: usize) -> Self {
        let candidates = horizon + 1;
        let mut rho = Vec::with_capacity(batch * candidates);
        for row in 0..batch {
            let stop = row % 2 == 1;
            let peak = 1 + (7 * row) % horizon;
            rho.push(if stop { horizon as i64 } else { 0 });
            rho.extend((1..=horizon).map(|n| (horizon - n.abs_diff(peak)) as i64 / 4));
        }
        Self {
            candidates,
            rho,
            valid: validity_rows(batch, horizon),
            y_stop: (0..batch).map(|row| (row % 2) as f32).collect(),
            w_rank: (0..batch).map(|row| 1.0 + 0.5 * (row % 3) as f32).collect(),
            w_stop: (0..batch).map(|row| if row % 2 == 1 { 3.0 } else { 1.0 }).collect(),
        }
    }

    /// The targets of `rows`.
    fn tensors(&self, rows: std::ops::Range<usize>, device: &Device) -> SelectorTargets {
        let (b, c) = (rows.len(), self.candidates);
        let cells = rows.start * c..rows.end * c;
        let row_values =
            |values: &[f32]| Tensor::from_data(TensorData::new(values[rows.clone()].to_vec(), [b]), device);
        SelectorTargets {
            rho: Tensor::from_data(TensorData::new(self.rho[cells.clone()].to_vec(), [b, c]), device),
            valid: Tensor::from_data(TensorData::new(self.valid[cells].to_vec(), [b, c]), device),
            y_stop: row_values(&self.y_stop),
            w_rank: row_values(&self.w_rank),
            w_stop: row_values(&self.w_stop),
        }
    }
}

#[derive(Debug, Deserialize)]
struct ScorerReference {
    samples_per_s: f64,
    step_s: f64,
    params: usize,
    torch: String,
    threads: usize,
}

pub fn scorer(args: ScorerBench) -> anyhow::Result<()> {
    let preset = load_preset(&args.preset)?;
    let config = preset.selector_config().scorer;
    let device = args.device.device()?.autodiff();
    let mut model = config.init(&device);
    let mut optimizer = adamw(0.01);
    let b = args.batch;
    let anchor = uniform([b, config.d_context], 1, &device);
    let hidden = uniform([b, config.d_context], 2, &device);
    let actions = uniform([b, config.horizon, config.action_dim], 3, &device);
    let valid = validity(b, config.horizon, &device);
    println!(
        "scorer ({} preset): {} parameters, {} layers, d_r {}, FF {}, {} tokens per decision, batch {b}, device {}, {} threads",
        preset.name,
        model.num_params(),
        config.num_layers,
        config.d_model,
        config.d_ff,
        config.horizon + 3,
        args.device,
        rayon::current_num_threads()
    );
    let parts = micro_batch::parts(args.parts, args.device, b);
    // Forward (with the loss) and backward, then the optimizer step, timed apart.
    let mut phases = [0.0f64; 2];
    let mut step = |phases: &mut [f64; 2]| -> anyhow::Result<()> {
        let t0 = Instant::now();
        let grads = micro_batch::gradients(&model, b, parts, 1.0, |model, range| {
            let rows = range.len();
            let scores = model.forward(
                anchor.clone().narrow(0, range.start, rows),
                hidden.clone().narrow(0, range.start, rows),
                actions.clone().narrow(0, range.start, rows),
                valid.clone().narrow(0, range.start, rows),
            );
            Ok::<_, anyhow::Error>(StepLoss { total: scores.square().mean(), parts: Vec::new() })
        })?
        .grads;
        device.sync().context("device sync")?;
        let t1 = Instant::now();
        model = optimizer.step(1e-4, model.clone(), grads);
        device.sync().context("device sync")?;
        for (phase, (from, to)) in phases.iter_mut().zip([(t0, t1), (t1, Instant::now())]) {
            *phase += (to - from).as_secs_f64();
        }
        Ok(())
    };
    for _ in 0..args.warmup {
        step(&mut [0.0; 2])?;
    }
    let start = Instant::now();
    for _ in 0..args.steps {
        step(&mut phases)?;
    }
    let step_s = start.elapsed().as_secs_f64() / args.steps as f64;
    let rate = b as f64 / step_s;
    println!(
        "burn {} (the batch in {parts} parts at once): {rate:.1} samples/s ({:.3} s per forward + backward + AdamW step)",
        args.device, step_s
    );
    let [passes, update] = phases.map(|p| p / args.steps as f64);
    println!("  forward + backward {passes:.3} s, AdamW {update:.3} s");

    let script_args: Vec<String> = [
        ("--batch", b),
        ("--steps", args.steps),
        ("--warmup", args.warmup),
        ("--d-context", config.d_context),
        ("--d-model", config.d_model),
        ("--layers", config.num_layers),
        ("--heads", config.num_heads),
        ("--d-ff", config.d_ff),
        ("--horizon", config.horizon),
        ("--action-dim", config.action_dim),
        ("--threads", rayon::current_num_threads()),
    ]
    .iter()
    .flat_map(|(flag, value)| [flag.to_string(), value.to_string()])
    .collect();
    if let Some(reference) = run_reference::<ScorerReference>(
        &with_torch_python(&args.reference),
        "scripts/bench_reference.py",
        &script_args,
        "scripts/setup-torch.sh",
    ) {
        anyhow::ensure!(
            reference.params == model.num_params(),
            "the PyTorch reference has {} parameters, burn's scorer {}: the two models differ",
            reference.params,
            model.num_params()
        );
        println!(
            "PyTorch {} eager ({} threads): {:.1} samples/s ({:.3} s per step)",
            reference.torch, reference.threads, reference.samples_per_s, reference.step_s
        );
        println!("ratio burn / PyTorch: {:.2}×", rate / reference.samples_per_s);
    }
    Ok(())
}

/// `args` with `.venv-torch/bin/python` as the interpreter where none is named and
/// `scripts/setup-torch.sh` has made it.
fn with_torch_python(args: &ReferenceArgs) -> ReferenceArgs {
    let venv = repo_file(".venv-torch/bin/python");
    let python = args.python.clone().or_else(|| venv.exists().then_some(venv));
    ReferenceArgs { python, no_reference: args.no_reference }
}

#[derive(Debug, Deserialize)]
struct SelectorReference {
    samples_per_s: f64,
    step_s: f64,
    params: usize,
    trainable: usize,
    torch: String,
    threads: usize,
    /// The first step's loss on the weights and batch it was given, before any update.
    loss: Option<f64>,
}

/// Largest relative gap allowed between burn's and PyTorch's first-step loss. The same graph
/// in f32 lands within about 1e-7 (relative) of its f64 value, so two f32 implementations that
/// only sum in different orders agree far below this; the smallest slips measured on the mini
/// selector (a LayerNorm epsilon of 1e-6 for 1e-5, the tanh GELU in a head, `align_corners`
/// off) move the loss by 1.5e-4 to 2e-3.
const LOSS_TOLERANCE: f64 = 1e-4;

/// The reference's shape flags, every one from `config` so the two models cannot drift.
fn selector_shape_args(config: &SelectorConfig) -> Vec<(&'static str, String)> {
    let vision = &config.vision;
    let backbone = &config.context.backbone;
    vec![
        ("--cameras", config.cameras.to_string()),
        ("--image-size", vision.image_size.to_string()),
        ("--patch-size", vision.patch_size.to_string()),
        ("--vision-width", vision.hidden_size.to_string()),
        ("--vision-ff", vision.intermediate_size.to_string()),
        ("--vision-layers", vision.num_hidden_layers.to_string()),
        ("--vision-heads", vision.num_attention_heads.to_string()),
        ("--vision-eps", vision.layer_norm_eps.to_string()),
        ("--vocab", backbone.vocab_size.to_string()),
        ("--width", backbone.hidden_size.to_string()),
        ("--ff", backbone.intermediate_size.to_string()),
        ("--heads", backbone.num_attention_heads.to_string()),
        ("--kv-heads", backbone.num_key_value_heads.to_string()),
        ("--head-dim", backbone.head_dim.to_string()),
        ("--rms-eps", backbone.rms_norm_eps.to_string()),
        ("--rope-theta", backbone.rope_theta.to_string()),
        ("--context-layers", config.context.layers.to_string()),
        ("--state-dim", config.context.state_dim.to_string()),
        ("--lora-rank", config.lora.rank.to_string()),
        ("--lora-alpha", config.lora.alpha.to_string()),
        ("--anchor-hidden", config.anchor.d_hidden.to_string()),
        ("--anchor-heads", config.anchor.num_heads.to_string()),
        ("--tokens", config.pruning.tokens.to_string()),
        ("--queries", config.pruning.queries.to_string()),
        ("--coord-width", config.pruning.width.to_string()),
        ("--coord-heads", config.pruning.num_heads.to_string()),
        ("--scorer-width", config.scorer.d_model.to_string()),
        ("--scorer-layers", config.scorer.num_layers.to_string()),
        ("--scorer-heads", config.scorer.num_heads.to_string()),
        ("--scorer-ff", config.scorer.d_ff.to_string()),
        ("--scorer-eps", config.scorer.layer_norm_eps.to_string()),
        ("--horizon", config.scorer.horizon.to_string()),
        ("--action-dim", config.scorer.action_dim.to_string()),
    ]
}

/// Writes one batch under the names `scripts/bench_selector_reference.py --inputs` reads.
fn write_batch(
    path: &Path,
    decisions: &Decisions,
    pool: &Tensor<3>,
    pool_lengths: &[usize],
    targets: &BenchTargets,
) -> anyhow::Result<()> {
    use safetensors::Dtype;
    let floats = |data: TensorData| -> anyhow::Result<Vec<u8>> {
        let values = data
            .convert::<f32>()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("reading the batch: {e}"))?;
        Ok(values.into_iter().flat_map(f32::to_le_bytes).collect())
    };
    let integers = |data: TensorData| -> anyhow::Result<Vec<i64>> {
        data.convert::<i64>().try_to_vec::<i64>().map_err(|e| anyhow::anyhow!("reading the batch: {e}"))
    };
    let counts =
        |values: &[usize]| -> Vec<u8> { values.iter().flat_map(|&v| (v as i64).to_le_bytes()).collect() };
    let rows = |values: &[f32]| -> Vec<u8> { values.iter().flat_map(|v| v.to_le_bytes()).collect() };
    let b = pool_lengths.len();
    let ids = integers(decisions.commands.ids.to_data())?;
    // Through integers: GPU backends store booleans as integers, flex natively.
    let valid: Vec<u8> =
        integers(decisions.valid.clone().int().to_data())?.into_iter().map(|v| u8::from(v != 0)).collect();
    let tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        ("images", Dtype::F32, decisions.images.dims().to_vec(), floats(decisions.images.to_data())?),
        ("state", Dtype::F32, decisions.state.dims().to_vec(), floats(decisions.state.to_data())?),
        (
            "command_ids",
            Dtype::I64,
            decisions.commands.ids.dims().to_vec(),
            ids.into_iter().flat_map(i64::to_le_bytes).collect(),
        ),
        ("command_lengths", Dtype::I64, vec![b], counts(&decisions.commands.lengths)),
        ("actions", Dtype::F32, decisions.actions.dims().to_vec(), floats(decisions.actions.to_data())?),
        ("valid", Dtype::BOOL, decisions.valid.dims().to_vec(), valid),
        ("pool", Dtype::F32, pool.dims().to_vec(), floats(pool.to_data())?),
        ("pool_lengths", Dtype::I64, vec![b], counts(pool_lengths)),
        (
            "rho",
            Dtype::I64,
            vec![b, targets.candidates],
            targets.rho.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        ("y_stop", Dtype::F32, vec![b], rows(&targets.y_stop)),
        ("w_rank", Dtype::F32, vec![b], rows(&targets.w_rank)),
        ("w_stop", Dtype::F32, vec![b], rows(&targets.w_stop)),
    ];
    let views = tensors
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes)
                .map(|view| (name.to_string(), view))
        })
        .collect::<Result<Vec<_>, _>>()
        .context("laying out the batch")?;
    safetensors::serialize_to_file(views, None, path).with_context(|| format!("writing {}", path.display()))
}

/// The bench's `train.selector.vision`: the flag, else the preset file's run config.
fn selector_vision(args: &SelectorBench) -> anyhow::Result<SelectorVision> {
    if let Some(choice) = args.vision {
        return Ok(match choice {
            VisionChoice::Frozen => SelectorVision::Frozen,
            VisionChoice::Trained => SelectorVision::Trained,
        });
    }
    let path = preset_path(&args.preset);
    let run = RunConfig::load(&path, &[]).with_context(|| {
        format!("{} holds no run config to take `train.selector.vision` from; give --vision", path.display())
    })?;
    Ok(run.train.selector.vision)
}

pub fn selector(args: SelectorBench) -> anyhow::Result<()> {
    let preset = load_preset(&args.preset)?;
    let config = preset.selector_config();
    let vision = selector_vision(&args)?;
    let device = args.device.device()?.autodiff();
    let lora = config.lora.clone();
    let mut model = config.init(&device).with_lora(&lora);
    if vision == SelectorVision::Trained {
        model.vision = model.vision.set_require_grad(true);
    }
    let mut optimizer = adamw(0.01);
    let (b, h) = (args.batch, config.horizon());
    let d = config.context.backbone.hidden_size;
    let image = config.vision.image_size;
    // A batch of `b` decisions and the planner states their anchors are pooled from.
    let input = |b: usize, seed: u64, device: &Device| {
        let commands: Vec<Vec<u32>> =
            (0..b).map(|i| (0..4 + i % 3).map(|t| 4 + t as u32).collect()).collect();
        let decisions = Decisions {
            images: uniform([b, config.cameras, 3, image, image], seed, device),
            state: uniform([b, config.context.state_dim], seed + 1, device),
            commands: Commands::from_ids(&commands, 0, device),
            actions: uniform([b, h, config.scorer.action_dim], seed + 3, device),
            valid: validity(b, h, device),
        };
        (decisions, uniform([b, 3, d], seed + 2, device))
    };
    println!(
        "selector ({} preset): {} parameters ({} trainable, vision tower {}), {} cameras of {image}², K {}, ℓ_m {}, device {}, {} threads",
        preset.name,
        model.num_params(),
        trainable_params(&model),
        if vision == SelectorVision::Trained { "trained" } else { "frozen" },
        config.cameras,
        config.pruning.tokens,
        config.context.layers,
        args.device,
        rayon::current_num_threads()
    );
    let (decisions, pool) = input(b, 10, &device);
    let lengths: Vec<usize> = (0..b).map(|i| 1 + i % 3).collect();
    let targets = BenchTargets::new(b, h);
    let trainable = trainable_params(&model);
    // The reference is handed these exact weights and this batch, before any update, so
    // that it can show it computes the same loss before its time is compared.
    let parity = if args.reference.no_reference {
        None
    } else {
        let dir = tempfile::tempdir().context("creating a folder for the reference's weights and batch")?;
        let weights = dir.path().join("selector.safetensors");
        let batch = dir.path().join("batch.safetensors");
        save_module(&model, &weights).with_context(|| format!("writing {}", weights.display()))?;
        write_batch(&batch, &decisions, &pool, &lengths, &targets)?;
        Some((dir, weights, batch))
    };
    let parts = micro_batch::parts(args.parts, args.device, b);
    let mut step = || -> anyhow::Result<f64> {
        let gradients = micro_batch::gradients(&model, b, parts, 1.0, |model, range| {
            let anchor =
                model.anchor(pool.clone().narrow(0, range.start, range.len()), &lengths[range.clone()]);
            let scores = model.forward(decisions.slice(range.clone()).input(&anchor)).scores;
            let loss = selector_loss(scores, &targets.tensors(range, &device), 1.0);
            Ok::<_, anyhow::Error>(StepLoss { total: loss.total, parts: Vec::new() })
        })?;
        model = optimizer.step(1e-4, model.clone(), gradients.grads);
        device.sync().context("device sync")?;
        Ok(gradients.loss)
    };
    let first_loss = step()?;
    let start = Instant::now();
    for _ in 0..args.steps {
        step()?;
    }
    let step_s = start.elapsed().as_secs_f64() / args.steps as f64;
    let rate = b as f64 / step_s;
    println!(
        "training step (batch {b} in {parts} parts at once): {rate:.1} samples/s ({step_s:.3} s per step)"
    );

    if let Some((_dir, weights, batch)) = &parity {
        let script_args: Vec<String> = [
            ("--batch", b.to_string()),
            ("--steps", args.steps.to_string()),
            // One untimed step, as above.
            ("--warmup", "1".to_string()),
            ("--threads", rayon::current_num_threads().to_string()),
            ("--weights", weights.display().to_string()),
            ("--inputs", batch.display().to_string()),
            ("--parts", parts.to_string()),
            ("--vision", if vision == SelectorVision::Trained { "trained" } else { "frozen" }.to_string()),
        ]
        .into_iter()
        .chain(selector_shape_args(&config))
        .flat_map(|(flag, value)| [flag.to_string(), value])
        .collect();
        if let Some(reference) = run_reference::<SelectorReference>(
            &with_torch_python(&args.reference),
            "scripts/bench_selector_reference.py",
            &script_args,
            "scripts/setup-torch.sh",
        ) {
            anyhow::ensure!(
                reference.params == model.num_params() && reference.trainable == trainable,
                "the PyTorch reference has {} parameters ({} trainable), burn's selector {} ({trainable}): the two models differ",
                reference.params,
                reference.trainable,
                model.num_params()
            );
            let torch_loss =
                reference.loss.context("the PyTorch reference reported no loss for the shared batch")?;
            let gap = (first_loss - torch_loss).abs();
            println!(
                "first-step loss on the same weights and batch: burn {first_loss:.7}, PyTorch {torch_loss:.7} (relative gap {:.1e})",
                gap / first_loss.abs().max(torch_loss.abs())
            );
            anyhow::ensure!(
                gap <= LOSS_TOLERANCE * first_loss.abs().max(torch_loss.abs()),
                "burn and the PyTorch reference disagree on the first-step loss ({first_loss} against {torch_loss}, more than {LOSS_TOLERANCE} relative): the two models differ"
            );
            println!(
                "PyTorch {} eager ({} threads): {:.1} samples/s ({:.3} s per step)",
                reference.torch, reference.threads, reference.samples_per_s, reference.step_s
            );
            println!("ratio burn / PyTorch: {:.2}×", rate / reference.samples_per_s);
        }
    }

    // One closed-loop decision: images through the frozen tower, pruning, the shallow
    // pass and the scorer, with the subtask's anchor already cached.
    let inference = model.valid();
    let plain = inference.devices().into_iter().next().unwrap_or_else(|| device.clone());
    let (decisions, pool) = input(1, 20, &plain);
    let anchor = inference.anchor(pool, &[2]);
    let decide = || -> anyhow::Result<()> {
        let scores = inference.forward(decisions.input(&anchor)).scores;
        let _ = sparkvla_model::decide_batch(&scores, &decisions.valid);
        Ok(())
    };
    decide()?;
    let mut latencies = Vec::with_capacity(args.decisions);
    for _ in 0..args.decisions {
        let start = Instant::now();
        decide()?;
        latencies.push(start.elapsed().as_secs_f64() * 1e3);
    }
    latencies.sort_by(f64::total_cmp);
    let median = latencies[latencies.len() / 2];
    let p90 = latencies[(latencies.len() * 9 / 10).min(latencies.len() - 1)];
    println!(
        "one decision (batch 1, anchor cached): median {median:.2} ms, p90 {p90:.2} ms — target ≤ 20 ms"
    );

    // Two clients of a policy server: one batch-2 pass for both (batching across
    // connections) against a batch-1 pass per client on its own thread and model copy (what
    // `sparkvla serve --workers 2` does).
    let (decisions, pool) = input(2, 30, &plain);
    let anchor = inference.anchor(pool, &[2, 1]);
    let _ = inference.forward(decisions.input(&anchor)).scores.into_data();
    let start = Instant::now();
    for _ in 0..args.decisions {
        let _ = inference.forward(decisions.input(&anchor)).scores.into_data();
    }
    let batched = 2.0 * args.decisions as f64 / start.elapsed().as_secs_f64();
    let copies = [inference.clone(), inference.clone()];
    let start = Instant::now();
    std::thread::scope(|scope| {
        for model in &copies {
            let plain = plain.clone();
            scope.spawn(move || {
                let (decisions, pool) = input(1, 40, &plain);
                let anchor = model.anchor(pool, &[2]);
                for _ in 0..args.decisions {
                    let _ = model.forward(decisions.input(&anchor)).scores.into_data();
                }
            });
        }
    });
    let threaded = 2.0 * args.decisions as f64 / start.elapsed().as_secs_f64();
    println!(
        "two clients: one batch-2 pass {batched:.1} decisions/s, a batch-1 pass each on two threads {threaded:.1} decisions/s ({:.2}× from batching across connections)",
        batched / threaded
    );
    Ok(())
}

/// A fixed batch of decisions, everything but the anchor: the selector's input again for
/// each timed pass.
struct Decisions {
    images: Tensor<5>,
    state: Tensor<2>,
    commands: Commands,
    actions: Tensor<3>,
    valid: Tensor<2, Bool>,
}

impl Decisions {
    /// The decisions of `rows`.
    fn slice(&self, rows: std::ops::Range<usize>) -> Self {
        let (start, len) = (rows.start, rows.len());
        Self {
            images: self.images.clone().narrow(0, start, len),
            state: self.state.clone().narrow(0, start, len),
            commands: Commands {
                ids: self.commands.ids.clone().narrow(0, start, len),
                lengths: self.commands.lengths[rows].to_vec(),
            },
            actions: self.actions.clone().narrow(0, start, len),
            valid: self.valid.clone().narrow(0, start, len),
        }
    }

    fn input(&self, anchor: &Tensor<2>) -> SelectorInput {
        SelectorInput {
            images: self.images.clone(),
            state: self.state.clone(),
            commands: self.commands.clone(),
            anchor: anchor.clone(),
            actions: self.actions.clone(),
            valid: self.valid.clone(),
            environment: None,
        }
    }
}

fn trainable_params<M: Module>(module: &M) -> usize {
    struct Count(usize);
    impl burn::module::ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            if param.is_require_grad() {
                self.0 += param.val().shape().num_elements();
            }
        }
    }
    let mut count = Count(0);
    module.visit(&mut count);
    count.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_batch_keeps_every_input_under_its_name_type_and_shape() {
        let device = DeviceKind::Flex.device().unwrap();
        let decisions = Decisions {
            images: uniform([2, 2, 3, 4, 4], 1, &device),
            state: uniform([2, 8], 2, &device),
            commands: Commands::from_ids(&[vec![4, 5, 6], vec![7]], 0, &device),
            actions: uniform([2, 3, 7], 3, &device),
            valid: validity(2, 3, &device),
        };
        let pool = uniform([2, 3, 5], 4, &device);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("batch.safetensors");
        write_batch(&path, &decisions, &pool, &[1, 3], &BenchTargets::new(2, 3)).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let tensor = |name: &str| file.tensor(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        let int64 = |name: &str| -> Vec<i64> {
            tensor(name).data().chunks(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect()
        };
        use safetensors::Dtype;
        for (name, dtype, shape) in [
            ("images", Dtype::F32, vec![2, 2, 3, 4, 4]),
            ("state", Dtype::F32, vec![2, 8]),
            ("command_ids", Dtype::I64, vec![2, 3]),
            ("command_lengths", Dtype::I64, vec![2]),
            ("actions", Dtype::F32, vec![2, 3, 7]),
            ("valid", Dtype::BOOL, vec![2, 4]),
            ("pool", Dtype::F32, vec![2, 3, 5]),
            ("pool_lengths", Dtype::I64, vec![2]),
            ("rho", Dtype::I64, vec![2, 4]),
            ("y_stop", Dtype::F32, vec![2]),
            ("w_rank", Dtype::F32, vec![2]),
            ("w_stop", Dtype::F32, vec![2]),
        ] {
            assert_eq!((tensor(name).dtype(), tensor(name).shape().to_vec()), (dtype, shape), "{name}");
        }
        assert_eq!(file.len(), 12);
        // At H = 3 every prefix's priority rounds to 0; row 1 stops (STOP first), row 0 does not.
        assert_eq!(int64("rho"), [0, 0, 0, 0, 3, 0, 0, 0]);
        assert_eq!(int64("command_ids")[..4], [4, 5, 6, 7]);
        assert_eq!((int64("command_lengths"), int64("pool_lengths")), (vec![3, 1], vec![1, 3]));
        // The first row runs past its episode end half-way (n ≤ 1 of H = 3).
        assert_eq!(tensor("valid").data(), [1, 1, 0, 0, 1, 1, 1, 1]);
        let first = f32::from_le_bytes(tensor("state").data()[..4].try_into().unwrap());
        assert_eq!(first, decisions.state.to_data().try_to_vec::<f32>().unwrap()[0]);
    }

    #[test]
    fn the_bench_targets_rank_prefixes_and_stop_so_that_both_terms_of_the_loss_count() {
        let (b, h) = (4, 50);
        let targets = BenchTargets::new(b, h);
        let device = DeviceKind::Flex.device().unwrap();
        for row in 0..b {
            let rho = &targets.rho[row * (h + 1)..(row + 1) * (h + 1)];
            let (stop, prefixes) = (rho[0], &rho[1..]);
            let (low, high) = (*prefixes.iter().min().unwrap(), *prefixes.iter().max().unwrap());
            assert!(low < high, "row {row}: prefixes of equal priority make no pairs");
            assert_eq!(
                stop > high,
                targets.y_stop[row] == 1.0,
                "row {row}: STOP first exactly where it is the label"
            );
        }
        let scores = uniform([b, h + 1], 5, &device);
        let loss = selector_loss(scores, &targets.tensors(0..b, &device), 1.0);
        let value = |t: Tensor<1>| t.into_scalar::<f32>();
        assert!(value(loss.rank) > 0.1 && value(loss.stop) > 0.1);
        let tail = targets.tensors(2..4, &device);
        assert_eq!(tail.y_stop.into_data().try_to_vec::<f32>().unwrap(), [0.0, 1.0]);
        assert_eq!(tail.rho.dims(), [2, h + 1]);
    }
}
