//! The pusher task's MJCF model, generated from a few physical parameters so that the
//! distribution shifts change exactly one thing each.

/// Half-extent of the square arena (m); positions are normalised by it for the policy.
pub const ARENA_HALF: f64 = 0.5;
/// Radius of the pusher disc (m).
pub const PUSHER_RADIUS: f64 = 0.02;
/// Radius of the nominal object disc (m).
pub const OBJECT_RADIUS: f64 = 0.05;
/// Centre of the goal region the policy was trained on (m).
pub const GOAL: [f64; 2] = [0.0, 0.3];
/// Radius of the goal region: success when the object's centre ends inside it (m).
pub const GOAL_RADIUS: f64 = 0.05;
/// Half-extents (x, y) of the obstacle wall centred at the origin (m).
pub const OBSTACLE_HALF: [f64; 2] = [0.12, 0.04];
/// Physics time step (s).
pub const TIMESTEP: f64 = 0.002;
/// Physics steps per control step: 50 x 2 ms = 10 Hz control.
pub const SUBSTEPS: usize = 50;
/// Width and height of the rendered camera frames.
pub const FRAME_SIZE: usize = 224;
/// Largest force (N) each pusher actuator applies.
pub const PUSHER_FORCE: f64 = 10.0;

/// The physical parameters the MJCF is made from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelParams {
    /// Radius of the object disc (m).
    pub object_radius: f64,
    /// Mass of the object (kg).
    pub object_mass: f64,
    /// Viscous damping of the object's slide joints (N s/m): how hard it drags on the table.
    pub object_damping: f64,
    /// Centre of the goal region (m): drawn on the table, and where success is tested.
    pub goal: [f64; 2],
}

impl Default for ModelParams {
    fn default() -> Self {
        Self { object_radius: OBJECT_RADIUS, object_mass: 0.2, object_damping: 5.0, goal: GOAL }
    }
}

/// The MJCF text of the task with `params`: gravity off, the plane purely visual, the pusher
/// grips the object by friction, every other contact is frictionless (condim 1), and the
/// object stops when not pushed (the joint damping plays the table's friction).
pub fn mjcf(params: &ModelParams) -> String {
    let ModelParams { object_radius: r, object_mass: m, object_damping: d, goal: [gx, gy] } = *params;
    let [ox, oy] = OBSTACLE_HALF;
    let (pr, f, gr) = (PUSHER_RADIUS, PUSHER_FORCE, GOAL_RADIUS);
    let lim = ARENA_HALF;
    format!(
        r#"<mujoco model="sentinel-pusher">
  <compiler angle="radian"/>
  <option timestep="{TIMESTEP}" gravity="0 0 0" integrator="implicitfast"/>
  <visual>
    <global offwidth="{FRAME_SIZE}" offheight="{FRAME_SIZE}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>
  <default>
    <geom condim="1" contype="1" conaffinity="1"/>
  </default>
  <worldbody>
    <camera name="top" pos="0 0 1.25" xyaxes="1 0 0 0 1 0" fovy="44"/>
    <geom name="table" type="plane" size="{lim} {lim} 0.01" rgba="0.85 0.85 0.8 1" contype="0" conaffinity="0"/>
    <geom name="goal" type="cylinder" pos="{gx} {gy} 0.001" size="{gr} 0.001" rgba="0.2 0.8 0.2 1" contype="0" conaffinity="0"/>
    <geom name="obstacle" type="box" pos="0 0 0.02" size="{ox} {oy} 0.02" rgba="0.75 0.2 0.2 1"/>
    <body name="pusher" pos="0 0 0.02">
      <joint name="pusher_x" type="slide" axis="1 0 0" range="-{lim} {lim}" limited="true" damping="1"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" range="-{lim} {lim}" limited="true" damping="1"/>
      <geom name="pusher" type="cylinder" size="{pr} 0.02" mass="0.5" rgba="0.15 0.15 0.15 1"/>
    </body>
    <body name="object" pos="0 0 0.02">
      <joint name="object_x" type="slide" axis="1 0 0" damping="{d}"/>
      <joint name="object_y" type="slide" axis="0 1 0" damping="{d}"/>
      <geom name="object" type="cylinder" size="{r} 0.02" mass="{m}" rgba="0.2 0.35 0.85 1"/>
    </body>
  </worldbody>
  <contact>
    <!-- The pusher grips the object (friction), so a push does not slide off its side during
         an open-loop chunk; every other contact stays frictionless. -->
    <exclude body1="pusher" body2="object"/>
    <pair geom1="pusher" geom2="object" condim="3" friction="1.5 1.5 0.005 0.0001 0.0001"/>
  </contact>
  <actuator>
    <position name="pusher_x" joint="pusher_x" kp="100" kv="14" ctrlrange="-{lim} {lim}" ctrllimited="true" forcerange="-{f} {f}" forcelimited="true"/>
    <position name="pusher_y" joint="pusher_y" kp="100" kv="14" ctrlrange="-{lim} {lim}" ctrllimited="true" forcerange="-{f} {f}" forcelimited="true"/>
  </actuator>
</mujoco>
"#
    )
}
