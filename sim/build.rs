//! Lets binaries and tests find libmujoco.so at run time without LD_LIBRARY_PATH.

include!("mujoco_rpath.rs");

fn main() {
    mujoco_rpath(true);
}
