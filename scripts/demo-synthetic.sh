#!/usr/bin/env bash
# Sentinel without the simulator, set up from scratch: on recorded rollouts, then live.
#  1. the offline tools end to end (scripts/demo-offline.sh): synthetic PushT episodes are
#     scored, 50 successes calibrate the conformal thresholds, 60 test episodes are evaluated;
#  2. the daemon live: a real `sentineld` (private service prefix) watches a synthetic 10 Hz
#     policy through shared memory, calibrated from recordings of its own successful runs, and
#     raises the alarm once the policy turns erratic.
# The main job, with a simulated robot and a trained diffusion policy, is scripts/demo.sh.
#   scripts/demo-synthetic.sh [--quick]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
quick=0
[[ "${1:-}" == "--quick" ]] && quick=1

"$root/scripts/setup.sh"
[[ -n "${SENTINEL_DEMO_LIVE_ONLY:-}" ]] || "$root/scripts/demo-offline.sh"

echo
echo "== live: building sentineld, the sentinel CLI and the synthetic policy (release)"
cargo build --release --quiet -p sentineld --bins
cargo build --release --quiet -p sentinel-cli --no-default-features --bins
cargo build --release --quiet -p sentinel-client --example synthetic_policy
bin="${CARGO_TARGET_DIR:-$root/target}/release"
out="$root/examples-out/live"
rm -rf "$out" && mkdir -p "$out/recordings" "$out/calibration"
prefix="sentinel-demo-$$"
cat > "$out/sentineld.toml" <<TOML
[service]
prefix = "$prefix"
[tasks]
calibration_dir = "$out/calibration"
[recording]
dir = "$out/recordings"
TOML
"$bin/sentineld" --config "$out/sentineld.toml" > "$out/sentineld.log" 2>&1 &
daemon=$!
trap 'kill $daemon 2>/dev/null || true' EXIT
sleep 1

runs=$(( quick ? 12 : 30 ))
echo "== live: $runs successful synthetic episodes at 10 Hz, recorded by the daemon"
for seed in $(seq 1 "$runs"); do
    "$bin/examples/synthetic_policy" --prefix "$prefix" --task synthetic --queries 30 --rate-hz 50 \
        --seed "$seed" --success true --quiet
done
sleep 1
"$bin/sentinel" status --prefix "$prefix" || true
echo "== live: calibrating from the recordings"
"$bin/sentinel" calibrate "$out/recordings/synthetic" --delta 0.1 --out "$out/calibration/synthetic.toml"
kill -HUP $daemon
sleep 1
echo "== live: a policy that turns erratic at query 15 (one line per verdict)"
"$bin/examples/synthetic_policy" --prefix "$prefix" --task synthetic --queries 30 --rate-hz 10 \
    --seed 999 --drift-at 15 --success false
