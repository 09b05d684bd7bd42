#!/usr/bin/env bash
# Builds the release wheel (scripts/build-wheel.sh: the client, `sentineld` and `sentinel`),
# installs it with numpy into a FRESH virtualenv (not .venv: nothing of the source tree on its
# path), and smoke-tests the installed package and programs (client-py/smoke/wheel_smoke.py)
# with a PATH of only that venv's bin and /usr/bin:/bin (no cargo, no target/): import,
# __version__ against the crate, the offline STAC against a NumPy formula, `sentineld --version`
# and `sentinel --version`, the wheel's `sentineld` from its built-in default, the README's
# snippet and online checks against it, `sentinel calibrate` on what it recorded.
#   scripts/test-wheel.sh
# The online checks always run against the wheel's own sentineld (SENTINELD_BIN, which
# scripts/test-all.sh exports for the other Python tests, is not passed on).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
wheel="$("$root/scripts/build-wheel.sh" | tail -n 1)"
numpy_pin="$(grep -o 'numpy==[0-9.]*' "$root/scripts/python-env.sh" | head -n 1)"

fresh="$(mktemp -d "${TMPDIR:-/tmp}/sentinel-wheel-venv.XXXXXX")"
trap 'rm -rf "$fresh"' EXIT
"${PYTHON:-python3}" -m venv "$fresh/venv"
"$fresh/venv/bin/python" -m pip install --quiet --disable-pip-version-check "$numpy_pin" "$wheel"
# Run from an empty folder (`import sentinel` must find the installed wheel, not client-py/python)
# with a bare environment: the venv's bin and the system's, nothing from ~/.cargo or target/.
mkdir "$fresh/run"
cd "$fresh/run"
env -i HOME="$fresh/run" PATH="$fresh/venv/bin:/usr/bin:/bin" LANG=C.UTF-8 \
    "$fresh/venv/bin/python" -I "$root/client-py/smoke/wheel_smoke.py" --cargo-toml "$root/Cargo.toml"
