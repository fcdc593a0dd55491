//! The suite in the simulator: the scripted expert solves held-out cases, each condition
//! perturbs as specified, grasps and drawers behave, and collection writes datasets whose
//! segment boundaries are the goal predicates.

use sparkvla_data::SampleId;
use sparkvla_data::labels::{LabelBuilder, LabelConfig, LabelSet};
use sparkvla_data::loader::{ChunkSource, DecisionLoader, LoaderConfig};
use sparkvla_eval::closed_loop::{Baseline, PlannerChoice, Policy, run_episode};
use sparkvla_eval::collect::{CollectOptions, CollectSummary, collect};
use sparkvla_eval::condition::{Condition, RANDOMIZATION_DELAY, RANDOMIZATION_SHIFT};
use sparkvla_eval::config::{SuiteConfig, Unconfirmed};
use sparkvla_eval::results::EpisodeKey;
use sparkvla_eval::scene::{self, OBJECTS};
use sparkvla_eval::sim::{Grip, Sim};
use sparkvla_eval::skill;
use sparkvla_eval::task::{Family, Split, Subtask, Task, is_hidden};

fn policy(baseline: Baseline) -> Policy {
    Policy { baseline, planner: PlannerChoice::Oracle, models: None, horizon: 50 }
}

/// Unperturbed demonstrations of `train` cases, on two workers.
fn demos(episodes: usize, image_size: u32) -> CollectOptions {
    CollectOptions {
        split: Split::Train,
        kind: sparkvla_data::RecordKind::Demo,
        episodes,
        image_size,
        video: None,
        workers: 2,
        suite: SuiteConfig::default(),
        labels: LabelConfig::default(),
        perturbed: 0.0,
    }
}

fn key(condition: Condition, case: usize) -> EpisodeKey {
    EpisodeKey { condition, case, rollout: 0, split: Split::Test }
}

#[test]
fn the_scripted_expert_solves_held_out_ideal_cases() {
    let mut sim = Sim::new(32, true).unwrap();
    let config = SuiteConfig::default();
    let expert = policy(Baseline::Expert);
    let cases = 20;
    let solved = (0..cases)
        .filter(|&case| {
            run_episode(&mut sim, &expert, &key(Condition::Ideal, case), &config, false).unwrap().success
        })
        .count();
    assert!(solved * 100 >= 95 * cases, "the expert solved {solved}/{cases}");
}

#[test]
fn grasping_carries_an_object_and_a_handle_slides_its_drawer() {
    let mut sim = Sim::new(32, false).unwrap();
    let task = Task::generate(Family::Restock, Split::Test.seed(Family::Restock, 0));
    sim.reset(&task.layout);
    let open = task.subtasks[0];
    let Subtask::Open(d) = open else { panic!("restock starts by opening") };
    let mut held_handle = false;
    for _ in 0..150 {
        let world = sim.world();
        if open.done(&world) {
            break;
        }
        held_handle |= world.held == Some(Grip::Handle(d));
        sim.step(&skill::act(&open, &world));
    }
    assert!(held_handle, "the handle was never grasped");
    assert!(open.done(&sim.world()), "drawer {d} at {}", sim.world().drawers[d]);
    // Closing on nothing does not grasp the object the gripper then moves onto.
    let object = task.subtasks[1].related_object().unwrap();
    let target = sim.world().objects[object];
    for _ in 0..10 {
        sim.step(&[0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0]);
    }
    let mut closed = [0.0f32; 7];
    closed[6] = 1.0;
    sim.step(&closed);
    assert_eq!(sim.world().held, None, "closed in the air");
    let hand = sim.world().hand;
    for _ in 0..40 {
        let mut a = closed;
        for axis in 0..3 {
            let goal = target[axis] + if axis == 2 { scene::GRASP_OFFSET } else { 0.0 };
            a[axis] = ((goal - sim.world().hand[axis]) / 0.015).clamp(-1.0, 1.0) as f32;
        }
        sim.step(&a);
    }
    assert_ne!(sim.world().hand, hand);
    assert_eq!(sim.world().held, None);
}

#[test]
fn dynamic_randomization_moves_one_object_per_subtask_ten_steps_in_either_direction() {
    let mut sim = Sim::new(32, true).unwrap();
    let config = SuiteConfig::default();
    for case in 0..2 {
        let result = run_episode(
            &mut sim,
            &policy(Baseline::Expert),
            &key(Condition::DynamicRandomization, case),
            &config,
            false,
        )
        .unwrap();
        let task = Condition::DynamicRandomization.task(Split::Test, case);
        let onsets: Vec<usize> =
            std::iter::once(0).chain(result.switches.iter().copied()).take(result.switches.len()).collect();
        assert_eq!(
            result.perturbations.len(),
            result.switches.len(),
            "one move per subtask that ran 10 steps"
        );
        let mut sign = 1.0;
        for (p, onset) in result.perturbations.iter().zip(&onsets) {
            assert_eq!(p.step, onset + RANDOMIZATION_DELAY);
            let dy = p.to[1] - p.from[1];
            // The other way where the alternating one would drop it onto another object
            // (`condition::tests` checks when); these cases block no move both ways, which
            // would leave a subtask without one.
            let expected =
                [sign, -sign].map(|s| (p.from[1] + s * RANDOMIZATION_SHIFT).clamp(-0.3, 0.3) - p.from[1]);
            assert!(
                expected.iter().any(|e| (dy - e).abs() < 1e-9),
                "moved by {dy}, expected one of {expected:?}"
            );
            assert_eq!((p.to[0], p.from[0]), (p.from[0], p.to[0]), "only y changes");
            sign = -sign;
        }
        assert_eq!(task, Condition::Ideal.task(Split::Test, case), "the same case as ideal");
    }
    let ideal =
        run_episode(&mut sim, &policy(Baseline::Expert), &key(Condition::Ideal, 0), &config, false).unwrap();
    assert!(ideal.perturbations.is_empty());
}

#[test]
fn dynamic_observation_starts_with_the_first_subtask_done_and_memory_cases_hide_the_target() {
    let mut sim = Sim::new(32, true).unwrap();
    let config = SuiteConfig::default();
    let oracle = policy(Baseline::FixedOracle(10));
    let result =
        run_episode(&mut sim, &oracle, &key(Condition::DynamicObservation, 0), &config, false).unwrap();
    let first = &result.decisions[0];
    assert_eq!(
        (first.subtask, first.done, first.chosen),
        (0, true, 0),
        "the first goal holds at the first decision"
    );
    assert_eq!(result.commands[0], Condition::DynamicObservation.task(Split::Test, 0).subtasks[0].command());
    assert_eq!(result.switches[0], 0, "the oracle stops at once");

    let task = Condition::MemoryExploration.task(Split::Test, 0);
    sim.reset(&task.layout);
    let object = task.subtasks.iter().find_map(Subtask::related_object).unwrap();
    assert!(is_hidden(&sim.world(), object));
    let recall = Condition::MemoryExecution.task(Split::Test, 0);
    assert_eq!(recall.family, Family::Recall);
    let mix = run_episode(&mut sim, &oracle, &key(Condition::Mix, 0), &config, false).unwrap();
    assert!(mix.decisions[0].done, "mix starts after the first subtask");
    assert!(!mix.perturbations.is_empty(), "mix randomizes");
}

#[test]
fn collected_demonstrations_mark_each_goal_and_rollouts_include_mistakes() {
    let dir = tempfile::tempdir().unwrap();
    let mut options = demos(4, 32);
    let summary = collect(&dir.path().join("demos"), &options, &|| {}).unwrap();
    assert_eq!(summary.episodes, 4);
    assert_eq!(summary.segments_done, summary.segments, "demonstrations complete every subtask");
    let dataset = sparkvla_data::Dataset::open(dir.path().join("demos")).unwrap();
    assert_eq!(dataset.episodes().len(), 4);
    options.kind = sparkvla_data::RecordKind::Rollout;
    options.suite.rollout.stop_when_not_done = 0.5;
    let rollouts = collect(&dir.path().join("rollouts"), &options, &|| {}).unwrap();
    assert!(rollouts.segments_done < rollouts.segments, "frequent early stops leave subtasks unfinished");

    // Every decision sample has the executor's proposal for its own command.
    let datasets: Vec<_> = ["demos", "rollouts"]
        .iter()
        .map(|name| sparkvla_data::Dataset::open(dir.path().join(name)).unwrap())
        .collect();
    let config = LabelConfig::default();
    let report = LabelBuilder::new(&config).build(&datasets).unwrap();
    let labels = LabelSet::from_build(report, &config, &datasets, &["demos".into(), "rollouts".into()]);
    let raw =
        |chunk| LoaderConfig { normalize: false, decode_images: false, chunk, ..LoaderConfig::default() };
    let proposed = DecisionLoader::new(&datasets, &labels, raw(ChunkSource::Proposal)).unwrap();
    let recorded = DecisionLoader::new(&datasets, &labels, raw(ChunkSource::Recorded)).unwrap();
    let draws: Vec<_> = labels.table.sample_id.iter().map(|&id| (SampleId(id), 0)).collect();
    let (proposed, recorded) = (proposed.load(&draws).unwrap(), recorded.load(&draws).unwrap());
    // After a demonstration's boundary the recorded actions are the next subtask's; the
    // proposal is still for the finished one.
    let after: Vec<_> = proposed
        .iter()
        .zip(&recorded)
        .filter(|(p, _)| {
            p.sample.dataset_index.get() == 0 && p.sample.tau_frame.is_some_and(|tau| p.sample.t > tau + 5)
        })
        .collect();
    assert!(!after.is_empty());
    let differ = after.iter().filter(|(p, r)| p.chunk != r.chunk).count();
    assert!(differ * 10 >= after.len() * 9, "{differ} of {} post-boundary chunks differ", after.len());
    assert!(proposed.iter().all(|p| p.chunk.len() == config.horizon * sparkvla_eval::sim::ACTION_DIM));

    // Mixed chunks are one or the other, both often, the same on every load and drawn
    // again each epoch.
    let mixed = DecisionLoader::new(&datasets, &labels, raw(ChunkSource::Mixed)).unwrap();
    let from_recorded = |mixed: &[sparkvla_data::loader::DecisionSample]| -> Vec<bool> {
        mixed
            .iter()
            .zip(proposed.iter().zip(&recorded))
            .map(|(m, (p, r))| {
                assert!(m.chunk == p.chunk || m.chunk == r.chunk, "{} is neither chunk", m.sample.sample_id);
                m.chunk == r.chunk && m.chunk != p.chunk
            })
            .collect()
    };
    let first = from_recorded(&mixed.load(&draws).unwrap());
    assert_eq!(first, from_recorded(&mixed.load(&draws).unwrap()));
    let share = first.iter().filter(|&&r| r).count() as f64 / first.len() as f64;
    assert!((0.3..0.7).contains(&share), "{share} of the chunks recorded");
    let next_epoch: Vec<_> = draws.iter().map(|&(id, _)| (id, 1)).collect();
    assert_ne!(first, from_recorded(&mixed.load(&next_epoch).unwrap()));
}

#[test]
fn perturbed_collection_starts_after_the_first_subtask_and_moves_objects() {
    let dir = tempfile::tempdir().unwrap();
    let options = CollectOptions { perturbed: 1.0, ..demos(4, 32) };
    let summary = collect(&dir.path().join("demos"), &options, &|| {}).unwrap();
    assert_eq!(summary.segments_done, summary.segments, "the expert works around every perturbation");
    let dataset = sparkvla_data::Dataset::open(dir.path().join("demos")).unwrap();
    for episode in dataset.episodes() {
        let first = &dataset.segments(episode.index)[0];
        assert_eq!(first.tau.map(|t| t.get()), Some(first.onset.get()), "done before the recording starts");
        // Dynamic randomization: some free object jumps in y between two frames (by 0.15 m,
        // unless at the workspace edge).
        let frames = dataset.read_episode(episode.index).unwrap();
        let d = frames.environment_dim;
        let jumps = (1..frames.len()).any(|t| {
            (0..OBJECTS.len()).any(|o| {
                let y = |t: usize| frames.environment[t * d + 3 * o + 1];
                (y(t) - y(t - 1)).abs() > 0.05
            })
        });
        assert!(jumps, "episode {:?} moves no object", episode.index);
    }
    let again = collect(&dir.path().join("again"), &options, &|| {}).unwrap();
    assert_eq!(again, CollectSummary { root: dir.path().join("again"), ..summary }, "reproducible");
    let mut bad = options.clone();
    bad.perturbed = 1.5;
    assert!(collect(&dir.path().join("bad"), &bad, &|| {}).unwrap_err().to_string().contains("--perturbed"));
}

#[test]
fn cameras_collected_as_video_decode_close_to_the_same_episodes_collected_as_png() {
    use sparkvla_data::camera::CameraStorage;
    use sparkvla_data::video::VideoCodec;
    let dir = tempfile::tempdir().unwrap();
    let mut options = demos(2, 64);
    collect(&dir.path().join("png"), &options, &|| {}).unwrap();
    for codec in [VideoCodec::Av1, VideoCodec::H264] {
        options.video = Some(codec);
        let root = dir.path().join(codec.name());
        collect(&root, &options, &|| {}).unwrap();
        let (png, video) = (
            sparkvla_data::Dataset::open(dir.path().join("png")).unwrap(),
            sparkvla_data::Dataset::open(&root).unwrap(),
        );
        let camera = &video.cameras()[0];
        assert_eq!(
            video.camera_storage(camera),
            Some(CameraStorage::Video { codec: codec.name().into(), pixel_format: "yuv420p".into() })
        );
        assert_eq!(video.video_stream(sparkvla_data::EpisodeIndex(1), camera).unwrap().codec, codec.name());
        for episode in video.episodes() {
            let last = episode.length as usize - 1;
            let frames = [0, last / 2, last];
            let ours = video.read_camera_images(episode.index, &frames).unwrap();
            let reference = png.read_camera_images(episode.index, &frames).unwrap();
            let error = |a: &sparkvla_data::camera::CameraImage, b: &sparkvla_data::camera::CameraImage| {
                a.rgb.iter().zip(&b.rgb).map(|(&x, &y)| f64::from(x.abs_diff(y))).sum::<f64>()
                    / a.rgb.len() as f64
            };
            // LeRobot's CRF 30 on 64² frames: AV1 keeps them within ~4 of 255, x264 within ~7.
            let bound = if codec == VideoCodec::Av1 { 6.0 } else { 10.0 };
            for (a, b) in ours.iter().flatten().zip(reference.iter().flatten()) {
                let mean = error(a, b);
                assert!(mean < bound, "{codec:?} episode {:?}: mean error {mean:.2} on 0–255", episode.index);
            }
            // The right frames: the last is closer to its own PNG than to the first frame's.
            for (ours, reference) in ours.iter().zip(&reference) {
                assert!(error(&ours[2], &reference[2]) < error(&ours[2], &reference[0]));
            }
        }
    }
}

#[test]
fn decisions_record_how_far_the_gripper_is_from_what_the_subtask_works_towards() {
    let mut sim = Sim::new(32, true).unwrap();
    let config = SuiteConfig::default();
    let result =
        run_episode(&mut sim, &policy(Baseline::Expert), &key(Condition::Ideal, 0), &config, false).unwrap();
    let distances: Vec<f32> = result.decisions.iter().map(|d| d.focus_distance.expect("recorded")).collect();
    // The expert starts at home, away from everything, and ends each subtask at its target.
    assert!(distances[0] > sparkvla_eval::report::NEAR_METRES, "{distances:?}");
    assert!(distances.iter().any(|&m| m <= sparkvla_eval::report::NEAR_METRES), "{distances:?}");
    // Before the grasp the focus is the object itself, after it the place.
    let task = Task::generate(Family::Restock, Split::Test.seed(Family::Restock, 0));
    sim.reset(&task.layout);
    let world = sim.world();
    let put = task.subtasks.iter().find(|s| s.related_object().is_some()).expect("restock puts something");
    let object = put.related_object().unwrap();
    assert_eq!(skill::focus(put, &world), world.objects[object]);
}

/// Find-and-fetch decides its next command (fetch, or close and try the other drawer) at
/// the frame that ends "open the left drawer": there the wrist camera must show whether the
/// object lies in it. At the handle it shows the handle alone, and in the agent view the
/// hand hides the drawer's inside, so the subtask ends with the hand risen clear of it.
#[test]
fn the_wrist_view_where_a_drawer_is_opened_shows_what_the_drawer_holds() {
    let mut sim = Sim::new(64, true).unwrap();
    let task = Task::generate(Family::FindAndFetch, Split::Test.seed(Family::FindAndFetch, 0));
    sim.reset(&task.layout);
    let object = 0;
    sim.place(object, scene::drawer_centre(0, 0.0));
    let open = Subtask::Open(0);
    for _ in 0..SuiteConfig::default().steps_per_subtask {
        let world = sim.world();
        if open.done(&world) {
            break;
        }
        sim.step(&skill::act(&open, &world));
    }
    assert!(open.done(&sim.world()), "the expert opens the drawer");
    let with_object = sim.observe().unwrap().images[1].clone();
    // Under the table top, out of the wrist camera's sight.
    sim.place(object, [0.0, 0.0, -0.5]);
    let without = sim.observe().unwrap().images[1].clone();
    let changed = with_object
        .chunks(3)
        .zip(without.chunks(3))
        .filter(|(a, b)| a.iter().zip(b.iter()).any(|(x, y)| x.abs_diff(*y) > 40))
        .count();
    // The 5 cm object about 20 cm below the wrist camera covers some 10 × 8 of its 64² pixels.
    assert!(changed >= 40, "the object in the opened drawer changes {changed} wrist pixels");
}

#[test]
fn learned_policies_run_with_the_oracles_commands_are_named_apart() {
    let named = |baseline, planner| Policy { baseline, planner, models: None, horizon: 50 }.name();
    assert_eq!(named(Baseline::Selector, PlannerChoice::Oracle), "selector+oracle-planner");
    assert_eq!(named(Baseline::Selector, PlannerChoice::Trained), "selector");
    // The stop heads too: with one name, `eval merge` refused the two runs as conflicting.
    assert_eq!(
        named(Baseline::FixedStopHead(10), PlannerChoice::Oracle),
        "fixed-10-stop-head+oracle-planner"
    );
    assert_eq!(named(Baseline::FixedStopHead(10), PlannerChoice::Trained), "fixed-10-stop-head");
    assert_eq!(named(Baseline::FixedOracle(10), PlannerChoice::Oracle), "fixed-10-oracle");
}

/// The default STOP window runs the proposed chunk's first action while a STOP waits. A
/// STOP scored with the object held over its drop point (the frames just before a put's
/// goal look like the ones after it) then sees the release done at its second look, and a
/// STOP at the goal is confirmed before the suite's controller, which keeps acting after its
/// goal, takes the object back: it descends onto it and closes at the third action.
#[test]
fn the_stop_window_lets_a_release_finish_and_ends_before_a_placed_object_is_taken_back() {
    let config = SuiteConfig::default();
    assert_eq!(config.stop.while_unconfirmed, Unconfirmed::Execute);
    let window = config.stop.unconfirmed_actions;
    let mut sim = Sim::new(32, false).unwrap();
    for case in 0..5 {
        let task = Task::generate(Family::Arrange, Split::Test.seed(Family::Arrange, case));
        sim.reset(&task.layout);
        let put = task.subtasks[0];
        let object = put.related_object().expect("arrange puts");
        // The expert's hand to the drop point: the object held, the next action opens.
        let mut steps = 0;
        loop {
            let world = sim.world();
            let action = skill::act(&put, &world);
            if world.held == Some(Grip::Object(object)) && action[6] < 0.0 {
                break;
            }
            sim.step(&action);
            steps += 1;
            assert!(steps < config.steps_per_subtask, "case {case}: never reached the drop point");
        }
        for _ in 0..window {
            sim.step(&skill::act(&put, &sim.world()));
        }
        assert!(put.done(&sim.world()), "case {case}: not placed {window} action(s) after the drop point");
        let mut kept = 0;
        while put.done(&sim.world()) && kept < 10 {
            sim.step(&skill::act(&put, &sim.world()));
            kept += 1;
        }
        assert!(kept > window, "case {case}: taken back within the window ({kept} actions)");
        assert_eq!(kept, 3, "case {case}: the placed object was taken back after {kept} actions, not 3");
    }
}
