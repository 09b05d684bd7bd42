#!/usr/bin/env bash
# Check latency with the VLM monitor off, then on with its server hanging (every query asks the
# model; the request never gets an answer), side by side. Usage:
#   scripts/vlm-latency.sh [QUERIES] [PROFILE]      # defaults: 300, release
# Needs the built sentineld and synthetic_policy example of PROFILE:
#   cargo build --release -p sentineld && cargo build --release -p sentinel-client --example synthetic_policy
set -euo pipefail
queries=${1:-300}
profile=${2:-release}
root=$(cd "$(dirname "$0")/.." && pwd)
bin="$root/target/$profile"
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT

# A TCP server that accepts connections and never answers: the VLM request hangs until its timeout.
python3 - "$work/port" <<'PY' &
import socket, sys
s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("127.0.0.1", 0)); s.listen(64)
open(sys.argv[1], "w").write(str(s.getsockname()[1]))
held = []
while True:
    held.append(s.accept()[0])
PY
for _ in $(seq 50); do [ -s "$work/port" ] && break; sleep 0.1; done
port=$(cat "$work/port")
cat > "$work/vlm.toml" <<TOML
[provider]
kind = "openai_compatible"
base_url = "http://127.0.0.1:$port/v1"
model = "hanging-test-model"
[retry]
timeout_s = 600
retries = 0
[task]
schedule = "every_query"
calls_per_episode = 1000
TOML

run() { # NAME LABEL VLM_CONFIG
    local prefix="sentinel-vlm-latency-$$-$1"
    printf '[service]\nprefix = "%s"\n[tasks]\ndir = ""\ncalibration_dir = ""\n[vlm]\nconfig = "%s"\n' \
        "$prefix" "$3" > "$work/$1.toml"
    "$bin/sentineld" --config "$work/$1.toml" 2> "$work/$1.log" &
    local daemon=$!
    sleep 1
    printf '%-26s' "VLM $2:"
    "$bin/examples/synthetic_policy" --prefix "$prefix" --quiet --queries "$queries" --back-to-back --frames 2>&1 \
        | grep "queries:" || { cat "$work/$1.log"; exit 1; }
    kill -TERM "$daemon"; wait "$daemon" || true
}
run off "off" ""
run on "on, server hanging" "$work/vlm.toml"
grep -q "VLM monitor started" "$work/on.log" || { echo "the VLM monitor did not start:"; cat "$work/on.log"; exit 1; }
