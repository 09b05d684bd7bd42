//! The simulated pusher task: reset from a start, step one 10 Hz control step, read the
//! state, test success, render the top-down camera.

use std::rc::Rc;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::model::{self, FRAME_SIZE, GOAL_RADIUS, ModelParams, SUBSTEPS};

/// Positions of the pusher and the object `[px, py, ox, oy]` (m).
pub type State = [f64; 4];

/// Why the simulation could not be set up or rendered.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// MuJoCo refused the model.
    #[error("MuJoCo could not compile the pusher model: {0}")]
    Model(String),
    /// The renderer could not be created or failed.
    #[error("headless rendering (EGL): {0}")]
    Render(String),
}

/// Where an episode starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    /// Pusher position (m).
    pub pusher: [f64; 2],
    /// Object position (m).
    pub object: [f64; 2],
}

/// One MuJoCo model and its data; stepping is deterministic (same start, same actions, same
/// trajectory, bit for bit).
pub struct PusherEnv {
    params: ModelParams,
    data: MjData<Rc<MjModel>>,
    steps: usize,
}

impl PusherEnv {
    /// Compiles the model with `params`.
    pub fn new(params: ModelParams) -> Result<Self, SimError> {
        let model = MjModel::from_xml_string(&model::mjcf(&params)).map_err(|e| SimError::Model(format!("{e:?}")))?;
        let data = MjData::new(Rc::new(model));
        Ok(Self { params, data, steps: 0 })
    }

    /// The parameters the model was made with.
    pub fn params(&self) -> &ModelParams {
        &self.params
    }

    /// Resets time and velocities and places the pusher and object at `start`; the pusher's
    /// position targets start where it stands.
    pub fn reset(&mut self, start: &Start) {
        self.data.reset();
        let q = self.data.qpos_mut();
        q[0] = start.pusher[0];
        q[1] = start.pusher[1];
        q[2] = start.object[0];
        q[3] = start.object[1];
        let c = self.data.ctrl_mut();
        c[0] = start.pusher[0];
        c[1] = start.pusher[1];
        self.data.forward();
        self.steps = 0;
    }

    /// Applies the pusher target `action` (m, clamped to the arena by the actuators) for one
    /// control step (50 physics steps).
    pub fn step(&mut self, action: [f64; 2]) {
        let c = self.data.ctrl_mut();
        c[0] = action[0];
        c[1] = action[1];
        for _ in 0..SUBSTEPS {
            self.data.step();
        }
        self.steps += 1;
    }

    /// Control steps since the reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// `[px, py, ox, oy]`.
    pub fn state(&self) -> State {
        let q = self.data.qpos();
        [q[0], q[1], q[2], q[3]]
    }

    /// Distance of the object's centre from the goal's (m).
    pub fn goal_distance(&self) -> f64 {
        let (s, g) = (self.state(), self.params.goal);
        (s[2] - g[0]).hypot(s[3] - g[1])
    }

    /// The success test: the object's centre lies in the goal region.
    pub fn success(&self) -> bool {
        self.goal_distance() < GOAL_RADIUS
    }

    /// Renders the top-down camera into `out` (`FRAME_SIZE` x `FRAME_SIZE` x 3, row 0 at the
    /// top of the image = the far end of the table, +y).
    pub fn render(&mut self, renderer: &mut FrameRenderer, out: &mut [u8]) -> Result<(), SimError> {
        let r = &mut renderer.renderer;
        r.sync_data(&mut self.data).map_err(|e| SimError::Render(format!("{e:?}")))?;
        r.render().map_err(|e| SimError::Render(format!("{e:?}")))?;
        let rgb = r.rgb_flat().ok_or_else(|| SimError::Render("RGB rendering disabled".into()))?;
        out.copy_from_slice(rgb);
        Ok(())
    }
}

/// The offscreen renderer of the top camera (EGL, headless). Create one per process; it
/// follows model changes by itself.
pub struct FrameRenderer {
    renderer: MjRenderer,
}

/// Bytes of one frame.
pub const FRAME_BYTES: usize = FRAME_SIZE * FRAME_SIZE * 3;

impl FrameRenderer {
    /// Sets up headless rendering for `env`'s model, looking through its top camera.
    pub fn new(env: &PusherEnv) -> Result<Self, SimError> {
        let model = env.data.model();
        let cam = model.camera("top").ok_or_else(|| SimError::Model("no camera named top".into()))?.id;
        let renderer = MjRenderer::builder()
            .width(FRAME_SIZE as u32)
            .height(FRAME_SIZE as u32)
            .rgb(true)
            .depth(false)
            .camera(MjvCamera::new_fixed(cam))
            .build(model)
            .map_err(|e| SimError::Render(format!("{e:?}")))?;
        Ok(Self { renderer })
    }
}
