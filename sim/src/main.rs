//! `sentinel-sim`: the MuJoCo pusher domain of Sentinel.
//!
//! - `sentinel-sim demo [--quick] [--json FILE] [--out DIR]`: the end-to-end demo;
//! - `sentinel-sim train --seed S`: trains the diffusion policy on expert demonstrations;
//! - `sentinel-sim policy`: the trained policy's success rate per split (no daemon);
//! - `sentinel-sim expert`: the scripted expert's success rate per split;
//! - `sentinel-sim budget --from DIR`: the sample-budget study on a demo run's recordings;
//!
//! The demo's options and entry point live in the library (`sentinel_sim::demo::DemoArgs`,
//! `sentinel_sim::demo::run`), so the `sentinel` tool embeds `sentinel demo` with the same
//! options and `--help`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use sentinel_sim::demos::expert_episode;
use sentinel_sim::env::PusherEnv;
use sentinel_sim::expert::Side;
use sentinel_sim::policy::{CHUNK_LEN, DiffusionPolicy};
use sentinel_sim::rollout::unwatched_rollout;
use sentinel_sim::split::Split;
use sentinel_sim::weights::default_weights;
use sentinel_sim::{budget, demo, train};

/// Sentinel's MuJoCo domain: a planar pusher, a diffusion policy and the end-to-end demo.
#[derive(Debug, Parser)]
#[command(name = "sentinel-sim", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Calibrate on in-distribution rollouts, test under shifts, report detection metrics.
    Demo(demo::DemoArgs),
    /// STAC's detection quality and cost at smaller sample budgets B, re-scored from a demo
    /// run's recordings.
    Budget(budget::BudgetArgs),
    /// Train the diffusion policy on expert demonstrations (deterministic for a seed).
    Train {
        /// Seed of the demonstrations, the initial weights and every draw.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Successful demonstrations.
        #[arg(long, default_value_t = 500)]
        demos: usize,
        /// Gaussian noise (m, per axis and step) on the expert's executed actions while
        /// recording (the recorded actions are the expert's own; see docs/sim.md).
        #[arg(long, default_value_t = 0.0)]
        demo_noise: f64,
        /// Optimiser steps.
        #[arg(long, default_value_t = 30000)]
        steps: usize,
        /// Training pairs per step.
        #[arg(long, default_value_t = 256)]
        batch: usize,
        /// Peak learning rate.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Where to write the weights [default: $SENTINEL_SIM_WEIGHTS, else
        /// sim/weights/pusher-policy.safetensors in the first of the current folder and this
        /// executable's ../../ that has a sim/weights folder].
        #[arg(long, value_name = "FILE")]
        weights: Option<PathBuf>,
        /// Where to write loss.csv and loss.png [default: the weights' folder].
        #[arg(long, value_name = "DIR")]
        report: Option<PathBuf>,
    },
    /// The trained policy's success rate per split, rolled out without a daemon or camera.
    Policy {
        /// Starts per split (the demo's test starts).
        #[arg(long, default_value_t = 50)]
        episodes: u64,
        /// Policy weights (safetensors) [default: as for `demo`].
        #[arg(long, value_name = "FILE")]
        weights: Option<PathBuf>,
        /// Samples per query B.
        #[arg(long, default_value_t = 64)]
        batch: usize,
        /// Only this split (in_distribution, large_object, stuck_object, moved_goal).
        #[arg(long)]
        split: Option<String>,
        /// DDIM steps per sample (a divisor of 100).
        #[arg(long, default_value_t = sentinel_sim::policy::DDIM_STEPS)]
        ddim_steps: usize,
    },
    /// The scripted expert's success rate per split.
    Expert {
        /// Starts per split.
        #[arg(long, default_value_t = 100)]
        episodes: u64,
    },
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(args) => {
            demo::run(&args)?;
        }
        Command::Budget(args) => {
            budget::run(&args)?;
        }
        Command::Train { seed, demos, demo_noise, steps, batch, lr, weights, report } => {
            let weights = match weights {
                Some(w) => w,
                None => default_weights(false)?,
            };
            let report = match report {
                Some(r) => r,
                None => weights.parent().map(PathBuf::from).unwrap_or_default(),
            };
            let cfg = train::TrainConfig { seed, demos, demo_noise, steps, batch, lr, weights, report_dir: report };
            let loss = train::train(&cfg)?;
            println!("final loss {loss:.5}");
        }
        Command::Policy { episodes, weights, batch, split, ddim_steps } => {
            if ddim_steps == 0 || !sentinel_sim::policy::TRAIN_STEPS.is_multiple_of(ddim_steps) {
                anyhow::bail!("--ddim-steps {ddim_steps}: must divide 100");
            }
            let splits = match split {
                None => Split::ALL.to_vec(),
                Some(name) => {
                    vec![Split::from_name(&name).with_context(|| format!("--split: unknown split {name:?}"))?]
                }
            };
            let weights = match weights {
                Some(w) => w,
                None => default_weights(true)?,
            };
            let mut policy = DiffusionPolicy::load(&weights, 0)
                .with_context(|| format!("loading the policy weights {}", weights.display()))?
                .with_ddim_steps(ddim_steps);
            let mut samples = vec![0f32; batch * CHUNK_LEN];
            for split in splits {
                let mut env = PusherEnv::new(split.params())?;
                let (mut ok, mut distance) = (0, 0.0);
                for i in 0..episodes {
                    let seed = demo::TEST_SEED + i;
                    let (success, d) = unwatched_rollout(&mut env, &mut policy, batch, &mut samples, split, seed)?;
                    ok += usize::from(success);
                    distance += d;
                }
                println!(
                    "{:<16} policy success {ok}/{episodes}, mean final goal distance {:.3} m",
                    split.name(),
                    distance / episodes.max(1) as f64
                );
            }
        }
        Command::Expert { episodes } => {
            for split in Split::ALL {
                let mut env = PusherEnv::new(split.params())?;
                let (mut ok, mut left, mut steps) = (0, 0, 0);
                for seed in 0..episodes {
                    let d = expert_episode(&mut env, split, seed);
                    if d.success {
                        ok += 1;
                        steps += d.actions.len();
                        left += usize::from(d.side == Side::Left);
                    }
                }
                println!(
                    "{:<16} expert success {ok}/{episodes} ({left} via the left), mean {:.1} steps",
                    split.name(),
                    steps as f64 / ok.max(1) as f64
                );
            }
        }
    }
    Ok(())
}
