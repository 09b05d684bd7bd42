//! `sentinel-bench`: what Sentinel adds to a control loop. Runs the real `sentineld` and real
//! client processes, and beside them the floor (a bare iceoryx2 echo with the same payload and
//! wake-up mode) and the alternatives (STAC in-process in Rust, and in Python the authors' way).
//! See `docs/latency.md`.

pub mod client;
pub mod configs;
pub mod echo;
pub mod machine;
pub mod observer;
pub mod plan;
pub mod plot;
pub mod pool;
pub mod processes;
pub mod python;
pub mod report;
pub mod run;
pub mod stats;
pub mod storm;
