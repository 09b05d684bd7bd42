#!/usr/bin/env bash
# Brings a fresh Debian machine up to what Sentinel's build, tests and demo need:
# the Python virtualenv (.venv). The simulated domain's MuJoCo library and EGL rendering come
# from scripts/fetch-mujoco.sh (run by scripts/test-sim.sh). Idempotent.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

command -v cargo >/dev/null || { echo "setup: cargo (Rust toolchain) not found" >&2; exit 1; }
"$root/scripts/python-env.sh" >/dev/null
