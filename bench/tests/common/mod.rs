//! What the bench's integration tests share.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `sentineld` of the same profile as this test, built if missing (the harness spawns it).
pub fn sentineld() -> PathBuf {
    let exe = Path::new(env!("CARGO_BIN_EXE_sentinel-bench"));
    let path = exe.parent().unwrap().join("sentineld");
    if !path.exists() {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let manifest = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().join("Cargo.toml");
        let mut build = Command::new(cargo);
        build.args(["build", "-p", "sentineld", "--manifest-path"]).arg(&manifest);
        if path.parent().and_then(|p| p.file_name()).is_some_and(|n| n == "release") {
            build.arg("--release");
        }
        assert!(build.status().expect("cargo runs").success(), "building sentineld");
    }
    assert!(path.exists(), "{} missing after the build", path.display());
    path
}
