#!/usr/bin/env bash
# Sets up a fresh machine and runs every test of the project: formatting and lints, the Rust
# unit, property and integration tests (which start real `sentineld` processes under unique
# service-name prefixes), the simulated domain's (MuJoCo + the trained diffusion policy, a short
# end-to-end demo through a real daemon), then the Python tests against NumPy, then the LeRobot adapter's (a real DiffusionPolicy). The Python
# package is installed into .venv before the Rust tests, which drive it too (the bench).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

"$root/scripts/setup.sh"
"$root/scripts/fetch-mujoco.sh"
python="$root/.venv/bin/python"
# No incremental-compilation caches: a CI run builds once from a clean clone, and they were 3.3 GB
# of target/debug (override with CARGO_INCREMENTAL=1 for repeated local runs).
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
# Each stage's heading carries the seconds since the start, so a slow CI run shows where.
stage() { echo "== $1 (at ${SECONDS} s)"; }

stage "cargo fmt --check"
cargo fmt --all -- --check
stage "cargo clippy"
cargo clippy --workspace --all-targets -- -D warnings
stage "systemd unit sandbox (systemd-analyze security: exposure at most 4.0)"
if command -v systemd-analyze >/dev/null; then
    systemd-analyze security --offline=true --threshold=40 config/sentineld.service | tail -n 1
else
    echo "skipped: systemd-analyze is missing (Debian: apt-get install systemd)"
fi
stage "python package (maturin develop into .venv)"
# Before `cargo test`: the bench's smoke test runs Python-client rows only where the package
# `sentinel` imports from .venv, and SENTINEL_REQUIRE_PYTHON=1 makes a skipped row a failure
# there, so this path is tested on a fresh machine too.
"$root/scripts/test-python.sh" --install-only
export SENTINEL_REQUIRE_PYTHON=1
stage "cargo test"
cargo build --bins
cargo test
stage "cargo test -p sentinel-sim"
# sim/ is not a default member (it needs the MuJoCo library fetched above).
cargo test -p sentinel-sim

stage "python tests"
export SENTINEL_BIN="$root/target/debug/sentinel" SENTINELD_BIN="$root/target/debug/sentineld"
if [[ -x "$root/scripts/test-python.sh" ]]; then
    "$root/scripts/test-python.sh"
else
    "$python" -m pytest -q tests/python
fi
stage "lerobot adapter (.venv-lerobot: LeRobot 0.4.4 + torch)"
# A venv of its own (about 8.4 GB, the registry's torch brings its CUDA libraries; created once,
# then reused), so the main .venv stays small. Uses the SENTINELD_BIN exported above.
"$root/scripts/test-lerobot.sh"
stage "done"
