// The MuJoCo rpath of the build scripts that link sentinel-sim's libmujoco.so: sim/build.rs and
// cli/build.rs (its `demo` feature) both `include!` this file.

/// Says that the build script reruns when `$MUJOCO_DYNAMIC_LINK_DIR` changes and, when `link`
/// holds, adds an rpath to that folder (the one scripts/fetch-mujoco.sh fills, set in
/// `.cargo/config.toml`) to the package's links, so its binaries and tests find libmujoco.so at
/// run time without LD_LIBRARY_PATH.
fn mujoco_rpath(link: bool) {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let (true, Ok(dir)) = (link, std::env::var("MUJOCO_DYNAMIC_LINK_DIR")) {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
