//! With the `demo` feature the binary links sentinel-sim's libmujoco.so: an rpath to the folder
//! scripts/fetch-mujoco.sh fills (`.cargo/config.toml`) lets it start without LD_LIBRARY_PATH.

include!("../sim/mujoco_rpath.rs");

fn main() {
    mujoco_rpath(std::env::var_os("CARGO_FEATURE_DEMO").is_some());
}
