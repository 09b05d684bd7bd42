#!/usr/bin/env bash
# Brings a fresh Debian machine up to what Sentinel's build, tests and demo need:
# the Python virtualenv (.venv). The simulated domain's MuJoCo library and EGL rendering come
# from scripts/fetch-mujoco.sh (run by scripts/test-sim.sh); tmux (for the terminal UI's test) from
# Debian where it is missing. Idempotent.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

command -v cargo >/dev/null || { echo "setup: cargo (Rust toolchain) not found" >&2; exit 1; }
"$root/scripts/python-env.sh" >/dev/null
# tmux drives `sentinel top`'s interactive test (cli/tests/top.rs: send-keys, capture-pane).
if ! command -v tmux >/dev/null; then
    echo "setup: installing tmux (Debian) for the terminal UI's test"
    SUDO=""
    [[ $(id -u) -ne 0 ]] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq tmux
fi
