#!/usr/bin/env bash
# Creates (or brings up to date) the Python virtualenv `.venv` in the repository root with the
# pinned tools Sentinel's scripts and tests use. Idempotent: a second run with the same pins
# does nothing. Prints the interpreter path last.
#   scripts/python-env.sh            # create / update
#   PYTHON=python3.11 scripts/python-env.sh
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
python="${PYTHON:-python3}"
# Pinned versions with CPython 3.11 wheels (maturin builds the client-py extension; iceoryx2 is
# the official bindings docs/examples/python_ctypes_client.py is written against;
# prometheus_client parses the daemon's metrics in client-py/tests/test_metrics_scrape.py;
# rerun-sdk is the `view` extra, sentinel.view's and tests/python/test_view.py's: 0.26.2, the
# newest inside LeRobot 0.4.4's range >=0.24.0,<0.27.0, so the LeRobot venv resolves the same
# version; it adds about 480 MB to the venv, pyarrow included, and about 11 s of install).
pins=(numpy==2.3.5 scikit-learn==1.7.2 pytest==8.4.2 maturin==1.16.0 iceoryx2==0.10.0 prometheus_client==0.26.0 rerun-sdk==0.26.2)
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
