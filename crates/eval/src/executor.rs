//! Executors: the chunk proposers the selector chooses prefixes of.
//!
//! [`ScriptedExecutor`] stands in for a VLA executor. It understands the suite's commands,
//! plans the next `H` actions open loop from what it perceives now (object positions with
//! perception noise; nothing inside a closed drawer), and its actions drift from the plan by
//! a per-chunk bias plus a random walk. So a long prefix ends far from where the plan
//! thought, an object moved after the observation is missed until the next one, it never
//! says that a subtask is done, and it keeps acting after the goal is reached.

use crate::rng::Rng;
use crate::sim::{ACTION_DIM, Grip, Observation, World};
use crate::skill;
use crate::task::{self, Subtask};
use serde::{Deserialize, Serialize};

/// A chunk proposer conditioned on the current command.
pub trait Executor: Send {
    /// The next `horizon` actions for `command`, from the observation (images, state) and
    /// the simulator state at the same instant (which a scripted executor reads as its
    /// perception; a learned one may ignore it).
    fn propose(
        &mut self,
        command: &str,
        observation: &Observation,
        world: &World,
        horizon: usize,
    ) -> Vec<[f32; ACTION_DIM]>;
}

/// Noise of the scripted executor, in action units (1 = one full step) and metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExecutorNoise {
    /// Standard deviation of each perceived object coordinate (m).
    pub perception: f64,
    /// Standard deviation of the constant per-chunk offset added to Δxyz.
    pub bias: f64,
    /// Standard deviation of the per-step increment of a random walk added to Δxyz.
    pub walk: f64,
}

impl ExecutorNoise {
    /// No noise: the executor is the scripted expert replanned at every chunk.
    pub const NONE: Self = Self { perception: 0.0, bias: 0.0, walk: 0.0 };
}

/// The suite's scripted executor.
#[derive(Clone, Debug)]
pub struct ScriptedExecutor {
    noise: ExecutorNoise,
    rng: Rng,
}

impl ScriptedExecutor {
    /// An executor with `noise`, its draws seeded by `seed`.
    pub fn new(noise: ExecutorNoise, seed: u64) -> Self {
        Self { noise, rng: Rng::new(seed) }
    }

    fn perceive(&mut self, world: &World) -> World {
        let mut belief = world.clone();
        for (i, object) in belief.objects.iter_mut().enumerate() {
            if world.held == Some(Grip::Object(i)) {
                continue;
            }
            for v in object.iter_mut().take(2) {
                *v += self.noise.perception * self.rng.normal();
            }
        }
        belief
    }

    fn hover(world: &World, horizon: usize) -> Vec<[f32; ACTION_DIM]> {
        vec![hold(world); horizon]
    }
}

/// The action that keeps the hand where it is and the gripper as it is.
pub fn hold(world: &World) -> [f32; ACTION_DIM] {
    let mut still = [0.0; ACTION_DIM];
    still[6] = if world.closed { 1.0 } else { -1.0 };
    still
}

impl Executor for ScriptedExecutor {
    fn propose(
        &mut self,
        command: &str,
        _observation: &Observation,
        world: &World,
        horizon: usize,
    ) -> Vec<[f32; ACTION_DIM]> {
        // A command it does not understand, or an object it cannot see: it holds still.
        let Some(subtask) = Subtask::parse(command) else { return Self::hover(world, horizon) };
        if subtask.related_object().is_some_and(|o| task::is_hidden(world, o)) {
            return Self::hover(world, horizon);
        }
        let mut belief = self.perceive(world);
        let bias: [f64; 3] = std::array::from_fn(|_| self.noise.bias * self.rng.normal());
        let mut walk = [0.0f64; 3];
        let mut chunk = Vec::with_capacity(horizon);
        for _ in 0..horizon {
            let planned = skill::act(&subtask, &belief);
            belief = skill::imagine(&belief, &planned);
            let mut executed = planned;
            for axis in 0..3 {
                walk[axis] += self.noise.walk * self.rng.normal();
                executed[axis] = (f64::from(planned[axis]) + bias[axis] + walk[axis]).clamp(-1.0, 1.0) as f32;
            }
            chunk.push(executed);
        }
        chunk
    }
}
