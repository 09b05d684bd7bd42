#!/usr/bin/env bash
# Builds the installable wheel of distribution `sentinel-robot-monitor` (import name `sentinel`):
# a stripped, optimised abi3 wheel (one file for CPython >= 3.9) tagged manylinux_2_34 that holds
# the Python client AND the two programs a Python user needs, `sentineld` (the daemon) and
# `sentinel` (the CLI, built without the MuJoCo demo: `--no-default-features`). pip installs the
# programs into the environment's bin/ (on its PATH), so nothing needs a Rust toolchain where the
# wheel is installed. maturin checks the extension against the manylinux policy (its glibc
# symbol versions, as auditwheel does); this script checks the two programs the same way (glibc
# symbol versions within the tag, only the libraries the manylinux policy allows, stripped).
# pip on any glibc >= 2.34 (Ubuntu 22.04 LTS has 2.35, 24.04 LTS 2.39, Debian 12 2.36) accepts it.
# Prints the wheel's path last.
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

# The programs, release-built and stripped, staged where maturin looks for a wheel's data
# directory: `<module-name>.data/` next to pyproject.toml (module-name `sentinel._native`); what
# is under its `scripts/` goes into the wheel's `sentinel_robot_monitor-<v>.data/scripts/`, which
# pip installs into bin/. The folder exists only during this build (git-ignored; removed on
# exit) so `maturin develop` and `pip install ./client-py` never pick up stale programs; it is
# found by maturin's convention rather than named in pyproject.toml because a named data
# directory must exist for every build, also from a source checkout that has no programs built.
stage="$root/client-py/sentinel._native.data"
rm -rf "$stage"
trap 'rm -rf "$stage"' EXIT
mkdir -p "$stage/scripts"
cargo build --quiet --release -p sentineld --bin sentineld
cp target/release/sentineld "$stage/scripts/sentineld"
# The CLI's plots (plotters' `ttf`, through font-kit) link fontconfig and freetype, which are not
# in the manylinux policy: for the wheel, fontconfig is loaded with dlopen when a plot needs a
# system font (RUST_FONTCONFIG_DLOPEN) and freetype is compiled in from its bundled sources
# (FREETYPE2_NO_PKG_CONFIG). Built in target/release beside sentineld and the extension, so the
# dependencies they share are compiled once (a clean clone's CI run compiled them twice, in a
# target folder of its own, 5 to 7 min). Two costs of that: target/release/sentinel is then
# this build, without the demo, until the next default build (scripts/demo.sh makes one), and
# the settings above rebuild the font crates (about a minute) whenever a build there switches
# between them and the default.
RUST_FONTCONFIG_DLOPEN=1 FREETYPE2_NO_PKG_CONFIG=1 \
    cargo build --quiet --release -p sentinel-cli --no-default-features --bin sentinel
cp target/release/sentinel "$stage/scripts/sentinel"
strip --strip-all "$stage/scripts/sentineld" "$stage/scripts/sentinel"
chmod 0755 "$stage/scripts/sentineld" "$stage/scripts/sentinel"

(cd client-py && "$venv/bin/maturin" build --quiet --release --strip --compatibility "$policy" --auditwheel check --out "$out")

wheel="$(ls -t "$out"/sentinel_robot_monitor-"$version"-*.whl | head -n 1)"
"$venv/bin/python" - "$wheel" "$policy" <<'PY'
"""Says what the wheel is (tag, size, newest glibc symbol version, stripped) and checks each
native file in it: the extension and the two programs, stripped, within the manylinux tag's
glibc, linking only libraries the manylinux policy allows, the programs executable."""
import os, re, subprocess, sys, tempfile, zipfile

wheel, policy = sys.argv[1], sys.argv[2]
limit = tuple(map(int, re.fullmatch(r"manylinux_(\d+)_(\d+)", policy).groups()))
# PEP 600 / auditwheel's manylinux whitelist (the libraries every glibc system has).
allowed = {"libc.so.6", "libm.so.6", "libgcc_s.so.1", "libpthread.so.0", "libdl.so.2", "librt.so.1",
           "libstdc++.so.6", "ld-linux-x86-64.so.2", "libutil.so.1", "libresolv.so.2"}
problems, lines = [], []
with zipfile.ZipFile(wheel) as z:
    names = z.namelist()
    tag = next(l.split(":", 1)[1].strip() for l in z.read(next(n for n in names if n.endswith("WHEEL"))).decode().splitlines() if l.startswith("Tag:"))
    data = next((n.split("/")[0] for n in names if ".data/scripts/" in n), None)
    programs = [f"{data}/scripts/{p}" for p in ("sentineld", "sentinel")] if data else []
    for p in ("sentineld", "sentinel"):
        if not any(n.endswith(f".data/scripts/{p}") for n in names):
            problems.append(f"the wheel has no {p} program (<dist>.data/scripts/{p})")
    natives = [next(n for n in names if n.endswith(".so"))] + [p for p in programs if p in names]
    with tempfile.TemporaryDirectory() as d:
        for member in natives:
            path = z.extract(member, d)
            dynsym = subprocess.run(["objdump", "-T", path], capture_output=True, text=True, check=True).stdout
            headers = subprocess.run(["objdump", "-hp", path], capture_output=True, text=True, check=True).stdout
            glibc = sorted({tuple(map(int, v.split("."))) for v in re.findall(r"GLIBC_(\d+\.\d+(?:\.\d+)?)", dynsym)})
            needed = set(re.findall(r"NEEDED\s+(\S+)", headers))
            stripped = ".symtab" not in headers and ".debug_info" not in headers
            newest = ".".join(map(str, glibc[-1])) if glibc else "none"
            base = os.path.basename(member)
            lines.append(f"  {base}: {os.path.getsize(path) / 1e6:.1f} MB, {'stripped' if stripped else 'NOT stripped'}, "
                         f"newest glibc symbol GLIBC_{newest}, links {', '.join(sorted(needed))}")
            if not stripped:
                problems.append(f"{base} is not stripped")
            if glibc and glibc[-1][:2] > limit:
                problems.append(f"{base} needs GLIBC_{newest}, newer than {policy} allows")
            if needed - allowed:
                problems.append(f"{base} links {', '.join(sorted(needed - allowed))}, outside the manylinux policy")
            if member in programs and not (z.getinfo(member).external_attr >> 16) & 0o111:
                problems.append(f"{base} is not executable in the wheel")
print(f"wheel {os.path.basename(wheel)}: tag {tag}, {os.path.getsize(wheel) / 1e6:.1f} MB", file=sys.stderr)
print("\n".join(lines), file=sys.stderr)
if problems:
    sys.exit("the wheel is not right: " + "; ".join(problems))
PY
echo "$wheel"
