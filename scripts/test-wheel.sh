#!/usr/bin/env bash
# Builds the release wheel (scripts/build-wheel.sh), installs it with numpy into a FRESH
# virtualenv (not .venv: nothing of the source tree on its path), and smoke-tests the installed
# package (client-py/smoke/wheel_smoke.py): import, __version__ against the crate, the offline
# STAC against a NumPy formula, and an online check against a real sentineld.
#   scripts/test-wheel.sh
# SENTINELD_BIN points the online check at another daemon binary (default: target/debug, built).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
wheel="$("$root/scripts/build-wheel.sh" | tail -n 1)"
if [[ -z "${SENTINELD_BIN:-}" ]]; then
    cargo build --quiet -p sentineld --bin sentineld
    export SENTINELD_BIN="$root/target/debug/sentineld"
fi
numpy_pin="$(grep -o 'numpy==[0-9.]*' "$root/scripts/python-env.sh" | head -n 1)"

fresh="$(mktemp -d "${TMPDIR:-/tmp}/sentinel-wheel-venv.XXXXXX")"
trap 'rm -rf "$fresh"' EXIT
"${PYTHON:-python3}" -m venv "$fresh/venv"
"$fresh/venv/bin/python" -m pip install --quiet --disable-pip-version-check "$numpy_pin" "$wheel"
# Run from an empty folder: `import sentinel` must find the installed wheel, not client-py/python.
cd "$fresh"
"$fresh/venv/bin/python" -I "$root/client-py/smoke/wheel_smoke.py" --cargo-toml "$root/Cargo.toml"
