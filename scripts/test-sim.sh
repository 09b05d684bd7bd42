#!/usr/bin/env bash
# The simulated domain's tests (crate sim/: MuJoCo + candle), kept out of scripts/test-all.sh
# while the domain is work in progress (docs/sim.md): fetches the MuJoCo library, lints and
# tests the crate.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
"$root/scripts/fetch-mujoco.sh"
cargo clippy -p sentinel-sim --all-targets -- -D warnings
cargo test -p sentinel-sim
