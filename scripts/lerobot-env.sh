#!/usr/bin/env bash
# Creates (or brings up to date) the LeRobot virtualenv `.venv-lerobot` in the repository root,
# used only by the LeRobot adapter's tests (scripts/test-lerobot.sh, tests/lerobot/). It is a
# venv of its own because LeRobot pulls torch and its CUDA libraries (about 8 GB, ~5 minutes on
# a first install); the main `.venv` (scripts/python-env.sh) stays small. Idempotent: a second
# run with the same pins does nothing. The `sentinel` package itself is not installed here:
# scripts/test-lerobot.sh builds it into this venv with `maturin develop`. Prints the
# interpreter path last.
#   scripts/lerobot-env.sh            # create / update
#   PYTHON=python3.11 scripts/lerobot-env.sh
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv-lerobot"
python="${PYTHON:-python3.11}"
command -v "$python" >/dev/null 2>&1 || python=python3
# LeRobot 0.4.4 is the newest release for CPython 3.11 (0.5 needs 3.12). numpy, pytest and
# maturin match scripts/python-env.sh's pins, and so does rerun-sdk (LeRobot 0.4.4 requires
# >=0.24.0,<0.27.0; sentinel's `view` extra the same range): one version in both venvs.
pins=(lerobot==0.4.4 numpy==2.3.5 pytest==8.4.2 maturin==1.16.0 rerun-sdk==0.26.2)
stamp="$venv/.sentinel-pins"
want="${pins[*]}"

if [[ ! -x "$venv/bin/python" ]]; then
    "$python" -m venv "$venv"
fi
if [[ ! -f "$stamp" || "$(cat "$stamp")" != "$want" ]]; then
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check "${pins[@]}"
    printf '%s' "$want" > "$stamp"
fi
echo "$venv/bin/python"
