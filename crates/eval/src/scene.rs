//! The robocerebra-mini tabletop, written as MJCF: a table, a three-compartment tray, a
//! cabinet with two sliding drawers, four movable objects and a parallel-jaw gripper driven
//! through a mocap body, seen by an agent-view and a wrist camera.
//!
//! One model serves every case: a case only sets positions (DESIGN §7), so each worker
//! compiles the scene and creates its renderer once.
//!
//! World frame: the table top is `z = 0`, `+y` points away from the agent-view camera and
//! `-x` is the camera's left. Lengths are metres.

use std::fmt::Write;

/// The movable objects, in the order of their free joints.
pub const OBJECTS: [ObjectKind; 4] = [
    ObjectKind { name: "red cube", id: "red_cube", shape: Shape::Cube, rgba: [0.85, 0.15, 0.15] },
    ObjectKind { name: "blue cube", id: "blue_cube", shape: Shape::Cube, rgba: [0.15, 0.3, 0.9] },
    ObjectKind {
        name: "green cylinder",
        id: "green_cylinder",
        shape: Shape::Cylinder,
        rgba: [0.15, 0.75, 0.25],
    },
    ObjectKind {
        name: "yellow cylinder",
        id: "yellow_cylinder",
        shape: Shape::Cylinder,
        rgba: [0.95, 0.8, 0.1],
    },
];

/// Half the size of every object (cube half-side, cylinder radius and half-height).
pub const OBJECT_HALF: f64 = 0.025;

/// The tray's compartments, left to right as the agent view sees them.
pub const COMPARTMENTS: [&str; 3] = ["left", "middle", "right"];
/// Centre `x` of each compartment.
pub const COMPARTMENT_X: [f64; 3] = [-0.30, -0.18, -0.06];
/// Centre `y` of the tray.
pub const TRAY_Y: f64 = -0.12;
/// Inner half-extents of one compartment.
pub const COMPARTMENT_HALF: [f64; 2] = [0.055, 0.065];
/// Height of the tray's walls.
pub const TRAY_WALL: f64 = 0.03;

/// The cabinet's drawers, left to right.
pub const DRAWERS: [&str; 2] = ["left", "right"];
/// Centre `x` of each drawer.
pub const DRAWER_X: [f64; 2] = [0.12, 0.28];
/// Centre `y` of a closed drawer (and of the cabinet).
pub const CABINET_Y: f64 = 0.2;
/// How far a drawer slides out (towards `-y`).
pub const DRAWER_TRAVEL: f64 = 0.15;
/// Inner half-extents of a drawer.
pub const DRAWER_HALF: [f64; 2] = [0.055, 0.065];
/// Handle position relative to a closed drawer's centre.
pub const HANDLE_OFFSET: [f64; 3] = [0.0, -0.1, 0.05];
/// Height of the cabinet's top plate, which hides a closed drawer's contents.
pub const CABINET_TOP: f64 = 0.1;

/// Where the gripper starts, and the height it travels at.
pub const HOME: [f64; 3] = [0.0, -0.15, 0.25];
/// Offset from the hand frame to the point between the fingertips that grasps.
pub const GRASP_OFFSET: f64 = 0.05;
/// How far each finger opens.
pub const FINGER_OPEN: f64 = 0.035;

/// Physics step and control-step substeps: 0.005 s × 10 = 20 Hz control.
pub const TIMESTEP: f64 = 0.005;
/// Physics steps per control step.
pub const SUBSTEPS: usize = 10;

/// The agent-view camera's name in the model; the first camera of every observation.
pub const AGENT_VIEW: &str = "agentview";
/// The wrist camera's name in the model; the second camera.
pub const WRIST: &str = "wrist";

/// A movable object's name in commands, its MJCF name, shape and colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectKind {
    /// Name used in commands ("red cube").
    pub name: &'static str,
    /// Body and joint name in the model.
    pub id: &'static str,
    /// Geometry.
    pub shape: Shape,
    /// Colour.
    pub rgba: [f32; 3],
}

/// The object shapes of the suite.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// A cube of side `2 · OBJECT_HALF`.
    Cube,
    /// An upright cylinder of radius and half-height `OBJECT_HALF`.
    Cylinder,
}

/// Centre of compartment `c` at the height an object rests at.
pub fn compartment_centre(c: usize) -> [f64; 3] {
    [COMPARTMENT_X[c], TRAY_Y, OBJECT_HALF + 0.006]
}

/// Centre of drawer `d`'s floor where an object rests, with the drawer opened by `opening`.
pub fn drawer_centre(d: usize, opening: f64) -> [f64; 3] {
    [DRAWER_X[d], CABINET_Y - opening, OBJECT_HALF + 0.01]
}

/// Handle of drawer `d` opened by `opening`.
pub fn handle_position(d: usize, opening: f64) -> [f64; 3] {
    [DRAWER_X[d] + HANDLE_OFFSET[0], CABINET_Y - opening + HANDLE_OFFSET[1], HANDLE_OFFSET[2]]
}

/// The scene's MJCF, with offscreen buffers of `image_size²` pixels.
pub fn mjcf(image_size: u32) -> String {
    let mut x = String::new();
    let w = &mut x;
    // Shadows and multisampling off: with them a 64² frame costs ~30 ms on llvmpipe.
    let _ = writeln!(
        w,
        r#"<mujoco model="robocerebra-mini">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic"/>
  <visual>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <geom friction="1 0.01 0.001" solref="0.01 1"/>
    <default class="wall"><geom type="box" rgba="0.55 0.42 0.3 1"/></default>
    <default class="cabinet"><geom type="box" rgba="0.35 0.38 0.45 1"/></default>
    <default class="hand"><geom type="box" contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1"/></default>
  </default>
  <worldbody>
    <light directional="true" pos="0 -0.3 1.5" dir="0 0.3 -1" castshadow="false" diffuse="0.5 0.5 0.5"/>
    <geom name="floor" type="plane" pos="0 0 -0.8" size="2 2 0.1" rgba="0.3 0.3 0.32 1"/>
    <geom name="table" type="box" pos="0 0 -0.025" size="0.45 0.35 0.025" rgba="0.82 0.8 0.76 1"/>
    <camera name="{AGENT_VIEW}" pos="0 -0.62 0.72" xyaxes="1 0 0 0 0.759 0.651" fovy="50"/>"#
    );
    tray(w);
    cabinet(w);
    for (i, object) in OBJECTS.iter().enumerate() {
        let [r, g, b] = object.rgba;
        let geom = match object.shape {
            Shape::Cube => format!(r#"type="box" size="{h} {h} {h}""#, h = OBJECT_HALF),
            Shape::Cylinder => format!(r#"type="cylinder" size="{h} {h}""#, h = OBJECT_HALF),
        };
        let _ = writeln!(
            w,
            r#"    <body name="{id}" pos="{x} 0.3 {z}">
      <freejoint name="{id}"/>
      <geom {geom} mass="0.05" rgba="{r} {g} {b} 1"/>
    </body>"#,
            id = object.id,
            x = -0.3 + 0.1 * i as f64,
            z = OBJECT_HALF
        );
    }
    let [hx, hy, hz] = HOME;
    let _ = writeln!(
        w,
        r#"    <body name="hand" mocap="true" pos="{hx} {hy} {hz}">
      <geom class="hand" size="0.012 0.04 0.012"/>
      <geom class="hand" pos="0 0 0.03" size="0.008 0.008 0.02"/>
      <camera name="{WRIST}" pos="0 -0.07 0.01" xyaxes="1 0 0 0 0.94 0.34" fovy="80"/>
      <body name="finger_left" pos="-0.005 0 -0.035">
        <joint name="finger_left" type="slide" axis="-1 0 0" range="0 0.04" damping="2"/>
        <geom class="hand" size="0.005 0.012 0.03" rgba="0.7 0.7 0.72 1"/>
      </body>
      <body name="finger_right" pos="0.005 0 -0.035">
        <joint name="finger_right" type="slide" axis="1 0 0" range="0 0.04" damping="2"/>
        <geom class="hand" size="0.005 0.012 0.03" rgba="0.7 0.7 0.72 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="finger_left" joint="finger_left" kp="60" ctrlrange="0 0.04"/>
    <position name="finger_right" joint="finger_right" kp="60" ctrlrange="0 0.04"/>"#
    );
    for name in DRAWERS {
        let _ = writeln!(
            w,
            r#"    <position name="drawer_{name}" joint="drawer_{name}" kp="400" ctrlrange="0 {DRAWER_TRAVEL}"/>"#
        );
    }
    let _ = writeln!(w, "  </actuator>\n</mujoco>");
    x
}

fn tray(w: &mut String) {
    let (left, right) = (COMPARTMENT_X[0] - 0.06, COMPARTMENT_X[2] + 0.06);
    let centre = (left + right) / 2.0;
    let half_x = (right - left) / 2.0;
    let (wall, half_wall) = (0.0025, TRAY_WALL / 2.0);
    let _ = writeln!(
        w,
        r#"    <geom name="tray_floor" class="wall" pos="{centre} {TRAY_Y} 0.003" size="{half_x} 0.07 0.003"/>
    <geom class="wall" pos="{centre} {front} {half_wall}" size="{half_x} {wall} {half_wall}"/>
    <geom class="wall" pos="{centre} {back} {half_wall}" size="{half_x} {wall} {half_wall}"/>"#,
        front = TRAY_Y - 0.07,
        back = TRAY_Y + 0.07,
    );
    for x in [
        left,
        (COMPARTMENT_X[0] + COMPARTMENT_X[1]) / 2.0,
        (COMPARTMENT_X[1] + COMPARTMENT_X[2]) / 2.0,
        right,
    ] {
        let _ = writeln!(
            w,
            r#"    <geom class="wall" pos="{x} {TRAY_Y} {half_wall}" size="{wall} 0.07 {half_wall}"/>"#
        );
    }
}

fn cabinet(w: &mut String) {
    let y = CABINET_Y;
    let _ = writeln!(
        w,
        r#"    <geom name="cabinet_top" class="cabinet" pos="0.2 {y} {top}" size="0.175 0.085 0.005"/>
    <geom class="cabinet" pos="0.2 {back} 0.05" size="0.175 0.005 0.05"/>"#,
        top = CABINET_TOP - 0.005,
        back = y + 0.08,
    );
    for x in [0.03, 0.2, 0.37] {
        let _ = writeln!(w, r#"    <geom class="cabinet" pos="{x} {y} 0.05" size="0.005 0.08 0.05"/>"#);
    }
    for (name, x) in DRAWERS.iter().zip(DRAWER_X) {
        let [hx, hy] = DRAWER_HALF;
        let [ox, oy, oz] = HANDLE_OFFSET;
        let _ = writeln!(
            w,
            r#"    <body name="drawer_{name}" pos="{x} {y} 0">
      <joint name="drawer_{name}" type="slide" axis="0 -1 0" range="0 {DRAWER_TRAVEL}" damping="30"/>
      <geom class="cabinet" pos="0 0 0.005" size="{hx} {hy} 0.005" rgba="0.75 0.72 0.65 1" mass="0.5"/>
      <geom class="cabinet" pos="{wx} 0 0.035" size="0.004 {hy} 0.03" mass="0.1"/>
      <geom class="cabinet" pos="-{wx} 0 0.035" size="0.004 {hy} 0.03" mass="0.1"/>
      <geom class="cabinet" pos="0 {by} 0.035" size="{hx} 0.004 0.03" mass="0.1"/>
      <geom class="cabinet" pos="0 {fy} 0.045" size="0.07 0.006 0.042" rgba="0.45 0.48 0.58 1" mass="0.1"/>
      <geom name="handle_{name}" class="cabinet" pos="{ox} {oy} {oz}" size="0.03 0.012 0.006" rgba="0.9 0.9 0.9 1" mass="0.02"/>
    </body>"#,
            wx = hx + 0.004,
            by = hy + 0.004,
            fy = -(hy + 0.01),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_open_drawer_clears_the_cabinet() {
        // An object in a fully open drawer must be reachable from above: the drawer's
        // interior lies in front of the cabinet's top plate.
        let interior_back = drawer_centre(0, DRAWER_TRAVEL)[1] + DRAWER_HALF[1];
        assert!(interior_back <= CABINET_Y - 0.085 + 1e-9, "{interior_back}");
    }
}
