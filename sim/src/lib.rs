//! Sentinel's MuJoCo domain: a planar pusher task with an obstacle (two ways around it), a
//! scripted expert, a DDPM diffusion policy in candle, distribution shifts, rollouts through
//! `sentineld`, and the end-to-end demo.

pub mod env;
pub mod expert;
pub mod model;
pub mod split;
pub mod demos;
pub mod policy;
pub mod train;
pub mod daemon;
pub mod rollout;
pub mod evaluation;
pub mod demo;
pub mod report;
