//! Waypoint controllers, one per subtask type, and the kinematic model the executor plans
//! chunks with.
//!
//! A controller maps the current state to the next action and keeps no memory, like a
//! policy conditioned only on the command and the observation. That has the consequence a
//! real executor has: asked to keep doing a subtask that is already done, it goes on (it
//! picks the placed object up again), so a late STOP costs time and can undo progress.

use crate::scene::{self, DRAWER_TRAVEL, GRASP_OFFSET};
use crate::sim::{self, ACTION_DIM, Grip, POSITION_STEP, World};
use crate::task::{Place, Subtask};

/// Hand height for carrying an object over the scene.
pub const TRAVEL_Z: f64 = 0.2;
/// Position error under which a waypoint counts as reached.
const REACHED: f64 = 0.004;
/// Horizontal error under which the hand may descend onto a waypoint.
const ALIGNED: f64 = 0.006;
/// Height above the resting position an object is released from.
const RELEASE_HEIGHT: f64 = 0.02;
/// Height above a grasp the hand approaches from.
const APPROACH_HEIGHT: f64 = 0.05;

/// The next action for `subtask` in `world`.
pub fn act(subtask: &Subtask, world: &World) -> [f32; ACTION_DIM] {
    match *subtask {
        Subtask::Put { object, place, .. } => put(world, object, place),
        Subtask::Open(d) => slide(world, d, DRAWER_TRAVEL, subtask),
        Subtask::Close(d) => slide(world, d, 0.0, subtask),
    }
}

/// Where the gripper works towards now for `subtask`: the object (or drawer handle) until it
/// holds it, then the place (or the handle's goal). Its distance from the fingertip point is
/// the "far from / near the command's object or target" of the paper's Fig. 3.
pub fn focus(subtask: &Subtask, world: &World) -> [f64; 3] {
    match *subtask {
        Subtask::Put { object, place, .. } => match world.held {
            Some(Grip::Object(i)) if i == object => match place {
                Place::Compartment(c) => scene::compartment_centre(c),
                Place::Drawer(d) => scene::drawer_centre(d, world.drawers[d]),
            },
            _ => world.objects[object],
        },
        Subtask::Open(d) | Subtask::Close(d) => {
            let goal = if matches!(subtask, Subtask::Open(_)) { DRAWER_TRAVEL } else { 0.0 };
            match world.held {
                Some(Grip::Handle(h)) if h == d => scene::handle_position(d, goal),
                _ => scene::handle_position(d, world.drawers[d]),
            }
        }
    }
}

/// Distance in metres from the fingertip point to [`focus`].
pub fn focus_distance(subtask: &Subtask, world: &World) -> f64 {
    distance(world.grasp_point(), focus(subtask, world))
}

fn put(world: &World, object: usize, place: Place) -> [f32; ACTION_DIM] {
    let hand = world.hand;
    match world.held {
        Some(Grip::Object(i)) if i == object => {
            let rest = match place {
                Place::Compartment(c) => scene::compartment_centre(c),
                Place::Drawer(d) => scene::drawer_centre(d, world.drawers[d]),
            };
            let drop = [rest[0], rest[1], rest[2] + GRASP_OFFSET + RELEASE_HEIGHT];
            let off = horizontal(hand, drop);
            if off > ALIGNED {
                let target = if hand[2] < TRAVEL_Z - 0.01 && off > 0.02 {
                    [hand[0], hand[1], TRAVEL_Z]
                } else {
                    [drop[0], drop[1], TRAVEL_Z]
                };
                motion(hand, target, true)
            } else if (hand[2] - drop[2]).abs() > REACHED {
                motion(hand, drop, true)
            } else {
                motion(hand, hand, false)
            }
        }
        Some(_) => release_and_rise(hand),
        None => approach_and_close(hand, grasp_pose(world.objects[object])),
    }
}

fn slide(world: &World, d: usize, goal: f64, subtask: &Subtask) -> [f32; ACTION_DIM] {
    let hand = world.hand;
    match world.held {
        Some(Grip::Handle(h)) if h == d => {
            let goal_y = scene::handle_position(d, goal)[1];
            if (hand[1] - goal_y).abs() > 0.003 {
                let handle = grasp_pose(scene::handle_position(d, world.drawers[d]));
                motion(hand, [handle[0], goal_y, handle[2]], true)
            } else {
                motion(hand, hand, false)
            }
        }
        Some(_) => release_and_rise(hand),
        None if subtask.drawer_in_place(world) => motion(hand, [hand[0], hand[1], TRAVEL_Z], false),
        None => approach_and_close(hand, grasp_pose(scene::handle_position(d, world.drawers[d]))),
    }
}

/// Hand pose that puts the fingertip point on `target`.
fn grasp_pose(target: [f64; 3]) -> [f64; 3] {
    [target[0], target[1], target[2] + GRASP_OFFSET]
}

/// Moves above `grasp` with the gripper open, descends onto it and closes.
fn approach_and_close(hand: [f64; 3], grasp: [f64; 3]) -> [f32; ACTION_DIM] {
    if horizontal(hand, grasp) > ALIGNED {
        motion(hand, [grasp[0], grasp[1], grasp[2] + APPROACH_HEIGHT], false)
    } else if distance(hand, grasp) > REACHED {
        motion(hand, grasp, false)
    } else {
        motion(hand, hand, true)
    }
}

fn release_and_rise(hand: [f64; 3]) -> [f32; ACTION_DIM] {
    motion(hand, [hand[0], hand[1], TRAVEL_Z], false)
}

/// The action that moves the hand from `hand` towards `target` as far as one step allows.
fn motion(hand: [f64; 3], target: [f64; 3], close: bool) -> [f32; ACTION_DIM] {
    let mut a = [0.0f32; ACTION_DIM];
    for axis in 0..3 {
        a[axis] = ((target[axis] - hand[axis]) / POSITION_STEP).clamp(-1.0, 1.0) as f32;
    }
    a[6] = if close { 1.0 } else { -1.0 };
    a
}

fn horizontal(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// What the executor expects `action` to do to `world`: the hand moves exactly, a closing
/// gripper takes hold as the simulator's rule says, held things follow the hand, released
/// objects drop to rest and nothing else moves.
pub fn imagine(world: &World, action: &[f32; ACTION_DIM]) -> World {
    let mut next = world.clone();
    let before = world.hand;
    for axis in 0..3 {
        next.hand[axis] = before[axis] + f64::from(action[axis].clamp(-1.0, 1.0)) * POSITION_STEP;
    }
    next.hand = sim::clamp_to_workspace(next.hand);
    let closing = action[6] > 0.0;
    if !closing {
        if let Some(Grip::Object(i)) = next.held {
            next.objects[i][2] = scene::OBJECT_HALF;
        }
        next.held = None;
    } else if next.held.is_none() && !world.closed {
        next.held = sim::grasp_candidate(&next);
    }
    next.closed = closing;
    match next.held {
        Some(Grip::Object(i)) => next.objects[i] = next.grasp_point(),
        Some(Grip::Handle(d)) => {
            next.drawers[d] = (next.drawers[d] + before[1] - next.hand[1]).clamp(0.0, DRAWER_TRAVEL);
        }
        None => {}
    }
    next
}
