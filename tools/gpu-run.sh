#!/usr/bin/env bash
# One script for a GPU machine: every adapter and path timed by `nina bench --json` (its outputs checked
# against the reference), the WGSL parity tests on the real adapter, and the CUDA training throughput of
# both NinA kinds at the paper's size, all written to one folder with a description of the machine.
#
#     bash tools/gpu-run.sh [--pack DIR | --bin DIR] [--out DIR] [--quick] [--adapter FILTER]
#
# --pack DIR: a folder made by tools/gpu-pack.sh (xz-compressed binaries; the models and fixtures are the
#   checkout's; for machines with no package registry); --bin DIR: a folder with `nina` (and optionally `nina-train`, `wgsl-tests`), default
#   target/release. --quick: a smoke run for software adapters (0.2 s budgets, batch 1, presets nina-mlp and
#   flower-31m only: the full preset list on lavapipe's burn paths ran past 17 minutes). --adapter: only
#   adapters matching FILTER (as `nina bench --adapter`; e.g. Vulkan, to leave out a GL adapter: Mesa's
#   llvmpipe GL panicked in wgpu-hal here with "Could not lock adapter context"). Steps that cannot run (no CUDA, no test
#   binary, no hardware adapter) say why in the folder's summary and the script goes on; it fails only
#   when a result is wrong (a parity test fails, a bench row mismatches).
# Contributing a result: docs/performance.md ("Contribute a GPU row").
set -uo pipefail
cd "$(dirname "$0")/.."
BIN=target/release; OUT=""; QUICK=""; PACK=""; ADAPTER=()
while [ $# -gt 0 ]; do
  case "$1" in
    --pack) PACK="$2"; shift 2 ;;
    --bin) BIN="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    --quick) QUICK=1; shift ;;
    --adapter) ADAPTER=(--adapter "$2"); shift 2 ;;
    *) echo "unknown argument $1"; exit 2 ;;
  esac
done
# A pack from tools/gpu-pack.sh: its binaries in bin.tar.xz (older packs: one .xz file each); unpacked
# here into a folder of the run's own.
if [ -n "$PACK" ]; then
  [ -d "$PACK" ] || { echo "no pack folder $PACK (tools/gpu-pack.sh makes it)"; exit 2; }
  BIN=$(mktemp -d)
  if [ -f "$PACK/bin.tar.xz" ]; then
    xz -dc "$PACK/bin.tar.xz" | tar -xf - -C "$BIN" || { echo "$PACK/bin.tar.xz does not unpack"; exit 2; }
  else
    for f in "$PACK"/*.xz; do
      [ -e "$f" ] || { echo "$PACK holds neither bin.tar.xz nor .xz binaries (tools/gpu-pack.sh makes them)"; exit 2; }
      xz -dc "$f" > "$BIN/$(basename "$f" .xz)" && chmod +x "$BIN/$(basename "$f" .xz)"
    done
  fi
fi
NINA="$BIN/nina"
[ -x "$NINA" ] || { echo "no nina binary at $NINA (build: cargo build --release -p nina-cli --features burn, or tools/gpu-pack.sh)"; exit 2; }
host=$(hostname 2> /dev/null || echo host)
OUT="${OUT:-gpu-results/$host-$(date -u +%Y%m%dT%H%M%SZ)}"
mkdir -p "$OUT"
MODELS=models; FIXTURES=tests/fixtures/nina
# The checkout's models and fixtures travel with it; a pack that holds its own (older packs) wins.
[ -n "$PACK" ] && [ -d "$PACK/models" ] && MODELS="$PACK/models"
[ -n "$PACK" ] && [ -d "$PACK/fixtures/nina" ] && FIXTURES="$PACK/fixtures/nina"
summary="$OUT/SUMMARY.md"
fail=0
say() { echo "$*" | tee -a "$summary"; }
run() { local name="$1"; shift; echo "== $name: $*"; ( "$@" ) > "$OUT/$name.log" 2>&1; local rc=$?; echo "   exit $rc ($OUT/$name.log)"; return $rc; }

say "# GPU run on $host, $(date -u +%Y-%m-%dT%H:%M:%SZ)"
say ""
say "revision: $(cat "$PACK/REVISION" 2> /dev/null || git describe --always --abbrev=12 --dirty 2> /dev/null || echo unknown); binaries: $BIN"
{
  echo "== uname"; uname -a
  echo "== cpu"; (lscpu 2> /dev/null || grep -m1 'model name' /proc/cpuinfo)
  echo "== memory"; (free -g 2> /dev/null || true)
  echo "== nvidia-smi"; (nvidia-smi 2> /dev/null || echo "no nvidia-smi")
  echo "== nvidia-smi --query"; (nvidia-smi --query-gpu=name,driver_version,memory.total,compute_cap --format=csv 2> /dev/null || true)
  echo "== vulkaninfo --summary"; (vulkaninfo --summary 2> /dev/null || echo "no vulkaninfo")
  echo "== environment"; env | grep -E '^(VK_|WGPU_|CUDA|NINA_)' || true
} > "$OUT/machine.txt" 2>&1

# 1. Adapters.
run adapters "$NINA" adapters --json > /dev/null
"$NINA" adapters --json > "$OUT/adapters.json" 2> /dev/null
"$NINA" adapters >> "$summary" 2>&1
say ""

# 2. Every adapter and path, every NinA preset and FLOWER preset, checked against burn-ndarray.
secs=1.0; batch=1,64; models=nina-mlp,nina-transformer,flower-31m,flower-330m
[ -n "$QUICK" ] && { secs=0.2; batch=1; models=nina-mlp,flower-31m; }
if run bench "$NINA" bench "${ADAPTER[@]}" --models "$models" --seconds "$secs" --batch "$batch" --json "$OUT/bench.json" --svg "$OUT/bench.svg"; then
  say "bench: $OUT/bench.json ($(grep -c '"status": "ok"' "$OUT/bench.json") records ok)"
else
  say "bench: FAILED (see $OUT/bench.log)"; fail=1
fi
if grep -q '"status": "mismatch"' "$OUT/bench.json" 2> /dev/null; then
  say "bench: a path MISMATCHES the reference:"; grep -B16 '"status": "mismatch"' "$OUT/bench.json" | grep -E '"(model|path|adapter|batch)"' | tee -a "$summary"; fail=1
fi
# The shipped models too (they are what users run).
for m in "$MODELS"/lasa-mlp.safetensors "$MODELS"/mt10-mlp.safetensors "$MODELS"/mt10-transformer.safetensors; do
  [ -e "$m" ] || continue
  b=$(basename "$m" .safetensors)
  run "bench-$b" "$NINA" bench "${ADAPTER[@]}" --model "$m" --paths cpu,wgsl --seconds "$secs" --batch "$batch" --json "$OUT/bench-$b.json" || fail=1
done
"$NINA" bench --merge "$OUT"/bench*.json > "$OUT/bench-table.md" 2> /dev/null && say "table: $OUT/bench-table.md"

# 3. The WGSL parity tests on the real adapter (every fixture through the fused kernels and burn-wgpu
#    against the reference outputs and the CPU path). VK_ICD_FILENAMES is left as the machine has it.
if [ -x "$BIN/wgsl-tests" ]; then
  if NINA_REQUIRE_ADAPTER=1 NINA_FIXTURES="$FIXTURES" run wgsl-parity "$BIN/wgsl-tests" --test-threads 1 --nocapture \
      fused_wgsl_matches_reference_and_cpu_on_every_fixture outputs_stay_finite_at_extreme_inputs \
      probe_round_trip_is_exact burn_wgpu_matches_reference; then
    say "wgsl parity: passed ($(grep -o 'test result: ok. [0-9]* passed' "$OUT/wgsl-parity.log"); $OUT/wgsl-parity.log)"
  else
    say "wgsl parity: FAILED ($OUT/wgsl-parity.log)"; fail=1
  fi
else
  say "wgsl parity: skipped (no $BIN/wgsl-tests; tools/gpu-pack.sh builds it)"
fi
# Every kernel against its CPU function, one flow step and sub-block at a time.
if [ -x "$BIN/kernel-tests" ]; then
  if NINA_REQUIRE_ADAPTER=1 NINA_FIXTURES="$FIXTURES" run kernel-parity "$BIN/kernel-tests" --test-threads 1 --nocapture; then
    say "per-kernel parity: passed ($(grep -m1 'checked, per kernel' "$OUT/kernel-parity.log"); $OUT/kernel-parity.log)"
  else
    say "per-kernel parity: FAILED ($OUT/kernel-parity.log)"; fail=1
  fi
else
  say "per-kernel parity: skipped (no $BIN/kernel-tests; tools/gpu-pack.sh builds it)"
fi

# 4. CUDA training throughput, both NinA kinds at the paper's size.
has_libcuda() {
  ( (ldconfig -p || /sbin/ldconfig -p) 2> /dev/null | grep -q 'libcuda\.so' ) && return 0
  for d in ${LD_LIBRARY_PATH:+${LD_LIBRARY_PATH//:/ }} /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/lib/wsl/lib; do
    ls "$d"/libcuda.so* > /dev/null 2>&1 && return 0
  done
  return 1
}
if [ -x "$BIN/nina-train" ] && ! has_libcuda; then
  # nina-train's CUDA backend (cudarc) panics without the driver library; say why instead.
  say "cuda throughput: skipped (no libcuda.so from an NVIDIA driver on this machine)"
elif [ -x "$BIN/nina-train" ]; then
  for kind in nina-mlp nina-transformer; do
    if run "cuda-$kind" "$BIN/nina-train" throughput --device cuda --kind "$kind" --size paper; then
      say "cuda $kind: $(tail -1 "$OUT/cuda-$kind.log")"
    else
      say "cuda $kind: did not run ($(grep -v XDG_RUNTIME_DIR "$OUT/cuda-$kind.log" | grep -m1 -E 'Unable|error|Error|panicked' | cut -c1-200))"
    fi
  done
else
  say "cuda throughput: skipped (no $BIN/nina-train built with --features cuda; tools/gpu-pack.sh packs it with NINA_CUDA=1)"
fi

say ""
[ $fail = 0 ] && say "all results checked: OK" || say "SOME RESULTS ARE WRONG: see above"
echo "results in $OUT"
exit $fail
