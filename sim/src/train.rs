//! `sentinel-sim train`: fits the diffusion policy to expert demonstrations with the DDPM
//! objective (predict the noise added to a chunk at a random step), from a fixed seed.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow};
use candle_core::{Device, Tensor};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use plotters::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::demos::{self, Dataset};
use crate::expert::Side;
use crate::policy::{CHUNK_LEN, OBS_LEN, Parameters, Schedule, TRAIN_STEPS, fill_normal, save_weights, time_embedding};

/// What to train.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    /// Seeds the demonstrations' starts, the initial weights and every random draw.
    pub seed: u64,
    /// Successful expert demonstrations to fit.
    pub demos: usize,
    /// Noise (m, per axis and step) on the expert's executed actions while recording.
    pub demo_noise: f64,
    /// Optimiser steps.
    pub steps: usize,
    /// Pairs per step.
    pub batch: usize,
    /// Peak learning rate (cosine decay after a short warm-up).
    pub lr: f64,
    /// Where the weights go.
    pub weights: PathBuf,
    /// Where the loss curve (CSV, PNG) goes.
    pub report_dir: PathBuf,
}

/// Seed offset of the demonstration starts, so evaluation seeds (from 1_000_000) never
/// coincide with training starts.
pub const DEMO_SEED_BASE: u64 = 0;

/// Trains and writes the EMA weights, `loss.csv` and `loss.png`; returns the final smoothed loss.
pub fn train(cfg: &TrainConfig) -> Result<f64> {
    let t0 = Instant::now();
    let (demos, tried) = demos::collect(DEMO_SEED_BASE + cfg.seed * 10_000, cfg.demos, cfg.demo_noise)?;
    let left = demos.iter().filter(|d| d.side == Side::Left).count();
    let data = Dataset::from_demos(&demos);
    eprintln!(
        "{} demos of {tried} tries with noise {} m ({} left, {} right), {} training pairs, collected in {:.1}s",
        demos.len(),
        cfg.demo_noise,
        left,
        demos.len() - left,
        data.len(),
        t0.elapsed().as_secs_f64()
    );

    let device = Device::Cpu;
    let params = Parameters::init(cfg.seed, &device)?;
    let net = params.net()?;
    let mut ema: Vec<Tensor> = params.vars.iter().map(|v| v.as_tensor().detach()).collect();
    let mut opt = AdamW::new(
        params.vars.clone(),
        ParamsAdamW { lr: cfg.lr, beta1: 0.95, beta2: 0.999, eps: 1e-8, weight_decay: 1e-6 },
    )?;
    let schedule = Schedule::squared_cosine();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 1);

    let b = cfg.batch;
    let (mut obs, mut x0, mut noise, mut xt, mut temb, mut ts) =
        (Vec::new(), Vec::new(), vec![0f32; b * CHUNK_LEN], Vec::new(), Vec::new(), Vec::new());
    let mut curve: Vec<(usize, f64)> = Vec::new();
    let mut window = 0.0;
    let log_every = 50;
    let warmup = 200.min(cfg.steps / 10);
    for step in 0..cfg.steps {
        obs.clear();
        x0.clear();
        ts.clear();
        for _ in 0..b {
            let i = rng.random_range(0..data.len());
            obs.extend_from_slice(&data.obs[i * OBS_LEN..(i + 1) * OBS_LEN]);
            x0.extend_from_slice(&data.chunks[i * CHUNK_LEN..(i + 1) * CHUNK_LEN]);
            ts.push(rng.random_range(0..TRAIN_STEPS));
        }
        fill_normal(&mut rng, &mut noise);
        xt.clear();
        for (r, &t) in ts.iter().enumerate() {
            let ab: f64 = schedule.alpha_bar[t];
            let (sa, sn) = (ab.sqrt() as f32, (1.0 - ab).sqrt() as f32);
            for j in r * CHUNK_LEN..(r + 1) * CHUNK_LEN {
                xt.push(sa * x0[j] + sn * noise[j]);
            }
        }
        time_embedding(&ts, &mut temb);
        let x = Tensor::from_slice(&xt, (b, CHUNK_LEN), &device)?;
        let o = Tensor::from_slice(&obs, (b, OBS_LEN), &device)?;
        let te = Tensor::from_slice(&temb, (b, temb.len() / b), &device)?;
        let target = Tensor::from_slice(&noise, (b, CHUNK_LEN), &device)?;
        let pred = net.forward(&x, &o, &te)?;
        let loss = (pred - target)?.sqr()?.mean_all()?;
        let lr = if step < warmup {
            cfg.lr * (step + 1) as f64 / warmup as f64
        } else {
            let p = (step - warmup) as f64 / (cfg.steps - warmup).max(1) as f64;
            cfg.lr * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())
        };
        opt.set_learning_rate(lr);
        opt.backward_step(&loss)?;
        // EMA of the weights (decay warming up to 0.999), as Diffusion Policy evaluates.
        let decay = (0.999f64).min((1.0 + step as f64) / (10.0 + step as f64));
        for (e, v) in ema.iter_mut().zip(&params.vars) {
            *e = ((&*e * decay)? + (v.as_tensor().detach() * (1.0 - decay))?)?;
        }
        window += f64::from(loss.to_scalar::<f32>()?);
        if (step + 1) % log_every == 0 {
            curve.push((step + 1, window / log_every as f64));
            window = 0.0;
            if (step + 1) % 500 == 0 {
                eprintln!(
                    "step {:>6}/{}  loss {:.5}  lr {lr:.2e}  {:.0}s",
                    step + 1,
                    cfg.steps,
                    curve.last().map_or(0.0, |c| c.1),
                    t0.elapsed().as_secs_f64()
                );
            }
        }
    }

    let map: HashMap<String, Tensor> = params.names.iter().cloned().zip(ema).collect();
    if let Some(parent) = cfg.weights.parent() {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    save_weights(&map, &cfg.weights).with_context(|| format!("writing {}", cfg.weights.display()))?;
    std::fs::create_dir_all(&cfg.report_dir).with_context(|| format!("creating {}", cfg.report_dir.display()))?;
    write_csv(&cfg.report_dir.join("loss.csv"), &curve)?;
    plot_loss(&cfg.report_dir.join("loss.png"), &curve)?;
    eprintln!("trained in {:.0}s; wrote {}", t0.elapsed().as_secs_f64(), cfg.weights.display());
    Ok(curve.last().map_or(f64::NAN, |c| c.1))
}

fn write_csv(path: &Path, curve: &[(usize, f64)]) -> Result<()> {
    let mut f = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    writeln!(f, "step,loss")?;
    for (s, l) in curve {
        writeln!(f, "{s},{l}")?;
    }
    Ok(())
}

fn plot_loss(path: &Path, curve: &[(usize, f64)]) -> Result<()> {
    let root = BitMapBackend::new(path, (800, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e:?}"))?;
    let x_max = curve.last().map_or(1, |c| c.0) as f64;
    let y_min = curve.iter().map(|c| c.1).fold(f64::INFINITY, f64::min).max(1e-4);
    let y_max = curve.iter().map(|c| c.1).fold(0.0, f64::max).max(y_min * 1.1);
    let mut chart = ChartBuilder::on(&root)
        .caption("diffusion policy: DDPM training loss (noise MSE)", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_max, (y_min * 0.9..y_max * 1.1).log_scale())
        .map_err(|e| anyhow!("{e:?}"))?;
    chart
        .configure_mesh()
        .x_desc("optimiser step")
        .y_desc("loss (mean of 50 steps)")
        .draw()
        .map_err(|e| anyhow!("{e:?}"))?;
    chart
        .draw_series(LineSeries::new(curve.iter().map(|&(s, l)| (s as f64, l)), RGBColor(31, 119, 180).stroke_width(2)))
        .map_err(|e| anyhow!("{e:?}"))?;
    root.present().map_err(|e| anyhow!("{e:?}"))?;
    Ok(())
}
