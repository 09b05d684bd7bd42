#!/usr/bin/env bash
# Fetches the MuJoCo C library that mujoco-rs links to (libmujoco.so from the PyPI `mujoco`
# wheel of the matching version) into .mujoco/lib/ (git-ignored), and makes sure EGL/Mesa
# is present for headless rendering. Idempotent: does nothing when the library is there.
set -euo pipefail

VERSION="3.17.0"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
LIB_DIR="$ROOT/.mujoco/lib"
CACHE="$ROOT/.mujoco/cache"
SO="libmujoco.so.$VERSION"

if [[ -f "$LIB_DIR/$SO" && -L "$LIB_DIR/libmujoco.so" ]]; then
    echo "mujoco $VERSION: $LIB_DIR/$SO (present)"
else
    mkdir -p "$LIB_DIR" "$CACHE"
    shopt -s nullglob
    wheels=("$CACHE"/mujoco-"$VERSION"-*.whl)
    if (( ${#wheels[@]} == 0 )); then
        python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$CACHE" "mujoco==$VERSION"
        wheels=("$CACHE"/mujoco-"$VERSION"-*.whl)
    fi
    (( ${#wheels[@]} > 0 )) || { echo "error: no mujoco $VERSION wheel in $CACHE" >&2; exit 1; }
    # A wheel is a zip file; python's zipfile needs no unzip binary.
    python3 - "${wheels[0]}" "$LIB_DIR" "$SO" <<'PY'
import sys, zipfile, os, shutil
wheel, out, so = sys.argv[1:]
with zipfile.ZipFile(wheel) as z, z.open(f"mujoco/{so}") as src, open(os.path.join(out, so + ".tmp"), "wb") as dst:
    shutil.copyfileobj(src, dst)
os.replace(os.path.join(out, so + ".tmp"), os.path.join(out, so))
PY
    ln -sfn "$SO" "$LIB_DIR/libmujoco.so"
    echo "mujoco $VERSION: extracted $LIB_DIR/$SO"
fi

# Headless rendering goes through EGL with Mesa's llvmpipe.
if ! ldconfig -p | grep -q 'libEGL.so.1' || ! ldconfig -p | grep -q 'libEGL_mesa'; then
    echo "EGL/Mesa missing; installing libegl1 libegl-mesa0 libgl1-mesa-dri"
    SUDO=""
    [[ $(id -u) -ne 0 ]] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri
fi
