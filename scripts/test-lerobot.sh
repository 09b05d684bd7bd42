#!/usr/bin/env bash
# The LeRobot adapter's tests (tests/lerobot/): `sentinel.lerobot.MonitoredPolicy` driving a
# small LeRobot DiffusionPolicy (built from its config on CPU, random weights, nothing
# downloaded) against a real sentineld. Creates or updates `.venv-lerobot`
# (scripts/lerobot-env.sh: LeRobot 0.4.4 and torch, about 8 GB and 5 minutes the first time,
# nothing on later runs), builds the `sentinel` package as a wheel (dev profile, sharing
# target/debug with cargo test) and installs it there (a regular install, so it never touches
# the .venv's editable one), builds sentineld, and runs pytest on tests/lerobot.
#   scripts/test-lerobot.sh                  # everything
#   scripts/test-lerobot.sh -k alarm -x      # extra arguments go to pytest
# SENTINELD_BIN points the tests at another daemon binary.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
python="$("$root/scripts/lerobot-env.sh" | tail -n 1)"
venv="$root/.venv-lerobot"

if [[ -z "${SENTINELD_BIN:-}" ]]; then
    cargo build --quiet -p sentineld --bin sentineld
fi
wheels="$(mktemp -d "${TMPDIR:-/tmp}/sentinel-lerobot-wheel.XXXXXX")"
trap 'rm -rf "$wheels"' EXIT
(cd client-py && "$venv/bin/maturin" build --quiet --profile dev --interpreter "$python" --out "$wheels")
"$python" -m pip install --quiet --disable-pip-version-check --no-deps --force-reinstall "$wheels"/sentinel_robot_monitor-*.whl
"$python" -m pytest tests/lerobot "$@"
