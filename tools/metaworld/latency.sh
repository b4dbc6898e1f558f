#!/usr/bin/env bash
# Same-host MT10 (or MT50: SUITE=mt50) server latency (docs/metaworld.md): serves each policy in turn on
# 127.0.0.1 and runs 3 episodes each of reach, drawer-close and window-open through the evaluation
# client, then prints each report's server-side median per task. Run it on a quiet machine (stop
# trainings first: `pkill -STOP -x nina-train`, then `-CONT`).
#
#   bash tools/metaworld/latency.sh [OUTDIR] [TAG] ["NAME BACKEND MODEL" ...]
#
# OUTDIR defaults to runs/latency, TAG to today's date; without specs it measures the four below. The
# K=12 A/B of docs/metaworld.md: ... latency.sh runs/latency-f12 2026-12-17 "flower burn-ndarray
# models/mt10-flower.safetensors" "transformer cpu models/mt10-transformer.safetensors" "transformer-f12
# cpu runs/mt10-transformer-f12-d0-12k/model.safetensors".
#
# MT50: SUITE=mt50 bash tools/metaworld/latency.sh runs/latency-mt50 2026-12-22 "mlp cpu models/mt50-mlp-100ep.safetensors" ...
#
# Needs target/release/nina (cargo build --release -p nina-cli; --features burn for FLOWER and the MSE
# head) and the client's Python packages (.venv's interpreter when there is one).
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-runs/latency}
tag=${2:-$(date +%Y-%m-%d)}
nina=target/release/nina
suite=${SUITE:-mt10}
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python
[ -x "$nina" ] || { echo "missing $nina: cargo build --release -p nina-cli" >&2; exit 1; }
shift $(( $# < 2 ? $# : 2 ))
mkdir -p "$out"
port=8801
# name backend model
specs=(
  "flower burn-ndarray models/mt10-flower.safetensors"
  "mlp cpu models/mt10-mlp.safetensors"
  "transformer cpu models/mt10-transformer.safetensors"
  "transformer burn-ndarray models/mt10-transformer.safetensors"
)
[ $# -gt 0 ] && specs=("$@")
for spec in "${specs[@]}"; do
  read -r name backend model <<< "$spec"
  log="$out/serve-$name-$backend.log"
  "$nina" serve --model "$model" --backend "$backend" --port "$port" > "$log" 2>&1 &
  pid=$!
  for _ in $(seq 100); do grep -q "listening on" "$log" && break; sleep 0.1; done
  grep -q "listening on" "$log" || { kill "$pid"; echo "nina serve did not start: $log" >&2; exit 1; }
  report="$out/$suite-$name-$backend-latency-$tag.json"
  "$PY" tools/metaworld/eval_client.py --url "ws://127.0.0.1:$port/ws" --episodes 3 --suite "$suite" \
    --tasks reach-v3,drawer-close-v3,window-open-v3 --out "$report" > "$out/eval-$name-$backend.log"
  kill "$pid"; wait "$pid" 2> /dev/null || true
  "$PY" -c '
import json, sys
d = json.load(open(sys.argv[1]))
med = ", ".join("%s %.3f" % (t, v["server_latency"]["median_ms"]) for t, v in d["tasks"].items())
print("%-12s %-13s server median ms: %s" % (sys.argv[2], sys.argv[3], med))' "$report" "$name" "$backend"
  port=$((port + 1))
done
