#!/usr/bin/env bash
# The offline tools end to end on synthetic PushT episodes:
#   Python env -> build `sentinel` -> generate episodes -> score one -> calibrate -> evaluate (+ plots).
# Everything it writes goes to examples-out/ (git-ignored).
#   scripts/demo-offline.sh            # PushT preset
#   TASK=close_box scripts/demo-offline.sh
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
task="${TASK:-pusht}"
out="examples-out"

python="$(scripts/python-env.sh)"
echo "== building sentinel (release)"
cargo build --release --quiet -p sentinel-cli --no-default-features --bin sentinel
sentinel="${CARGO_TARGET_DIR:-$root/target}/release/sentinel"

echo "== generating synthetic $task episodes"
"$python" scripts/make-example-episodes.py --task "$task" --out "$out/$task/calibration" --successes 50 --seed 0
"$python" scripts/make-example-episodes.py --task "$task" --out "$out/$task/test" --successes 30 --failures 30 --seed 1

echo
echo "== sentinel score $out/$task/test/failure-030 --task $task  (first and last queries)"
# Captured first: `head` in a pipe reads ahead a whole buffer, leaving `tail` nothing.
scored="$("$sentinel" score "$out/$task/test/failure-030" --task "$task")"
head -n 8 <<<"$scored"
echo "..."
tail -n 10 <<<"$scored"

echo
echo "== sentinel calibrate $out/$task/calibration --task $task --delta 0.05 --out $out/$task/calibration.toml"
"$sentinel" calibrate "$out/$task/calibration" --task "$task" --delta 0.05 --out "$out/$task/calibration.toml"

echo
echo "== sentinel evaluate --calibration $out/$task/calibration.toml $out/$task/test --json ... --plots ..."
"$sentinel" evaluate --calibration "$out/$task/calibration.toml" "$out/$task/test" \
    --json "$out/$task/evaluation.json" --plots "$out/$task/plots"
