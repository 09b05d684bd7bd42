#!/usr/bin/env bash
# The main job, set up from scratch: Sentinel catching a generative policy failing, for real.
# A MuJoCo pusher driven by a trained diffusion policy (sim/), every query watched by a real
# sentineld through shared memory: 50 successful in-distribution rollouts calibrate STAC, then
# test rollouts in distribution and under two shifts (a larger object: erratic; a stuck object:
# a task-progress failure) are evaluated, and the detection table is printed. The same
# recordings are then re-scored offline with `sentinel evaluate`.
#   scripts/demo.sh [--quick] [more `sentinel demo` options, e.g. --vlm config/vlm.toml]
# Outputs: examples-out/demo/ (demo.json, plots/, frame strips, episodes/, calibration.toml).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

command -v cargo >/dev/null || { echo "demo: cargo (Rust toolchain) not found" >&2; exit 1; }
"$root/scripts/fetch-mujoco.sh"
echo "== building sentineld, the sentinel CLI and sentinel-sim (release)"
cargo build --release --quiet -p sentineld -p sentinel-sim -p sentinel-cli --bins
bin="${CARGO_TARGET_DIR:-$root/target}/release"
out="$root/examples-out/demo"
mkdir -p "$out"

# The demo writes plots/<split>.rrd (Rerun) with the Python viewer when that Python has it: the
# repository's .venv (scripts/python-env.sh, then scripts/test-python.sh --install-only).
if [[ -z "${SENTINEL_PYTHON:-}" && -x "$root/.venv/bin/python" ]]; then
    export SENTINEL_PYTHON="$root/.venv/bin/python"
fi
"$bin/sentinel" demo --out "$out" "$@"

echo
echo "== the same recordings re-scored offline: sentinel evaluate"
"$bin/sentinel" evaluate --calibration "$out/calibration.toml" \
    "$out/episodes/in_distribution" "$out/episodes/large_object" "$out/episodes/stuck_object" \
    "$out/episodes/moved_goal"
