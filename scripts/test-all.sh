#!/usr/bin/env bash
# Sets up a fresh machine and runs every test of the project: formatting and lints, the Rust
# unit, property and integration tests (which start real `sentineld` processes under unique
# service-name prefixes), the simulated domain's (MuJoCo + the trained diffusion policy, a short
# end-to-end demo through a real daemon), then the Python tests against NumPy.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

"$root/scripts/setup.sh"
"$root/scripts/fetch-mujoco.sh"
python="$root/.venv/bin/python"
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
stage "done"
