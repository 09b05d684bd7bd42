#!/usr/bin/env bash
# Brings a fresh Debian machine up to what Sentinel's build, tests and demo need:
# the Python virtualenv (.venv) and, when the simulated domain is present, the MuJoCo library
# and headless EGL rendering. Idempotent; safe to run before every command.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

command -v cargo >/dev/null || { echo "setup: cargo (Rust toolchain) not found" >&2; exit 1; }
"$root/scripts/python-env.sh" >/dev/null

if [[ -x "$root/scripts/fetch-mujoco.sh" ]]; then
    "$root/scripts/fetch-mujoco.sh"
fi
