#!/usr/bin/env bash
# Builds what tools/gpu-run.sh needs on a GPU machine that has no package registry and packs it into one
# folder to carry there: the release binaries (nina with burn, the WGSL parity and per-kernel test
# binaries; with NINA_CUDA=1 also nina-train with CUDA), stripped, in one tar compressed with `xz -9`
# (one archive, so the code the binaries share is stored about once: 10.0 MiB for the three on
# 2026-12-24, where each alone compressed came to 14.4). Models and fixtures are not packed: the
# checkout travels with the pack and gpu-run.sh reads its models/ and tests/fixtures/.
#
#     bash tools/gpu-pack.sh [OUT_DIR]          # default: gpu-pack/ (gitignored)
#     # then on the GPU machine, in the checkout:  bash tools/gpu-run.sh --pack gpu-pack
#
# The GPU machine takes at most 64 MiB in all: the checkout's travelling files (tracked and untracked
# files git does not ignore) plus the carried pack. This script adds the two up and fails, naming the
# largest parts of each, when they pass NINA_GPU_BUDGET_MIB (default 64), so a run is not lost to its
# size there. The checkout is about 53 MiB, so the default pack leaves nina-train out (gpu-run.sh then
# skips the CUDA throughput rows, saying why): with it (NINA_CUDA=1) the pack is about 17 MiB and the
# whole about 70, past the limit, until the checkout sheds 7 MiB more. NINA_LEAN=1 packs the lean nina
# (no burn: the fused WGSL and CPU paths, no burn-wgpu rows) instead.
# Release builds of burn take about 30 minutes on 2 cores; CARGO_TARGET_DIR is respected.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-gpu-pack}"
T="${CARGO_TARGET_DIR:-target}"
BUDGET_MIB="${NINA_GPU_BUDGET_MIB:-64}"
stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT
rm -rf "$OUT"
mkdir -p "$OUT"

if [ -n "${NINA_LEAN:-}" ]; then
  echo "== cargo build --release -p nina-cli (lean: no burn)"
  cargo build --release --locked -p nina-cli
else
  echo "== cargo build --release -p nina-cli --features burn"
  cargo build --release --locked -p nina-cli --features burn
fi
cp "$T/release/nina" "$stage/nina"
if [ -n "${NINA_CUDA:-}" ]; then
  echo "== cargo build --release -p nina-train --features cuda (NVRTC is loaded at run time: builds without CUDA here)"
  cargo build --release --locked -p nina-train --features cuda
  cp "$T/release/nina-train" "$stage/nina-train"
fi
echo "== the WGSL test binaries (cargo test --release --test wgsl --test kernels --no-run)"
cargo test --release --locked -p nina-runtime --test wgsl --test kernels --no-run --message-format=json 2> /dev/null \
  | python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m.get("target", {}).get("name") in ("wgsl", "kernels"):
        print(m["target"]["name"], m["executable"])' > "$stage/.tests"
while read -r name exe; do
  [ "$name" = wgsl ] && cp "$exe" "$stage/wgsl-tests"
  [ "$name" = kernels ] && cp "$exe" "$stage/kernel-tests"
done < "$stage/.tests"
rm -f "$stage/.tests"
[ -x "$stage/wgsl-tests" ] && [ -x "$stage/kernel-tests" ] || { echo "the WGSL test binaries were not found"; exit 1; }
strip "$stage"/*
for f in "$stage"/*; do echo "   $(basename "$f"): $(du -m "$f" | cut -f1) MB stripped"; done
echo "== tar | xz -9 (one thread: one stream, so the binaries' shared code is found across them)"
(cd "$stage" && tar -cf - -- *) | xz -9 -T1 > "$OUT/bin.tar.xz"
git describe --always --abbrev=12 --dirty > "$OUT/REVISION" 2> /dev/null || echo unknown > "$OUT/REVISION"

# What travels: the checkout's files (as the GPU tool counts them) and the pack.
mib() { awk -v b="$1" 'BEGIN { printf "%.1f", b / 1048576 }'; }
tree_list=$(mktemp)
git ls-files -z -co --exclude-standard | xargs -0 -r du -b --apparent-size 2> /dev/null | sort -rn > "$tree_list" || true
tree_bytes=$(awk '{s += $1} END {print s + 0}' "$tree_list")
pack_bytes=$(du -cb "$OUT"/* | tail -1 | cut -f1)
total=$((tree_bytes + pack_bytes))
budget=$((BUDGET_MIB * 1048576))
echo "pack $OUT: $(mib "$pack_bytes") MiB"
(cd "$OUT" && du -b ./* | sort -rn | while read -r b f; do echo "  $(mib "$b") MiB  ${f#./}"; done)
echo "checkout (tracked and untracked-not-ignored files): $(mib "$tree_bytes") MiB; with the pack $(mib "$total") MiB of the GPU machine's $BUDGET_MIB MiB"
if [ "$total" -gt "$budget" ]; then
  echo "TOO LARGE by $(mib $((total - budget))) MiB: the GPU machine would refuse it. The checkout's largest files:"
  head -12 "$tree_list" | while read -r b f; do echo "  $(mib "$b") MiB  $f"; done
  echo "Pack less (leave NINA_CUDA unset, or NINA_LEAN=1) or make the checkout smaller."
  rm -f "$tree_list"
  exit 1
fi
rm -f "$tree_list"
echo "packed $OUT (revision $(cat "$OUT/REVISION")); carry it with the checkout: run(carry=[\"$OUT\"], command=\"bash tools/gpu-run.sh --pack $OUT\")"
