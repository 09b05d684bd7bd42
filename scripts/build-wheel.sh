#!/usr/bin/env bash
# Builds the installable wheel of the Python client, distribution `sentinel-robot-monitor` (import
# name `sentinel`): a stripped, optimised abi3 wheel (one file for CPython >= 3.9) tagged
# manylinux_2_34, which maturin checks the extension against (its glibc symbol versions, as
# auditwheel does): pip on any glibc >= 2.34 (Ubuntu 22.04 LTS has 2.35, 24.04 LTS 2.39,
# Debian 12 2.36) accepts it. Prints the wheel's path last.
#   scripts/build-wheel.sh               # into target/wheels
#   WHEEL_DIR=/tmp/w scripts/build-wheel.sh
# SENTINEL_MANYLINUX=manylinux_2_36 (or any policy maturin knows) picks another tag; the build
# machine's glibc must not be newer than the tag allows.
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
"$root/scripts/python-env.sh" >/dev/null
venv="$root/.venv"
out="${WHEEL_DIR:-$root/target/wheels}"
policy="${SENTINEL_MANYLINUX:-manylinux_2_34}"
version="$(sed -n 's/^version = "\(.*\)"$/\1/p' Cargo.toml | head -n 1)"
mkdir -p "$out"
rm -f "$out"/sentinel_robot_monitor-"$version"-*.whl

(cd client-py && "$venv/bin/maturin" build --quiet --release --strip --compatibility "$policy" --auditwheel check --out "$out")

wheel="$(ls -t "$out"/sentinel_robot_monitor-"$version"-*.whl | head -n 1)"
"$venv/bin/python" - "$wheel" <<'PY'
"""Says what the wheel is: tag, size, newest glibc symbol version its extension needs, stripped."""
import os, re, subprocess, sys, tempfile, zipfile

wheel = sys.argv[1]
with zipfile.ZipFile(wheel) as z:
    tag = next(l.split(":", 1)[1].strip() for l in z.read(next(n for n in z.namelist() if n.endswith("WHEEL"))).decode().splitlines() if l.startswith("Tag:"))
    so = next(n for n in z.namelist() if n.endswith(".so"))
    with tempfile.TemporaryDirectory() as d:
        path = z.extract(so, d)
        dynsym = subprocess.run(["objdump", "-T", path], capture_output=True, text=True, check=True).stdout
        sections = subprocess.run(["objdump", "-h", path], capture_output=True, text=True, check=True).stdout
        so_size = os.path.getsize(path)
glibc = sorted({tuple(map(int, v.split("."))) for v in re.findall(r"GLIBC_(\d+\.\d+(?:\.\d+)?)", dynsym)})
newest = ".".join(map(str, glibc[-1])) if glibc else "none"
stripped = ".symtab" not in sections and ".debug_info" not in sections
print(f"wheel {os.path.basename(wheel)}: tag {tag}, {os.path.getsize(wheel) / 1e6:.1f} MB "
      f"(extension {so_size / 1e6:.1f} MB, {'stripped' if stripped else 'NOT stripped'}), newest glibc symbol GLIBC_{newest}",
      file=sys.stderr)
if not stripped:
    sys.exit("the extension is not stripped")
PY
echo "$wheel"
