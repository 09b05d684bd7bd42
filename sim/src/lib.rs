//! Sentinel's MuJoCo domain: a planar pusher task with an obstacle (two ways around it), a
//! scripted expert, a DDPM diffusion policy in candle, distribution shifts, rollouts through
//! `sentineld`, and the end-to-end demo.

pub mod budget;
pub mod daemon;
pub mod demo;
pub mod demos;
pub mod env;
pub mod evaluation;
pub mod expert;
pub mod model;
pub mod policy;
pub mod progress;
pub mod report;
pub mod rollout;
pub mod split;
pub mod train;
pub mod weights;
