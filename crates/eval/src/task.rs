//! Tasks of the suite: ordered subtasks with natural-language commands and goal predicates
//! checked from the simulator state, in four families like the paper's physical tasks, and
//! the cases (seeded layouts) each split draws them from.

use crate::rng::Rng;
use crate::scene::{self, COMPARTMENTS, DRAWERS, OBJECTS};
use crate::sim::{Grip, Layout, World};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Where an object is put (or, in a command that names it, taken from).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Place {
    /// A compartment of the tray.
    Compartment(usize),
    /// An open drawer.
    Drawer(usize),
}

/// One step of a task.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Subtask {
    /// Pick `object` up and put it in `place`.
    Put {
        /// Index into [`OBJECTS`].
        object: usize,
        /// Destination.
        place: Place,
        /// Where the object is taken from, when the command names it. The planner's only
        /// memory is its history of commands (the paper's semantic history), so a later
        /// subtask that depends on this place ("return it to where it was") can be planned
        /// only if an earlier command wrote it down. The goal does not depend on it.
        from: Option<Place>,
    },
    /// Pull drawer `d` open.
    Open(usize),
    /// Push drawer `d` closed.
    Close(usize),
}

/// A drawer counts as open beyond this share of its travel.
pub const OPEN_SHARE: f64 = 0.8;
/// A drawer counts as closed below this opening.
pub const CLOSED_BELOW: f64 = 0.01;
/// A drawer subtask ends with the hand risen to this height after letting go of the handle.
/// At the handle the hand hides the opened drawer's inside from the agent view, and the
/// wrist camera looks at the handle; from here the wrist camera looks into the drawer, so
/// the frame that decides the next command (is the object in it?) shows what it holds.
pub const CLEAR_OF_HANDLE: f64 = 0.18;

impl Subtask {
    /// The command the planner should produce for this subtask.
    pub fn command(&self) -> String {
        match *self {
            Self::Put { object, place, from: None } => {
                format!("put the {} in the {place}", OBJECTS[object].name)
            }
            Self::Put { object, place, from: Some(from) } => {
                format!("move the {} from the {from} to the {place}", OBJECTS[object].name)
            }
            Self::Open(d) => format!("open the {} drawer", DRAWERS[d]),
            Self::Close(d) => format!("close the {} drawer", DRAWERS[d]),
        }
    }

    /// Every subtask the suite knows: puts from anywhere, and moves out of a compartment
    /// into any other place.
    pub fn all() -> Vec<Self> {
        let mut all = Vec::new();
        for object in 0..OBJECTS.len() {
            for place in Place::all() {
                all.push(Self::Put { object, place, from: None });
                all.extend(
                    (0..COMPARTMENTS.len())
                        .map(Place::Compartment)
                        .filter(|&from| from != place)
                        .map(|from| Self::Put { object, place, from: Some(from) }),
                );
            }
        }
        all.extend((0..DRAWERS.len()).map(Self::Open));
        all.extend((0..DRAWERS.len()).map(Self::Close));
        all
    }

    /// The subtask a command names, if it is one of the suite's (surrounding spaces and
    /// letter case do not matter).
    pub fn parse(command: &str) -> Option<Self> {
        let wanted = command.trim().to_lowercase();
        Self::all().into_iter().find(|s| s.command() == wanted)
    }

    /// The movable object the subtask is about (RoboCerebra's "related object").
    pub fn related_object(&self) -> Option<usize> {
        match *self {
            Self::Put { object, .. } => Some(object),
            Self::Open(_) | Self::Close(_) => None,
        }
    }

    /// The goal predicate on the simulator state.
    pub fn done(&self, world: &World) -> bool {
        match *self {
            Self::Put { object, place, .. } => {
                world.held != Some(Grip::Object(object)) && is_in(world, object, place)
            }
            Self::Open(d) | Self::Close(d) => {
                self.drawer_in_place(world)
                    && world.held != Some(Grip::Handle(d))
                    && world.hand[2] >= CLEAR_OF_HANDLE
            }
        }
    }

    /// For a drawer subtask, whether its drawer has reached the goal opening, held or not;
    /// false for a placement.
    pub fn drawer_in_place(&self, world: &World) -> bool {
        match *self {
            Self::Open(d) => world.drawers[d] > OPEN_SHARE * scene::DRAWER_TRAVEL,
            Self::Close(d) => world.drawers[d] < CLOSED_BELOW,
            Self::Put { .. } => false,
        }
    }
}

impl Place {
    /// Every compartment, then every drawer.
    pub fn all() -> impl Iterator<Item = Self> {
        (0..COMPARTMENTS.len()).map(Self::Compartment).chain((0..DRAWERS.len()).map(Self::Drawer))
    }
}

/// As commands name it: `left compartment`, `right drawer`.
impl fmt::Display for Place {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Compartment(c) => write!(f, "{} compartment", COMPARTMENTS[c]),
            Self::Drawer(d) => write!(f, "{} drawer", DRAWERS[d]),
        }
    }
}

impl fmt::Display for Subtask {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.command())
    }
}

/// Whether `object` rests inside `place`.
pub fn is_in(world: &World, object: usize, place: Place) -> bool {
    let p = world.objects[object];
    match place {
        Place::Compartment(c) => {
            let [hx, hy] = scene::COMPARTMENT_HALF;
            (p[0] - scene::COMPARTMENT_X[c]).abs() < hx && (p[1] - scene::TRAY_Y).abs() < hy && p[2] < 0.05
        }
        Place::Drawer(d) => {
            let centre = scene::drawer_centre(d, world.drawers[d]);
            let [hx, hy] = scene::DRAWER_HALF;
            (p[0] - centre[0]).abs() < hx && (p[1] - centre[1]).abs() < hy && p[2] < 0.06
        }
    }
}

/// Whether `object` is inside a drawer that is closed far enough to hide it from view.
pub fn is_hidden(world: &World, object: usize) -> bool {
    (0..DRAWERS.len())
        .any(|d| world.drawers[d] < 0.5 * scene::DRAWER_TRAVEL && is_in(world, object, Place::Drawer(d)))
}

/// The task families.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Family {
    /// Put two or three objects into named compartments.
    Arrange,
    /// Open a drawer, store an object in it, close it.
    Restock,
    /// The object is in one of the closed drawers: search the left one first, then fetch it
    /// into a compartment (memory-exploration).
    FindAndFetch,
    /// Store an object from a compartment in the open drawer, close and reopen the drawer,
    /// and bring the object back to the compartment it came from (memory-execution).
    Recall,
}

impl Family {
    /// All families.
    pub const ALL: [Family; 4] = [Self::Arrange, Self::Restock, Self::FindAndFetch, Self::Recall];

    /// The family's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Arrange => "arrange",
            Self::Restock => "restock",
            Self::FindAndFetch => "find-and-fetch",
            Self::Recall => "recall",
        }
    }
}

/// One task instance: its instruction, subtasks in order and initial layout.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    /// The family.
    pub family: Family,
    /// What the user asks for.
    pub instruction: String,
    /// Subtasks in the order they must be done.
    pub subtasks: Vec<Subtask>,
    /// The initial arrangement.
    pub layout: Layout,
}

/// A case split: disjoint seed ranges, so held-out cases never appear in collection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// For demonstrations and rollouts.
    Train,
    /// For validation labels.
    Val,
    /// Held-out evaluation cases.
    Test,
}

impl Split {
    /// Parses `train`, `val` or `test`.
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "train" => Some(Self::Train),
            "val" => Some(Self::Val),
            "test" => Some(Self::Test),
            _ => None,
        }
    }

    /// Its name, as [`Split::parse`] reads it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Train => "train",
            Self::Val => "val",
            Self::Test => "test",
        }
    }

    /// The held-out split, which results files from before splits were recorded hold.
    pub fn held_out() -> Self {
        Self::Test
    }

    /// The seed of case `index` of family `family`.
    pub fn seed(self, family: Family, index: usize) -> u64 {
        let base: u64 = match self {
            Self::Train => 0,
            Self::Val => 1 << 40,
            Self::Test => 2 << 40,
        };
        base + ((family as u64) << 32) + index as u64
    }
}

/// Free spots on the table (`x`, `y`) where loose objects start, away from the tray, the
/// cabinet and an open drawer's sweep.
const SPOTS: [[f64; 2]; 8] = [
    [-0.31, 0.04],
    [-0.19, 0.04],
    [-0.07, 0.04],
    [-0.31, 0.17],
    [-0.19, 0.17],
    [-0.07, 0.17],
    [0.12, -0.2],
    [0.26, -0.2],
];

impl Task {
    /// The task of `family` drawn from `seed`.
    pub fn generate(family: Family, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let spots = rng.permutation(SPOTS.len());
        let mut objects: [[f64; 3]; OBJECTS.len()] = std::array::from_fn(|i| {
            let [x, y] = SPOTS[spots[i]];
            [x + rng.uniform(-0.015, 0.015), y + rng.uniform(-0.015, 0.015), scene::OBJECT_HALF]
        });
        let mut drawers = [0.0; DRAWERS.len()];
        let order = rng.permutation(OBJECTS.len());
        let compartments = rng.permutation(COMPARTMENTS.len());
        let (instruction, subtasks) = match family {
            Family::Arrange => {
                let count = 2 + rng.index(2);
                let subtasks: Vec<Subtask> = (0..count)
                    .map(|k| Subtask::Put {
                        object: order[k],
                        place: Place::Compartment(compartments[k]),
                        from: None,
                    })
                    .collect();
                let parts: Vec<String> = (0..count)
                    .map(|k| {
                        format!(
                            "the {} in the {}",
                            OBJECTS[order[k]].name,
                            Place::Compartment(compartments[k])
                        )
                    })
                    .collect();
                (format!("sort the tray: put {}", parts.join(" and ")), subtasks)
            }
            Family::Restock => {
                let (object, d) = (order[0], rng.index(DRAWERS.len()));
                let subtasks = vec![
                    Subtask::Open(d),
                    Subtask::Put { object, place: Place::Drawer(d), from: None },
                    Subtask::Close(d),
                ];
                (format!("store the {} in the {} drawer", OBJECTS[object].name, DRAWERS[d]), subtasks)
            }
            Family::FindAndFetch => {
                let (object, c) = (order[0], compartments[0]);
                let inside = rng.index(DRAWERS.len());
                let [x, y, z] = scene::drawer_centre(inside, 0.0);
                objects[object] = [x + rng.uniform(-0.01, 0.01), y + rng.uniform(-0.01, 0.01), z];
                let mut subtasks = Vec::new();
                for d in 0..=inside {
                    subtasks.push(Subtask::Open(d));
                    if d == inside {
                        subtasks.push(Subtask::Put { object, place: Place::Compartment(c), from: None });
                    }
                    subtasks.push(Subtask::Close(d));
                }
                (
                    format!(
                        "find the {} in the drawers and put it in the {} compartment",
                        OBJECTS[object].name, COMPARTMENTS[c]
                    ),
                    subtasks,
                )
            }
            Family::Recall => {
                let (object, c, d) = (order[0], compartments[0], rng.index(DRAWERS.len()));
                objects[object] = scene::compartment_centre(c);
                drawers[d] = scene::DRAWER_TRAVEL;
                // The first command names the compartment, so that the last one can be
                // planned from the history once the tray no longer shows it.
                let subtasks = vec![
                    Subtask::Put { object, place: Place::Drawer(d), from: Some(Place::Compartment(c)) },
                    Subtask::Close(d),
                    Subtask::Open(d),
                    Subtask::Put { object, place: Place::Compartment(c), from: None },
                ];
                (
                    format!(
                        "put the {} away in the {} drawer, close it, then open it again and return the {} to where it was",
                        OBJECTS[object].name, DRAWERS[d], OBJECTS[object].name
                    ),
                    subtasks,
                )
            }
        };
        Self { family, instruction, subtasks, layout: Layout { objects, drawers } }
    }

    /// The subtask commands in order.
    pub fn commands(&self) -> Vec<String> {
        self.subtasks.iter().map(Subtask::command).collect()
    }
}

/// Follows a task's goal predicates in order (RoboCerebra's success rule): predicate `k`
/// only counts once predicates `0..k` have held.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Progress {
    /// Predicates satisfied in order so far.
    pub reached: usize,
}

impl Progress {
    /// Advances over every next predicate that holds in `world`.
    pub fn update(&mut self, subtasks: &[Subtask], world: &World) {
        while self.reached < subtasks.len() && subtasks[self.reached].done(world) {
            self.reached += 1;
        }
    }

    /// Every predicate held in order and every placement still holds at the end: an
    /// object taken back out of its compartment afterwards undoes the success.
    pub fn success(&self, subtasks: &[Subtask], world: &World) -> bool {
        self.reached == subtasks.len()
            && subtasks.iter().enumerate().all(|(k, s)| match s {
                // A placement later overridden by another subtask on the same object (a
                // recalled object leaves the drawer) is not required at the end.
                Subtask::Put { object, .. } => {
                    subtasks[k + 1..].iter().any(|later| later.related_object() == Some(*object))
                        || s.done(world)
                }
                Subtask::Open(_) | Subtask::Close(_) => true,
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn world(objects: [[f64; 3]; 4], drawers: [f64; 2], held: Option<Grip>) -> World {
        World { hand: scene::HOME, closed: held.is_some(), held, objects, drawers }
    }

    const AWAY: [f64; 3] = [0.3, 0.3, 0.02];

    #[test]
    fn placement_predicates_need_the_object_inside_and_released() {
        let put = Subtask::Put { object: 0, place: Place::Compartment(1), from: None };
        let inside = world([scene::compartment_centre(1), AWAY, AWAY, AWAY], [0.0; 2], None);
        assert!(put.done(&inside));
        let held = World { held: Some(Grip::Object(0)), ..inside.clone() };
        assert!(!put.done(&held), "still in the gripper");
        let next_door = world([scene::compartment_centre(2), AWAY, AWAY, AWAY], [0.0; 2], None);
        assert!(!put.done(&next_door), "wrong compartment");
        let lifted =
            world([[scene::COMPARTMENT_X[1], scene::TRAY_Y, 0.12], AWAY, AWAY, AWAY], [0.0; 2], None);
        assert!(!put.done(&lifted), "above the tray is not in it");
        let in_drawer = Subtask::Put { object: 0, place: Place::Drawer(0), from: None };
        let open = world(
            [scene::drawer_centre(0, scene::DRAWER_TRAVEL), AWAY, AWAY, AWAY],
            [scene::DRAWER_TRAVEL, 0.0],
            None,
        );
        assert!(in_drawer.done(&open));
        assert!(!Subtask::Put { object: 0, place: Place::Drawer(1), from: None }.done(&open));
    }

    #[test]
    fn drawer_predicates_follow_the_opening_and_the_grip() {
        let open = world([AWAY; 4], [0.13, 0.0], None);
        assert!(Subtask::Open(0).done(&open));
        assert!(!Subtask::Open(1).done(&open));
        assert!(Subtask::Close(1).done(&open));
        assert!(!Subtask::Close(0).done(&open));
        let half = world([AWAY; 4], [0.07, 0.0], None);
        assert!(!Subtask::Open(0).done(&half));
        let holding = world([AWAY; 4], [0.13, 0.0], Some(Grip::Handle(0)));
        assert!(!Subtask::Open(0).done(&holding), "the handle is still held");
        let at_handle = World { hand: scene::handle_position(0, 0.13), ..open.clone() };
        assert!(!Subtask::Open(0).done(&at_handle), "let go, but not yet risen clear of the drawer");
        assert!(Subtask::Open(0).drawer_in_place(&at_handle));
    }

    #[test]
    fn hidden_objects_are_those_in_closed_drawers() {
        let inside = scene::drawer_centre(1, 0.0);
        assert!(is_hidden(&world([inside, AWAY, AWAY, AWAY], [0.0; 2], None), 0));
        let out = scene::drawer_centre(1, scene::DRAWER_TRAVEL);
        assert!(!is_hidden(&world([out, AWAY, AWAY, AWAY], [0.0, scene::DRAWER_TRAVEL], None), 0));
    }

    #[test]
    fn commands_parse_back_to_their_subtasks() {
        for subtask in Subtask::all() {
            assert_eq!(Subtask::parse(&format!("  {}  ", subtask.command().to_uppercase())), Some(subtask));
        }
        assert_eq!(Subtask::parse("open the middle drawer"), None);
    }

    #[test]
    fn progress_counts_predicates_in_order_and_undoing_a_placement_fails() {
        let subtasks = [
            Subtask::Put { object: 0, place: Place::Compartment(0), from: None },
            Subtask::Put { object: 1, place: Place::Compartment(2), from: None },
        ];
        let mut progress = Progress::default();
        // The second goal alone does not count before the first.
        let second_only = world([AWAY, scene::compartment_centre(2), AWAY, AWAY], [0.0; 2], None);
        progress.update(&subtasks, &second_only);
        assert_eq!(progress.reached, 0);
        let both =
            world([scene::compartment_centre(0), scene::compartment_centre(2), AWAY, AWAY], [0.0; 2], None);
        progress.update(&subtasks, &both);
        assert_eq!(progress.reached, 2);
        assert!(progress.success(&subtasks, &both));
        assert!(!progress.success(&subtasks, &second_only), "the first object was taken out again");
    }

    #[test]
    fn splits_draw_disjoint_cases_and_tasks_are_reproducible() {
        for family in Family::ALL {
            assert_ne!(Split::Train.seed(family, 0), Split::Test.seed(family, 0));
            let a = Task::generate(family, Split::Test.seed(family, 3));
            assert_eq!(a, Task::generate(family, Split::Test.seed(family, 3)));
            assert!(!a.subtasks.is_empty());
        }
        let find = Task::generate(Family::FindAndFetch, 11);
        let object = find.subtasks.iter().find_map(Subtask::related_object).unwrap();
        let start = world(find.layout.objects, find.layout.drawers, None);
        assert!(is_hidden(&start, object), "the object to find starts in a closed drawer");
    }

    #[test]
    fn recall_writes_the_compartment_into_its_first_command_and_returns_the_object_there() {
        for index in 0..6 {
            let task = Task::generate(Family::Recall, Split::Val.seed(Family::Recall, index));
            let start = world(task.layout.objects, task.layout.drawers, None);
            let (first, last) = (task.subtasks[0], task.subtasks[3]);
            let Subtask::Put { object, from: Some(from), .. } = first else {
                panic!("recall starts by moving the object out of its compartment: {first}")
            };
            assert!(is_in(&start, object, from), "{first}: the object starts where the command says");
            assert_eq!(last, Subtask::Put { object, place: from, from: None });
            assert!(first.command().contains(&from.to_string()));
            assert!(!last.command().contains("from"));
        }
    }

    /// The planner's scene questions name the places the predicates test: every spot
    /// `is_in` accepts (compartment and drawer centres and corners, drawers closed, half and
    /// fully open) answers with its own place, unless `is_hidden` says no camera sees it.
    #[test]
    fn the_scene_question_regions_are_the_suites_places() {
        use sparkvla_train::questions::SceneQuestions;
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../configs/scene.robocerebra-mini.toml");
        let questions = SceneQuestions::load(&path).unwrap();
        let bound = questions.bind(&crate::sim::environment_names(), &path, &path).unwrap();
        let names: Vec<&str> = OBJECTS.iter().map(|o| o.name).collect();
        assert_eq!(bound.objects(), names);
        let corners = |[x, y, z]: [f64; 3], [hx, hy]: [f64; 2]| {
            let (dx, dy) = (0.9 * hx, 0.9 * hy);
            [[x, y, z], [x - dx, y - dy, z], [x + dx, y + dy, z], [x - dx, y + dy, z], [x + dx, y - dy, z]]
        };
        for c in 0..COMPARTMENTS.len() {
            for spot in corners(scene::compartment_centre(c), scene::COMPARTMENT_HALF) {
                let w = world([spot, AWAY, AWAY, AWAY], [0.0; 2], None);
                assert!(is_in(&w, 0, Place::Compartment(c)));
                let expected = format!("in the {} compartment", COMPARTMENTS[c]);
                assert_eq!(bound.answers(&w.environment_state())[0].as_deref(), Some(expected.as_str()));
            }
        }
        for d in 0..DRAWERS.len() {
            for opening in [0.0, 0.5 * scene::DRAWER_TRAVEL + 0.01, scene::DRAWER_TRAVEL] {
                let mut drawers = [0.0; 2];
                drawers[d] = opening;
                for spot in corners(scene::drawer_centre(d, opening), scene::DRAWER_HALF) {
                    let w = world([spot, AWAY, AWAY, AWAY], drawers, None);
                    assert!(is_in(&w, 0, Place::Drawer(d)));
                    let expected = format!("in the {} drawer", DRAWERS[d]);
                    let answer = bound.answers(&w.environment_state())[0].clone();
                    if is_hidden(&w, 0) {
                        assert_eq!(answer, None, "drawer {d} at {opening}");
                    } else {
                        assert_eq!(answer.as_deref(), Some(expected.as_str()), "drawer {d} at {opening}");
                    }
                }
            }
        }
        let w = world([AWAY; 4], [0.0; 2], Some(Grip::Object(2)));
        let answers = bound.answers(&w.environment_state());
        assert_eq!(answers[0].as_deref(), Some("on the table"));
        assert_eq!(answers[2].as_deref(), Some("in the hand"));
    }
}
