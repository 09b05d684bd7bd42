#!/usr/bin/env bash
# The simulated domain's tests alone (crate sim/: MuJoCo + candle; scripts/test-all.sh runs
# them too): fetches the MuJoCo library, lints and tests the crate.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
"$root/scripts/fetch-mujoco.sh"
cargo clippy -p sentinel-sim --all-targets -- -D warnings
# The end-to-end test starts the real daemon binary found beside the test executables.
cargo build -p sentineld --bins
cargo test -p sentinel-sim
