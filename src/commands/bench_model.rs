//! `sparkvla bench scorer|selector`: training-step throughput of the scoring head
//! (against the PyTorch eager reference `scripts/bench_reference.py`, run as a child
//! process with the same shapes and threads) and of the whole mini selector, and
//! the latency of one closed-loop decision.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use clap::Args;
use serde::Deserialize;
use sparkvla_model::context::Commands;
use sparkvla_model::device::DeviceKind;
use sparkvla_model::{ModelPreset, SelectorInput};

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
}

fn load_preset(name: &str) -> anyhow::Result<ModelPreset> {
    let path = match name {
        "mini" | "paper" => repo_file(&format!("configs/{name}.toml")),
        other => PathBuf::from(other),
    };
    Ok(ModelPreset::from_file(&path)?)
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
    let valid = (0..batch).flat_map(|row| (0..=horizon).map(move |n| row != 0 || n <= horizon / 2)).collect();
    Tensor::from_data(TensorData::new(valid, [batch, horizon + 1]), device)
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
    let mut optimizer = AdamWConfig::new().with_epsilon(1e-8).with_weight_decay(0.01).init();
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
    // Forward (with the loss), backward and the optimizer step, timed apart.
    let mut phases = [0.0f64; 3];
    let mut step = |phases: &mut [f64; 3]| -> anyhow::Result<()> {
        let t0 = Instant::now();
        let scores = model.forward(anchor.clone(), hidden.clone(), actions.clone(), valid.clone());
        let loss = scores.square().mean();
        device.sync().context("device sync")?;
        let t1 = Instant::now();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        device.sync().context("device sync")?;
        let t2 = Instant::now();
        model = optimizer.step(1e-4, model.clone(), grads);
        device.sync().context("device sync")?;
        for (phase, (from, to)) in phases.iter_mut().zip([(t0, t1), (t1, t2), (t2, Instant::now())]) {
            *phase += (to - from).as_secs_f64();
        }
        Ok(())
    };
    for _ in 0..args.warmup {
        step(&mut [0.0; 3])?;
    }
    let start = Instant::now();
    for _ in 0..args.steps {
        step(&mut phases)?;
    }
    let step_s = start.elapsed().as_secs_f64() / args.steps as f64;
    let rate = b as f64 / step_s;
    println!(
        "burn {}: {rate:.1} samples/s ({:.3} s per forward + backward + AdamW step)",
        args.device, step_s
    );
    let [forward, backward, update] = phases.map(|p| p / args.steps as f64);
    println!("  forward {forward:.3} s, backward {backward:.3} s, AdamW {update:.3} s");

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
    let torch_python =
        ReferenceArgs { python: args.reference.python.clone().or_else(torch_python), ..args.reference };
    if let Some(reference) = run_reference::<ScorerReference>(
        &torch_python,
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

/// The interpreter of `scripts/setup-torch.sh`'s environment, when it exists.
fn torch_python() -> Option<PathBuf> {
    let python = repo_file(".venv-torch/bin/python");
    python.exists().then_some(python)
}

pub fn selector(args: SelectorBench) -> anyhow::Result<()> {
    let preset = load_preset(&args.preset)?;
    let config = preset.selector_config();
    let device = args.device.device()?.autodiff();
    let lora = config.lora.clone();
    let mut model = config.init(&device).with_lora(&lora);
    let mut optimizer = AdamWConfig::new().with_epsilon(1e-8).with_weight_decay(0.01).init();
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
        "selector ({} preset): {} parameters ({} trainable), {} cameras of {image}², K {}, ℓ_m {}, device {}, {} threads",
        preset.name,
        model.num_params(),
        trainable_params(&model),
        config.cameras,
        config.pruning.tokens,
        config.context.layers,
        args.device,
        rayon::current_num_threads()
    );
    let (decisions, pool) = input(b, 10, &device);
    let lengths: Vec<usize> = (0..b).map(|i| 1 + i % 3).collect();
    let mut step = || -> anyhow::Result<()> {
        let anchor = model.anchor(pool.clone(), &lengths);
        let loss = model.forward(decisions.input(&anchor)).scores.square().mean();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optimizer.step(1e-4, model.clone(), grads);
        device.sync().context("device sync")?;
        Ok(())
    };
    step()?;
    let start = Instant::now();
    for _ in 0..args.steps {
        step()?;
    }
    let step_s = start.elapsed().as_secs_f64() / args.steps as f64;
    println!("training step (batch {b}): {:.1} samples/s ({step_s:.3} s per step)", b as f64 / step_s);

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
