//! `sparkvla bench rollout`: the suite's control rate with both cameras rendered, against
//! the same episodes without rendering, and the selector's decision rate.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;
use sparkvla_eval::closed_loop::{Baseline, PlannerChoice, Policy, run_episode};
use sparkvla_eval::condition::Condition;
use sparkvla_eval::config::SuiteConfig;
use sparkvla_eval::policy::TrainedModels;
use sparkvla_eval::results::EpisodeKey;
use sparkvla_eval::sim::{SOFTWARE_RASTERIZER_THREADS, Sim};
use sparkvla_eval::skill;
use sparkvla_eval::task::Split;
use sparkvla_model::device::DeviceKind;
use sparkvla_model::selector::AnchorCache;

/// `sparkvla bench rollout`.
#[derive(Debug, Args)]
pub struct RolloutBench {
    /// Episodes (ideal cases) to time.
    #[arg(long, default_value_t = 6)]
    episodes: usize,
    /// Camera image side.
    #[arg(long, default_value_t = 64)]
    image_size: u32,
    /// A policy bundle, to time decisions too.
    #[arg(long, conflicts_with = "checkpoint")]
    policy: Option<PathBuf>,
    /// A selector checkpoint (or its phase or run directory): the policy bundle inside it.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// Decisions to time.
    #[arg(long, default_value_t = 50)]
    decisions: usize,
    /// Device of the selector.
    #[arg(long, default_value = "flex")]
    device: DeviceKind,
}

/// Runs the benchmark.
pub fn rollout(args: RolloutBench) -> anyhow::Result<()> {
    let config = SuiteConfig::default();
    let policy =
        Policy { baseline: Baseline::Expert, planner: PlannerChoice::Oracle, models: None, horizon: 50 };
    let keys: Vec<EpisodeKey> = (0..args.episodes)
        .map(|case| EpisodeKey { condition: Condition::Ideal, case, rollout: 0, split: Split::Test })
        .collect();

    // The reference: the same expert episodes, physics and control only.
    let mut bare = Sim::new(args.image_size, false)?;
    let start = Instant::now();
    let mut bare_steps = 0usize;
    for key in &keys {
        let task = key.condition.task(key.split, key.case);
        bare.reset(&task.layout);
        for subtask in &task.subtasks {
            for _ in 0..config.steps_per_subtask {
                let world = bare.world();
                if subtask.done(&world) {
                    break;
                }
                bare.step(&skill::act(subtask, &world));
                bare_steps += 1;
            }
        }
    }
    let bare_rate = bare_steps as f64 / start.elapsed().as_secs_f64();

    // The closed loop: two cameras rendered and a chunk proposed at every step.
    let mut sim = Sim::new(args.image_size, true)?;
    let start = Instant::now();
    let mut steps = 0usize;
    for key in &keys {
        steps += run_episode(&mut sim, &policy, key, &config, false)?.steps;
    }
    let rate = steps as f64 / start.elapsed().as_secs_f64();
    // The rasterizer's threads decide the rendered rate on a machine without a GPU.
    let rasterizer = std::env::var(SOFTWARE_RASTERIZER_THREADS)
        .map_or_else(|_| "Mesa's default".to_owned(), |v| format!("{SOFTWARE_RASTERIZER_THREADS}={v}"));
    println!(
        "rollout ({} ideal episodes, {}² agent-view + wrist images, 1 thread, {rasterizer}): {rate:.0} control \
         steps/s rendered, {bare_rate:.0} without rendering (ratio {:.2}) — target ≥ 200 steps/s",
        args.episodes,
        args.image_size,
        rate / bare_rate
    );

    if let Some(policy) = super::eval_sim::policy_of(args.policy.as_deref(), args.checkpoint.as_deref())? {
        let models = TrainedModels::load(&policy, &args.device.device()?)?;
        let mut sim = Sim::new(models.image_size(), true)?;
        let task = Condition::Ideal.task(Split::Test, 0);
        sim.reset(&task.layout);
        let observation = sim.observe()?;
        let command = task.subtasks[0].command();
        let mut anchors = AnchorCache::default();
        let (_, anchor) =
            models.begin_subtask(&mut anchors, &observation, &task.instruction, &[], Some(&command))?;
        let chunk = vec![[0.0f32; 7]; models.horizon()];
        models.scores(&observation, &command, anchor.as_ref(), &chunk)?;
        let start = Instant::now();
        for _ in 0..args.decisions {
            models.scores(&observation, &command, anchor.as_ref(), &chunk)?;
        }
        let per_second = args.decisions as f64 / start.elapsed().as_secs_f64();
        let plan_start = Instant::now();
        models.begin_subtask(&mut AnchorCache::default(), &observation, &task.instruction, &[], None)?;
        println!(
            "selector decisions ({}, step {}): {per_second:.1} decisions/s ({:.1} ms each); one planner command {:.0} ms",
            args.device,
            models.step,
            1000.0 / per_second,
            plan_start.elapsed().as_secs_f64() * 1000.0
        );
    }
    Ok(())
}
