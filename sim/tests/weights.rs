//! `sentinel-sim`'s default `--weights` is found at run time ($SENTINEL_SIM_WEIGHTS, then
//! sim/weights/ under the current folder, then under the executable's ../../), and a miss names
//! every place looked at.

use std::process::{Command, Output};

fn policy(dir: &std::path::Path, weights_env: Option<&std::ffi::OsStr>) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_sentinel-sim"));
    cmd.args(["policy", "--episodes", "0", "--split", "in_distribution"]).current_dir(dir);
    match weights_env {
        Some(v) => cmd.env("SENTINEL_SIM_WEIGHTS", v),
        None => cmd.env_remove("SENTINEL_SIM_WEIGHTS"),
    };
    cmd.output().unwrap()
}

#[test]
fn default_weights_are_resolved_at_run_time() {
    let tmp = tempfile::tempdir().unwrap();
    // Not under the current folder: found beside the executable (target/<profile>/../../sim/weights).
    let out = policy(tmp.path(), None);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // The variable wins, and a wrong one is named.
    let missing = tmp.path().join("nope.safetensors");
    let out = policy(tmp.path(), Some(missing.as_os_str()));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("SENTINEL_SIM_WEIGHTS") && err.contains("nope.safetensors"), "{err}");

    let committed = std::path::Path::new(sentinel_sim::policy::DEFAULT_WEIGHTS);
    let out = policy(tmp.path(), Some(committed.as_os_str()));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}
