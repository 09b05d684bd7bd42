//! With the `demo` feature the binary links sentinel-sim's libmujoco.so: an rpath to the folder
//! scripts/fetch-mujoco.sh fills (`.cargo/config.toml`) lets it start without LD_LIBRARY_PATH.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let demo = std::env::var_os("CARGO_FEATURE_DEMO").is_some();
    if let (true, Ok(dir)) = (demo, std::env::var("MUJOCO_DYNAMIC_LINK_DIR")) {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
