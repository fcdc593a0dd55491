//! The six evaluation conditions, as RoboCerebra's evaluation code defines them (DESIGN §7).

use crate::rng::Rng;
use crate::scene::{self, OBJECTS};
use crate::sim::{Grip, Sim};
use crate::task::{self, Family, Split, Task};
use serde::{Deserialize, Serialize};

/// An evaluation condition.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Condition {
    /// No perturbation.
    Ideal,
    /// Once per subtask, 10 steps after its onset, an object is moved by ±0.15 m in `y`
    /// (not onto another object: [`Randomizer::perturb`]).
    DynamicRandomization,
    /// The scene starts with subtask 1 already done; the commands still start at subtask 1.
    DynamicObservation,
    /// The target is hidden in one of the closed drawers.
    MemoryExploration,
    /// A later subtask depends on where something was, which is no longer visible.
    MemoryExecution,
    /// Memory cases with both perturbations.
    Mix,
}

/// Steps after a subtask's onset at which dynamic randomization moves an object.
pub const RANDOMIZATION_DELAY: usize = 10;
/// How far an object is moved in `y`.
pub const RANDOMIZATION_SHIFT: f64 = 0.15;
/// Chance that the moved object is the current subtask's related object.
pub const RELATED_OBJECT_CHANCE: f64 = 0.5;
/// Least distance in the table plane between a moved object's new centre and any other
/// object's: two cubes turned by 45° touch at `2 · √2 · half-size`.
pub const CLEARANCE: f64 = 2.0 * std::f64::consts::SQRT_2 * scene::OBJECT_HALF;

impl Condition {
    /// In the paper's Table 2 order.
    pub const ALL: [Condition; 6] = [
        Self::Ideal,
        Self::DynamicRandomization,
        Self::DynamicObservation,
        Self::MemoryExploration,
        Self::MemoryExecution,
        Self::Mix,
    ];

    /// The condition's name on the command line and in results.
    pub fn name(self) -> &'static str {
        match self {
            Self::Ideal => "ideal",
            Self::DynamicRandomization => "dynamic-randomization",
            Self::DynamicObservation => "dynamic-observation",
            Self::MemoryExploration => "memory-exploration",
            Self::MemoryExecution => "memory-execution",
            Self::Mix => "mix",
        }
    }

    /// The column heading of the report.
    pub fn title(self) -> &'static str {
        match self {
            Self::Ideal => "Ideal",
            Self::DynamicRandomization => "Dyn. Rand.",
            Self::DynamicObservation => "Dyn. Obs.",
            Self::MemoryExploration => "Mem. Expl.",
            Self::MemoryExecution => "Mem. Exec.",
            Self::Mix => "Mix",
        }
    }

    /// Parses one name, or `all`, or a comma-separated list.
    pub fn parse_list(text: &str) -> Result<Vec<Self>, String> {
        if text == "all" {
            return Ok(Self::ALL.to_vec());
        }
        let mut out = Vec::new();
        for part in text.split(',').map(str::trim) {
            let condition = Self::ALL.into_iter().find(|c| c.name() == part).ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|c| c.name()).collect();
                format!("unknown condition {part:?} (expected all or {})", names.join(", "))
            })?;
            if !out.contains(&condition) {
                out.push(condition);
            }
        }
        Ok(out)
    }

    /// The families the condition's cases are drawn from, in turn.
    pub fn families(self) -> &'static [Family] {
        match self {
            Self::Ideal | Self::DynamicRandomization | Self::DynamicObservation => {
                &[Family::Arrange, Family::Restock]
            }
            Self::MemoryExploration => &[Family::FindAndFetch],
            Self::MemoryExecution => &[Family::Recall],
            Self::Mix => &[Family::FindAndFetch, Family::Recall],
        }
    }

    /// The task of case `case` of `split` (`test`: held out; `val`: for choosing settings).
    /// Ideal and both dynamic conditions share cases (task and layout); the executor's and
    /// the perturbations' draws are per condition.
    pub fn task(self, split: Split, case: usize) -> Task {
        let families = self.families();
        let family = families[case % families.len()];
        Task::generate(family, split.seed(family, case / families.len()))
    }

    /// Whether objects are moved during subtasks.
    pub fn randomizes(self) -> bool {
        matches!(self, Self::DynamicRandomization | Self::Mix)
    }

    /// Whether the episode starts with the first subtask already done.
    pub fn skips_first_subtask(self) -> bool {
        matches!(self, Self::DynamicObservation | Self::Mix)
    }
}

/// One object moved by dynamic randomization.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Perturbation {
    /// Control step of the episode.
    pub step: usize,
    /// Subtask in progress.
    pub subtask: usize,
    /// Index into [`OBJECTS`].
    pub object: usize,
    /// Position before.
    pub from: [f64; 3],
    /// Position after.
    pub to: [f64; 3],
}

/// Dynamic randomization of one episode: the object draws and the alternating sign.
#[derive(Clone, Debug)]
pub struct Randomizer {
    rng: Rng,
    next_sign: f64,
}

impl Randomizer {
    /// The randomizer of the episode seeded by `seed`.
    pub fn new(seed: u64) -> Self {
        Self { rng: Rng::stream(seed, 0xd15b), next_sign: 1.0 }
    }

    /// Moves the current subtask's related object with probability 0.5, else another
    /// movable object, by the alternating ±0.15 m in `y`. Objects in the gripper or in a
    /// closed drawer are not movable; with none movable nothing happens. Where another
    /// object stands within [`CLEARANCE`] of the spot the move would drop it on, it goes the
    /// other way, and with both ways blocked nothing is moved: an object dropped into another
    /// is thrown out of it by the contact solver, off the table. The sign alternates over the
    /// draws, whichever way a draw went, so after a detour the next move goes the same way.
    pub fn perturb(
        &mut self,
        sim: &mut Sim,
        related: Option<usize>,
        step: usize,
        subtask: usize,
    ) -> Option<Perturbation> {
        let world = sim.world();
        let movable: Vec<usize> = (0..OBJECTS.len())
            .filter(|&i| world.held != Some(Grip::Object(i)) && !task::is_hidden(&world, i))
            .collect();
        let related = related.filter(|o| movable.contains(o));
        let others: Vec<usize> = movable.iter().copied().filter(|&i| Some(i) != related).collect();
        let pick_related = self.rng.chance(RELATED_OBJECT_CHANCE);
        let object = match (related, pick_related, others.is_empty()) {
            (Some(o), true, _) | (Some(o), false, true) => o,
            (_, _, false) => others[self.rng.index(others.len())],
            (None, _, true) => return None,
        };
        let from = world.objects[object];
        let sign = self.next_sign;
        self.next_sign = -self.next_sign;
        let clear = |y: f64| {
            (0..OBJECTS.len())
                .filter(|&i| i != object)
                .all(|i| (world.objects[i][0] - from[0]).hypot(world.objects[i][1] - y) >= CLEARANCE)
        };
        let y = [sign, -sign]
            .into_iter()
            .map(|s| (from[1] + s * RANDOMIZATION_SHIFT).clamp(-0.3, 0.3))
            .find(|&y| clear(y))?;
        // Dropped from just above its resting height, wherever it lands.
        let to = [from[0], y, from[2].max(scene::OBJECT_HALF) + 0.005];
        sim.place(object, to);
        Some(Perturbation { step, subtask, object, from, to })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::Layout;

    #[test]
    fn a_randomized_object_is_never_dropped_onto_another() {
        // The cylinder at y 0.035 has the cube 0.15 m behind it, where its first move (+y)
        // would drop it: the layout that sent cylinders off the table.
        let z = scene::OBJECT_HALF;
        let layout = Layout {
            objects: [[-0.19, 0.185, z], [0.26, -0.2, z], [-0.19, 0.035, z], [0.12, -0.2, z]],
            drawers: [0.0; 2],
        };
        let mut sim = Sim::new(32, false).unwrap();
        let mut detours = 0;
        for seed in 0..64 {
            sim.reset(&layout);
            let mut randomizer = Randomizer::new(seed);
            let p = randomizer.perturb(&mut sim, Some(2), RANDOMIZATION_DELAY, 0).expect("a movable object");
            for (i, other) in layout.objects.iter().enumerate().filter(|&(i, _)| i != p.object) {
                let gap = (other[0] - p.to[0]).hypot(other[1] - p.to[1]);
                assert!(
                    gap >= CLEARANCE,
                    "seed {seed}: object {} dropped {gap:.3} m from object {i}",
                    p.object
                );
            }
            // The first move goes +y unless that spot is taken.
            if p.to[1] < p.from[1] {
                assert_eq!(p.object, 2, "seed {seed}: only the blocked cylinder turns back");
                detours += 1;
            }
        }
        assert!(detours > 0, "the blocked cylinder was drawn and moved the other way");
    }

    #[test]
    fn condition_lists_parse() {
        assert_eq!(Condition::parse_list("all").unwrap(), Condition::ALL.to_vec());
        assert_eq!(Condition::parse_list("ideal, mix").unwrap(), vec![Condition::Ideal, Condition::Mix]);
        assert!(Condition::parse_list("foggy").unwrap_err().contains("dynamic-randomization"));
    }

    #[test]
    fn ideal_and_dynamic_conditions_share_cases_and_memory_conditions_hide_or_recall() {
        for case in 0..4 {
            assert_eq!(
                Condition::Ideal.task(Split::Test, case),
                Condition::DynamicRandomization.task(Split::Test, case)
            );
            assert_eq!(
                Condition::Ideal.task(Split::Test, case),
                Condition::DynamicObservation.task(Split::Test, case)
            );
        }
        assert!(Condition::MemoryExploration.task(Split::Test, 0).family == Family::FindAndFetch);
        assert!(Condition::MemoryExecution.task(Split::Test, 0).family == Family::Recall);
        // Settings are chosen on val cases, never on the held-out ones.
        for case in 0..4 {
            assert_ne!(Condition::Ideal.task(Split::Val, case), Condition::Ideal.task(Split::Test, case));
        }
        assert!(Condition::Mix.randomizes() && Condition::Mix.skips_first_subtask());
    }
}
