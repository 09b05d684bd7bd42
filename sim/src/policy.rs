//! The diffusion policy: an MLP noise-prediction network over action chunks, conditioned on
//! the last two observed states; trained with the DDPM objective, sampled with DDIM.
//!
//! Shapes: observation `[OBS_HORIZON x STATE_DIM]`, chunk `[HORIZON x ACTION_DIM]`, both
//! normalised by the arena half-extent to about [-1, 1].

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::Linear;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::State;
use crate::model::ARENA_HALF;

/// Observation horizon (states the policy sees).
pub const OBS_HORIZON: usize = 2;
/// Values per state.
pub const STATE_DIM: usize = 4;
/// Prediction horizon h (steps per chunk).
pub const HORIZON: usize = 16;
/// Execution horizon k (steps executed per chunk).
pub const EXEC_HORIZON: usize = 8;
/// Action dim |A| (pusher target x, y).
pub const ACTION_DIM: usize = 2;
/// Floats per chunk.
pub const CHUNK_LEN: usize = HORIZON * ACTION_DIM;
/// Floats per observation.
pub const OBS_LEN: usize = OBS_HORIZON * STATE_DIM;
/// DDPM training steps T.
pub const TRAIN_STEPS: usize = 100;
/// DDIM steps at inference (by default; a divisor of `TRAIN_STEPS`).
pub const DDIM_STEPS: usize = 50;
/// Width of the sinusoidal time embedding.
const TIME_EMB: usize = 64;
/// Hidden width of the MLP.
pub const HIDDEN: usize = 256;
/// Residual blocks.
const BLOCKS: usize = 3;

/// Why the policy could not be built, loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// candle failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The weights file lacks a tensor or has one of the wrong shape.
    #[error("{file}: tensor {name}: {problem}")]
    Weights { file: String, name: String, problem: String },
}

/// The DDPM noise schedule (squared cosine, as in Diffusion Policy).
#[derive(Debug, Clone)]
pub struct Schedule {
    /// Cumulative products of alpha, one per training step.
    pub alpha_bar: Vec<f64>,
}

impl Schedule {
    /// The squared-cosine schedule with `TRAIN_STEPS` steps and betas capped at 0.999.
    pub fn squared_cosine() -> Self {
        let f = |t: f64| ((t / TRAIN_STEPS as f64 + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let mut alpha_bar = Vec::with_capacity(TRAIN_STEPS);
        let mut prod = 1.0;
        for i in 0..TRAIN_STEPS {
            let beta = (1.0 - f(i as f64 + 1.0) / f(i as f64)).min(0.999);
            prod *= 1.0 - beta;
            alpha_bar.push(prod);
        }
        Self { alpha_bar }
    }
}

/// Names and shapes of every parameter tensor.
fn parameter_shapes() -> Vec<(String, Vec<usize>)> {
    let mut v = Vec::new();
    let mut lin = |name: &str, i: usize, o: usize| {
        v.push((format!("{name}.weight"), vec![o, i]));
        v.push((format!("{name}.bias"), vec![o]));
    };
    lin("time.0", TIME_EMB, HIDDEN);
    lin("time.1", HIDDEN, HIDDEN);
    lin("input", CHUNK_LEN + OBS_LEN, HIDDEN);
    for b in 0..BLOCKS {
        lin(&format!("block{b}.0"), HIDDEN, HIDDEN);
        lin(&format!("block{b}.1"), HIDDEN, HIDDEN);
    }
    lin("output", HIDDEN, CHUNK_LEN);
    v
}

/// The noise-prediction network eps(x_t, t | obs).
pub struct NoiseNet {
    time: [Linear; 2],
    input: Linear,
    blocks: Vec<[Linear; 2]>,
    output: Linear,
}

impl NoiseNet {
    fn from_map(map: &HashMap<String, Tensor>, file: &str) -> Result<Self, PolicyError> {
        for (name, shape) in parameter_shapes() {
            match map.get(&name) {
                None => {
                    return Err(PolicyError::Weights { file: file.into(), name, problem: "missing".into() });
                }
                Some(t) if t.dims() != shape.as_slice() => {
                    return Err(PolicyError::Weights {
                        file: file.into(),
                        name,
                        problem: format!("shape {:?}, expected {shape:?}", t.dims()),
                    });
                }
                Some(_) => {}
            }
        }
        let lin = |n: &str| Linear::new(map[&format!("{n}.weight")].clone(), Some(map[&format!("{n}.bias")].clone()));
        Ok(Self {
            time: [lin("time.0"), lin("time.1")],
            input: lin("input"),
            blocks: (0..BLOCKS).map(|b| [lin(&format!("block{b}.0")), lin(&format!("block{b}.1"))]).collect(),
            output: lin("output"),
        })
    }

    /// Predicted noise `[N, CHUNK_LEN]` for noisy chunks `x` `[N, CHUNK_LEN]`, observations
    /// `obs` `[N, OBS_LEN]` and time embeddings `temb` `[N, TIME_EMB]`.
    pub fn forward(&self, x: &Tensor, obs: &Tensor, temb: &Tensor) -> candle_core::Result<Tensor> {
        let t = self.time[1].forward(&self.time[0].forward(temb)?.silu()?)?;
        let mut h = (self.input.forward(&Tensor::cat(&[x, obs], 1)?)? + t)?.silu()?;
        for [a, b] in &self.blocks {
            let r = b.forward(&a.forward(&h)?.silu()?)?;
            h = (h + r)?.silu()?;
        }
        self.output.forward(&h)
    }
}

/// Sinusoidal embeddings `[steps.len(), TIME_EMB]` of diffusion steps, into `out`.
pub fn time_embedding(steps: &[usize], out: &mut Vec<f32>) {
    out.clear();
    let half = TIME_EMB / 2;
    for &t in steps {
        for i in 0..half {
            let freq = (-(10_000f64.ln()) * i as f64 / (half - 1) as f64).exp();
            out.push((t as f64 * freq).sin() as f32);
        }
        for i in 0..half {
            let freq = (-(10_000f64.ln()) * i as f64 / (half - 1) as f64).exp();
            out.push((t as f64 * freq).cos() as f32);
        }
    }
}

/// Trainable parameters, initialised from a seed (PyTorch's default uniform rule) so that
/// training is reproducible.
pub struct Parameters {
    /// Names, in `parameter_shapes` order.
    pub names: Vec<String>,
    /// The variables.
    pub vars: Vec<Var>,
}

impl Parameters {
    /// Fresh parameters from `seed`.
    pub fn init(seed: u64, device: &Device) -> Result<Self, PolicyError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut names = Vec::new();
        let mut vars = Vec::new();
        for (name, shape) in parameter_shapes() {
            let fan_in = if shape.len() == 2 { shape[1] } else { HIDDEN.min(shape[0].max(1)) };
            let bound = 1.0 / (fan_in as f32).sqrt();
            let n: usize = shape.iter().product();
            let values: Vec<f32> = (0..n).map(|_| rng.random_range(-bound..bound)).collect();
            vars.push(Var::from_tensor(&Tensor::from_vec(values, shape.as_slice(), device)?)?);
            names.push(name);
        }
        Ok(Self { names, vars })
    }

    /// The parameters as a name -> tensor map.
    pub fn map(&self) -> HashMap<String, Tensor> {
        self.names.iter().cloned().zip(self.vars.iter().map(|v| v.as_tensor().clone())).collect()
    }

    /// The network reading these parameters (gradients flow to them).
    pub fn net(&self) -> Result<NoiseNet, PolicyError> {
        NoiseNet::from_map(&self.map(), "<training>")
    }
}

/// Normalises a state into the policy's coordinates.
pub fn normalise_state(s: &State, out: &mut [f32]) {
    for (o, v) in out.iter_mut().zip(s) {
        *o = (*v / ARENA_HALF) as f32;
    }
}

/// Standard normal draws (Box-Muller) from a seeded generator.
pub fn fill_normal(rng: &mut ChaCha8Rng, out: &mut [f32]) {
    for pair in out.chunks_mut(2) {
        let u1: f64 = rng.random_range(f64::EPSILON..1.0);
        let u2: f64 = rng.random();
        let r = (-2.0f64 * u1.ln()).sqrt();
        let th = std::f64::consts::TAU * u2;
        pair[0] = (r * th.cos()) as f32;
        if pair.len() > 1 {
            pair[1] = (r * th.sin()) as f32;
        }
    }
}

/// A trained policy ready to sample.
pub struct DiffusionPolicy {
    net: NoiseNet,
    schedule: Schedule,
    ddim_steps: usize,
    device: Device,
    rng: ChaCha8Rng,
    noise: Vec<f32>,
    obs: Vec<f32>,
    temb: Vec<f32>,
}

/// The committed weights, as a path of the machine this crate was built on (for tests; the
/// `sentinel-sim` binary resolves its default `--weights` at run time instead).
pub const DEFAULT_WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/pusher-policy.safetensors");

impl DiffusionPolicy {
    /// Loads weights (safetensors) written by `sentinel-sim train`; samples are seeded by `seed`.
    pub fn load(path: &Path, seed: u64) -> Result<Self, PolicyError> {
        let device = Device::Cpu;
        let map = candle_core::safetensors::load(path, &device)?;
        let net = NoiseNet::from_map(&map, &path.display().to_string())?;
        Ok(Self::from_net(net, seed))
    }

    /// A policy around a network (e.g. right after training).
    pub fn from_net(net: NoiseNet, seed: u64) -> Self {
        Self {
            net,
            schedule: Schedule::squared_cosine(),
            ddim_steps: DDIM_STEPS,
            device: Device::Cpu,
            rng: ChaCha8Rng::seed_from_u64(seed),
            noise: Vec::new(),
            obs: Vec::new(),
            temb: Vec::new(),
        }
    }

    /// Samples with `steps` DDIM steps (a divisor of `TRAIN_STEPS`: 100 is full DDPM-length).
    pub fn with_ddim_steps(mut self, steps: usize) -> Self {
        assert!(steps > 0 && TRAIN_STEPS.is_multiple_of(steps), "DDIM steps must divide {TRAIN_STEPS}");
        self.ddim_steps = steps;
        self
    }

    /// Re-seeds the sampling noise (e.g. per episode).
    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// Samples `batch` chunks for the observation `history` (oldest first, `OBS_HORIZON`
    /// states) in one batched DDIM pass, writing `[batch, HORIZON, ACTION_DIM]` pusher targets
    /// in metres into `out`.
    pub fn sample(&mut self, history: &[State; OBS_HORIZON], batch: usize, out: &mut [f32]) -> Result<(), PolicyError> {
        assert_eq!(out.len(), batch * CHUNK_LEN, "output buffer must hold batch x h x |A| floats");
        let mut one = [0f32; OBS_LEN];
        for (s, o) in history.iter().zip(one.chunks_mut(STATE_DIM)) {
            normalise_state(s, o);
        }
        self.obs.clear();
        for _ in 0..batch {
            self.obs.extend_from_slice(&one);
        }
        let obs = Tensor::from_slice(&self.obs, (batch, OBS_LEN), &self.device)?;
        self.noise.resize(batch * CHUNK_LEN, 0.0);
        fill_normal(&mut self.rng, &mut self.noise);
        let mut x = Tensor::from_slice(&self.noise, (batch, CHUNK_LEN), &self.device)?;
        // "Trailing" DDIM steps (T-1, T-1-r, ..., r-1): the first step starts where the
        // training noise is pure (alpha_bar ~ 0), the last lands on the clean chunk.
        let ratio = TRAIN_STEPS / self.ddim_steps;
        for i in (0..self.ddim_steps).rev() {
            let t = (i + 1) * ratio - 1;
            let ab = self.schedule.alpha_bar[t];
            let ab_prev = if i == 0 { 1.0 } else { self.schedule.alpha_bar[t - ratio] };
            time_embedding(&[t], &mut self.temb);
            let temb = Tensor::from_slice(&self.temb, (1, TIME_EMB), &self.device)?.broadcast_as((batch, TIME_EMB))?;
            let eps = self.net.forward(&x, &obs, &temb.contiguous()?)?;
            let x0 = ((&x - (&eps * (1.0 - ab).sqrt())?)? / ab.sqrt())?.clamp(-1.2f32, 1.2f32)?;
            let eps = ((&x - (&x0 * ab.sqrt())?)? / (1.0 - ab).sqrt())?;
            x = ((x0 * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?)?;
        }
        let values = x.flatten_all()?.to_vec1::<f32>()?;
        for (o, v) in out.iter_mut().zip(values) {
            *o = v * ARENA_HALF as f32;
        }
        Ok(())
    }
}

/// Writes the parameters (e.g. the EMA copy) as safetensors.
pub fn save_weights(map: &HashMap<String, Tensor>, path: &Path) -> Result<(), PolicyError> {
    let map: HashMap<String, Tensor> =
        map.iter().map(|(k, v)| Ok((k.clone(), v.to_dtype(DType::F32)?))).collect::<Result<_, PolicyError>>()?;
    candle_core::safetensors::save(&map, path)?;
    Ok(())
}

/// Loads a name -> tensor map (for EMA or inspection).
pub fn load_network(path: &Path) -> Result<NoiseNet, PolicyError> {
    let map = candle_core::safetensors::load(path, &Device::Cpu)?;
    NoiseNet::from_map(&map, &path.display().to_string())
}
