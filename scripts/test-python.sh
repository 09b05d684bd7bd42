#!/usr/bin/env bash
# Builds the `sentinel` Python extension (client-py) into the repository's .venv, builds the
# binaries the tests start (sentineld, sentinel), and runs the Python test suites:
# client-py/tests (the Python client against a real sentineld and the NumPy reference) and
# tests/python (the offline tools against NumPy).
#   scripts/test-python.sh                   # everything
#   scripts/test-python.sh -k offline -x     # extra arguments go to pytest (and skip the wheel)
#   scripts/test-python.sh --install-only    # only build and install the extension into .venv
#                                            # (scripts/test-all.sh, before `cargo test`, so the
#                                            # bench's Python-client rows run)
# A full run ends with scripts/test-wheel.sh: the release wheel built, installed into a fresh
# virtualenv with numpy, and smoke-tested (SENTINEL_SKIP_WHEEL=1 skips it).
# SENTINEL_PY_PROFILE=release builds the extension optimised (default: dev, sharing
# target/debug with cargo test). SENTINELD_BIN / SENTINEL_BIN point the tests at other binaries.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
python="$("$root/scripts/python-env.sh" | tail -n 1)"
venv="$root/.venv"

install_only=0
if [[ "${1:-}" == "--install-only" ]]; then
    [[ $# -eq 1 ]] || { echo "test-python.sh: --install-only takes no other arguments" >&2; exit 2; }
    install_only=1
fi

if [[ $install_only == 0 && ( -z "${SENTINELD_BIN:-}" || -z "${SENTINEL_BIN:-}" ) ]]; then
    cargo build --quiet -p sentineld --bin sentineld -p sentinel-cli --bin sentinel
fi

profile="${SENTINEL_PY_PROFILE:-dev}"
flags=()
[[ "$profile" == "release" ]] && flags+=(--release)
# maturin develop installs into the venv named by VIRTUAL_ENV (an editable install: the package
# sources under client-py/python plus the built _native extension).
(cd "$root/client-py" && VIRTUAL_ENV="$venv" "$venv/bin/maturin" develop --quiet "${flags[@]}")
if [[ $install_only == 1 ]]; then
    # The same probe the bench runs (bench/latency_python.py --probe), so a broken install
    # stops here rather than as skipped rows later.
    probe="$("$python" "$root/bench/latency_python.py" --probe)"
    [[ "$probe" == ok ]] || { echo "test-python.sh: the package \`sentinel\` is not importable: $probe" >&2; exit 1; }
    echo "test-python.sh: package \`sentinel\` installed into $venv (editable)"
    exit 0
fi

suites=(client-py/tests)
[[ -d tests/python ]] && suites+=(tests/python)
"$python" -m pytest "${suites[@]}" "$@"

# The installable wheel, built, installed into a fresh virtualenv and smoke-tested there
# (scripts/test-wheel.sh). Only for a full run: not with pytest arguments, nor with
# SENTINEL_SKIP_WHEEL=1.
if [[ $# -eq 0 && "${SENTINEL_SKIP_WHEEL:-0}" != 1 ]]; then
    "$root/scripts/test-wheel.sh"
fi
