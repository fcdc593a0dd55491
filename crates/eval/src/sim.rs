//! The simulator: the scene's physics at 20 Hz control, 7-D end-effector actions, grasping,
//! and observations from both cameras.
//!
//! Actions follow LIBERO's OSC_POSE convention: `[Δx, Δy, Δz, Δrx, Δry, Δrz, gripper]` in
//! `[-1, 1]`, scaled to at most [`POSITION_STEP`] metres and [`ROTATION_STEP`] radians per
//! control step; `gripper > 0` closes. The hand is a mocap body that follows exactly. A
//! closing gripper takes hold of the object (or drawer handle) between its fingertips; a held
//! object follows the fingertips kinematically and a held handle drives its drawer's slide,
//! so grasps are decided by where the gripper is, not by contact solver tuning.

use crate::error::{EvalError, Result};
use crate::scene::{self, DRAWERS, OBJECTS};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use std::sync::Arc;

/// Metres per control step at `|Δ| = 1`.
pub const POSITION_STEP: f64 = 0.015;
/// Radians per control step at `|Δ| = 1`.
pub const ROTATION_STEP: f64 = 0.05;
/// Width of the action vector.
pub const ACTION_DIM: usize = 7;
/// Width of the state vector: hand position, hand axis-angle, the two finger openings.
pub const STATE_DIM: usize = 8;
/// How far from the fingertip point (per axis) an object can be and still be grasped.
pub const GRASP_TOLERANCE: [f64; 3] = [0.018, 0.018, 0.022];
/// The same for a drawer handle (wider along the handle).
pub const HANDLE_TOLERANCE: [f64; 3] = [0.03, 0.018, 0.02];

/// Where the hand may go: above the table, inside its edges.
const WORKSPACE: [[f64; 2]; 3] = [[-0.42, 0.42], [-0.32, 0.32], [0.04, 0.4]];

/// The variable that sets how many threads Mesa's software rasterizer (llvmpipe, what EGL
/// renders with where no GPU driver is installed) starts for each context. `sparkvla` sets it
/// to 0 where the environment leaves it unset, so each renderer rasterizes in the thread that
/// renders: llvmpipe bins a frame into 64-pixel tiles for its threads, a 64² frame is one
/// tile, and the episode workers already keep every core busy. Rollouts were collected in
/// 30–37 % less time, and `bench rollout` ran 1.6× the control steps per second, with
/// identical images (README, "Rendering in the calling thread"). A GPU's EGL driver ignores it.
pub const SOFTWARE_RASTERIZER_THREADS: &str = "LP_NUM_THREADS";

/// What the gripper holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Grip {
    /// Object `i` of [`OBJECTS`].
    Object(usize),
    /// The handle of drawer `d` of [`DRAWERS`].
    Handle(usize),
}

/// The simulator's state as the predicates, the expert and the executor's perception see it.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    /// Hand position.
    pub hand: [f64; 3],
    /// Whether the last action closed the gripper.
    pub closed: bool,
    /// What the gripper holds.
    pub held: Option<Grip>,
    /// Object positions, in [`OBJECTS`] order.
    pub objects: [[f64; 3]; OBJECTS.len()],
    /// Drawer openings in metres, in [`DRAWERS`] order.
    pub drawers: [f64; DRAWERS.len()],
}

/// Width of [`World::environment_state`]: object positions, drawer openings, and what is
/// held (one slot per object and per drawer handle).
pub const ENVIRONMENT_DIM: usize = 4 * OBJECTS.len() + 2 * DRAWERS.len();

/// One name per dimension of [`World::environment_state`], as `info.json` lists them.
pub fn environment_names() -> Vec<String> {
    let mut names = Vec::with_capacity(ENVIRONMENT_DIM);
    for object in &OBJECTS {
        names.extend(["x", "y", "z"].map(|axis| format!("{}_{axis}", object.id)));
    }
    names.extend(DRAWERS.iter().map(|d| format!("drawer_{d}_opening")));
    names.extend(OBJECTS.iter().map(|o| format!("holds_{}", o.id)));
    names.extend(DRAWERS.iter().map(|d| format!("holds_drawer_{d}_handle")));
    names
}

impl World {
    /// The scene as LIBERO's `observation.environment_state` records it: object positions,
    /// drawer openings and a one-hot of what the gripper holds, in [`environment_names`]
    /// order. Not a policy input; recorded for auxiliary targets and the privileged probe.
    pub fn environment_state(&self) -> [f32; ENVIRONMENT_DIM] {
        let mut out = [0.0; ENVIRONMENT_DIM];
        for (i, p) in self.objects.iter().enumerate() {
            for axis in 0..3 {
                out[3 * i + axis] = p[axis] as f32;
            }
        }
        let drawers = 3 * OBJECTS.len();
        for (d, opening) in self.drawers.iter().enumerate() {
            out[drawers + d] = *opening as f32;
        }
        let held = drawers + DRAWERS.len();
        match self.held {
            Some(Grip::Object(i)) => out[held + i] = 1.0,
            Some(Grip::Handle(d)) => out[held + OBJECTS.len() + d] = 1.0,
            None => {}
        }
        out
    }

    /// The fingertip point that grasps.
    pub fn grasp_point(&self) -> [f64; 3] {
        [self.hand[0], self.hand[1], self.hand[2] - scene::GRASP_OFFSET]
    }
}

/// What a policy observes at one step.
#[derive(Clone, Debug)]
pub struct Observation {
    /// RGB images, one per camera (agent view, wrist), rows top to bottom, `size² · 3` bytes.
    pub images: Vec<Vec<u8>>,
    /// Image side in pixels.
    pub image_size: u32,
    /// `[x, y, z, rx, ry, rz, finger_left, finger_right]`.
    pub state: [f32; STATE_DIM],
}

/// A case's initial arrangement.
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    /// Object positions (`z` is where the object rests).
    pub objects: [[f64; 3]; OBJECTS.len()],
    /// Drawer openings.
    pub drawers: [f64; DRAWERS.len()],
}

#[derive(Clone, Copy, Debug)]
struct Hold {
    grip: Grip,
    /// Object position minus fingertip point at the grasp; for a handle, the hand's `y`
    /// and the drawer's opening at the grasp.
    offset: [f64; 3],
}

#[derive(Clone, Debug)]
struct Ids {
    object_qpos: [usize; OBJECTS.len()],
    object_qvel: [usize; OBJECTS.len()],
    drawer_qpos: [usize; DRAWERS.len()],
    drawer_ctrl: [usize; DRAWERS.len()],
    finger_qpos: [usize; 2],
    finger_ctrl: [usize; 2],
    cameras: [usize; 2],
}

/// One simulated scene with its renderer (absent when images are not needed).
pub struct Sim {
    data: MjData<Arc<MjModel>>,
    renderer: Option<MjRenderer>,
    image_size: u32,
    ids: Ids,
    hold: Option<Hold>,
    closed: bool,
}

impl std::fmt::Debug for Sim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sim").field("image_size", &self.image_size).field("hold", &self.hold).finish()
    }
}

impl Sim {
    /// Compiles the scene; renders `image_size²` images when `render` is true.
    pub fn new(image_size: u32, render: bool) -> Result<Self> {
        let model = MjModel::from_xml_string(&scene::mjcf(image_size))
            .map_err(|e| EvalError::Mujoco(format!("the robocerebra-mini scene: {e}")))?;
        let model = Arc::new(model);
        let ids = Ids::of(&model)?;
        let renderer = if render {
            let renderer = MjRenderer::builder()
                .width(image_size)
                .height(image_size)
                .rgb(true)
                .depth(false)
                .camera(MjvCamera::new_fixed(ids.cameras[0]))
                .build(&model)
                .map_err(|e| EvalError::Render(e.to_string()))?;
            Some(renderer)
        } else {
            None
        };
        let data = MjData::new(model);
        Ok(Self { data, renderer, image_size, ids, hold: None, closed: false })
    }

    /// Puts the scene into `layout` with the gripper open at home.
    pub fn reset(&mut self, layout: &Layout) {
        self.data.reset();
        self.hold = None;
        self.closed = false;
        for (i, position) in layout.objects.iter().enumerate() {
            self.place(i, *position);
        }
        for (d, opening) in layout.drawers.iter().enumerate() {
            self.data.qpos_mut()[self.ids.drawer_qpos[d]] = *opening;
            self.data.ctrl_mut()[self.ids.drawer_ctrl[d]] = *opening;
        }
        for f in 0..2 {
            self.data.qpos_mut()[self.ids.finger_qpos[f]] = scene::FINGER_OPEN;
            self.data.ctrl_mut()[self.ids.finger_ctrl[f]] = scene::FINGER_OPEN;
        }
        self.data.mocap_pos_mut()[0] = scene::HOME;
        self.data.mocap_quat_mut()[0] = [1.0, 0.0, 0.0, 0.0];
        self.data.forward();
    }

    /// Moves object `i` to `position` at rest (used by resets and perturbations).
    pub fn place(&mut self, i: usize, position: [f64; 3]) {
        let q = self.ids.object_qpos[i];
        let v = self.ids.object_qvel[i];
        let qpos = self.data.qpos_mut();
        qpos[q..q + 3].copy_from_slice(&position);
        qpos[q + 3..q + 7].copy_from_slice(&[1.0, 0.0, 0.0, 0.0]);
        self.data.qvel_mut()[v..v + 6].fill(0.0);
        if self.hold.is_some_and(|h| h.grip == Grip::Object(i)) {
            self.hold = None;
        }
        self.data.forward();
    }

    /// Applies one control step of `action`.
    pub fn step(&mut self, action: &[f32; ACTION_DIM]) {
        let a = action.map(|v| if v.is_finite() { f64::from(v).clamp(-1.0, 1.0) } else { 0.0 });
        let mut hand = self.data.mocap_pos()[0];
        for axis in 0..3 {
            hand[axis] += a[axis] * POSITION_STEP;
        }
        let hand = clamp_to_workspace(hand);
        let rotation = [a[3] * ROTATION_STEP, a[4] * ROTATION_STEP, a[5] * ROTATION_STEP];
        let quat = quat_mul(quat_from_axis_angle(rotation), self.data.mocap_quat()[0]);
        self.data.mocap_pos_mut()[0] = hand;
        self.data.mocap_quat_mut()[0] = normalise(quat);

        let closing = a[6] > 0.0;
        if !closing {
            self.hold = None;
        } else if self.hold.is_none() && !self.closed {
            // Only a gripper that was open can take hold: closing on nothing and then
            // moving onto an object does not grasp it.
            self.hold = self.try_grasp();
        }
        self.closed = closing;
        let finger = match (closing, self.hold.map(|h| h.grip)) {
            (false, _) => scene::FINGER_OPEN,
            (true, Some(Grip::Object(_))) => scene::OBJECT_HALF,
            (true, Some(Grip::Handle(_))) => 0.006,
            (true, None) => 0.0,
        };
        for f in 0..2 {
            self.data.ctrl_mut()[self.ids.finger_ctrl[f]] = finger;
        }
        for _ in 0..scene::SUBSTEPS {
            self.follow_hold();
            self.data.step();
        }
        self.follow_hold();
        self.data.forward();
    }

    fn follow_hold(&mut self) {
        let Some(hold) = self.hold else { return };
        let hand = self.data.mocap_pos()[0];
        match hold.grip {
            Grip::Object(i) => {
                let g = [hand[0], hand[1], hand[2] - scene::GRASP_OFFSET];
                let q = self.ids.object_qpos[i];
                let v = self.ids.object_qvel[i];
                for axis in 0..3 {
                    self.data.qpos_mut()[q + axis] = g[axis] + hold.offset[axis];
                }
                self.data.qvel_mut()[v..v + 6].fill(0.0);
            }
            Grip::Handle(d) => {
                let opening = (hold.offset[1] + (hold.offset[0] - hand[1])).clamp(0.0, scene::DRAWER_TRAVEL);
                self.data.ctrl_mut()[self.ids.drawer_ctrl[d]] = opening;
            }
        }
    }

    fn try_grasp(&self) -> Option<Hold> {
        let world = self.world();
        let grip = grasp_candidate(&world)?;
        let g = world.grasp_point();
        let offset = match grip {
            Grip::Object(i) => {
                let p = world.objects[i];
                [p[0] - g[0], p[1] - g[1], p[2] - g[2]]
            }
            Grip::Handle(d) => [world.hand[1], world.drawers[d], 0.0],
        };
        Some(Hold { grip, offset })
    }

    /// The simulator state.
    pub fn world(&self) -> World {
        let qpos = self.data.qpos();
        let objects = std::array::from_fn(|i| {
            let q = self.ids.object_qpos[i];
            [qpos[q], qpos[q + 1], qpos[q + 2]]
        });
        let drawers = std::array::from_fn(|d| qpos[self.ids.drawer_qpos[d]]);
        World {
            hand: self.data.mocap_pos()[0],
            closed: self.closed,
            held: self.hold.map(|h| h.grip),
            objects,
            drawers,
        }
    }

    /// The proprioceptive state.
    pub fn state(&self) -> [f32; STATE_DIM] {
        let hand = self.data.mocap_pos()[0];
        let rotation = axis_angle(self.data.mocap_quat()[0]);
        let qpos = self.data.qpos();
        let f = self.ids.finger_qpos;
        [hand[0], hand[1], hand[2], rotation[0], rotation[1], rotation[2], qpos[f[0]], qpos[f[1]]]
            .map(|v| v as f32)
    }

    /// Renders both cameras and reads the state.
    pub fn observe(&mut self) -> Result<Observation> {
        let state = self.state();
        let Some(renderer) = self.renderer.as_mut() else {
            return Err(EvalError::Render("this simulator was created without a renderer".into()));
        };
        let size = self.image_size as usize;
        let mut images = Vec::with_capacity(2);
        for camera in self.ids.cameras {
            renderer.set_camera(MjvCamera::new_fixed(camera));
            renderer.sync_data(&mut self.data).map_err(|e| EvalError::Render(e.to_string()))?;
            renderer.render().map_err(|e| EvalError::Render(e.to_string()))?;
            let flat = renderer.rgb_flat().ok_or_else(|| EvalError::Render("no RGB buffer".into()))?;
            debug_assert_eq!(flat.len(), size * size * 3);
            images.push(flat.to_vec());
        }
        Ok(Observation { images, image_size: self.image_size, state })
    }
}

impl Ids {
    fn of(model: &MjModel) -> Result<Self> {
        let find = |kind: MjtObjBase, name: &str| {
            model
                .name_to_id(kind, name)
                .ok_or_else(|| EvalError::Mujoco(format!("the scene has no {kind:?} named {name:?}")))
        };
        let qpos_of = |name: &str| -> Result<usize> {
            Ok(model.jnt_qposadr()[find(MjtObjBase::mjOBJ_JOINT, name)?] as usize)
        };
        let qvel_of = |name: &str| -> Result<usize> {
            Ok(model.jnt_dofadr()[find(MjtObjBase::mjOBJ_JOINT, name)?] as usize)
        };
        let mut object_qpos = [0; OBJECTS.len()];
        let mut object_qvel = [0; OBJECTS.len()];
        for (i, object) in OBJECTS.iter().enumerate() {
            object_qpos[i] = qpos_of(object.id)?;
            object_qvel[i] = qvel_of(object.id)?;
        }
        let mut drawer_qpos = [0; DRAWERS.len()];
        let mut drawer_ctrl = [0; DRAWERS.len()];
        for (d, name) in DRAWERS.iter().enumerate() {
            drawer_qpos[d] = qpos_of(&format!("drawer_{name}"))?;
            drawer_ctrl[d] = find(MjtObjBase::mjOBJ_ACTUATOR, &format!("drawer_{name}"))?;
        }
        Ok(Self {
            object_qpos,
            object_qvel,
            drawer_qpos,
            drawer_ctrl,
            finger_qpos: [qpos_of("finger_left")?, qpos_of("finger_right")?],
            finger_ctrl: [
                find(MjtObjBase::mjOBJ_ACTUATOR, "finger_left")?,
                find(MjtObjBase::mjOBJ_ACTUATOR, "finger_right")?,
            ],
            cameras: [
                find(MjtObjBase::mjOBJ_CAMERA, scene::AGENT_VIEW)?,
                find(MjtObjBase::mjOBJ_CAMERA, scene::WRIST)?,
            ],
        })
    }
}

/// `hand` kept inside the workspace (above the table, inside its edges).
pub fn clamp_to_workspace(hand: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|axis| hand[axis].clamp(WORKSPACE[axis][0], WORKSPACE[axis][1]))
}

/// What a gripper closing in `world` takes hold of: the first object, else drawer handle,
/// within reach of the fingertip point.
pub fn grasp_candidate(world: &World) -> Option<Grip> {
    let g = world.grasp_point();
    let near =
        |p: [f64; 3], tolerance: [f64; 3]| (0..3).all(|axis| (p[axis] - g[axis]).abs() < tolerance[axis]);
    if let Some(i) = world.objects.iter().position(|p| near(*p, GRASP_TOLERANCE)) {
        return Some(Grip::Object(i));
    }
    (0..DRAWERS.len())
        .find(|&d| near(scene::handle_position(d, world.drawers[d]), HANDLE_TOLERANCE))
        .map(Grip::Handle)
}

fn quat_from_axis_angle(v: [f64; 3]) -> [f64; 4] {
    let angle = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if angle < 1e-12 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let s = (angle / 2.0).sin() / angle;
    [(angle / 2.0).cos(), v[0] * s, v[1] * s, v[2] * s]
}

fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

fn normalise(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.map(|v| v / n)
}

fn axis_angle(q: [f64; 4]) -> [f64; 3] {
    let q = if q[0] < 0.0 { q.map(|v| -v) } else { q };
    let s = (q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if s < 1e-12 {
        return [0.0; 3];
    }
    let angle = 2.0 * s.atan2(q[0]);
    [q[1] / s * angle, q[2] / s * angle, q[3] / s * angle]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotations_round_trip_through_axis_angle() {
        let v = [0.1, -0.2, 0.3];
        let back = axis_angle(quat_from_axis_angle(v));
        for axis in 0..3 {
            assert!((back[axis] - v[axis]).abs() < 1e-12);
        }
    }
}
