#!/usr/bin/env bash
# Builds what tools/gpu-run.sh needs on a GPU machine that has no package registry, and packs it into
# one folder to carry there: stripped release binaries (nina with burn, nina-train with CUDA, the WGSL
# parity and per-kernel test binaries), the shipped models and the reference fixtures.
#
#     bash tools/gpu-pack.sh [OUT_DIR]          # default: gpu-pack/ (about 160 MB: nina 47, nina-train 43, test binaries 37, fixtures 20, models 19)
#     # then on the GPU machine, in the checkout:  bash tools/gpu-run.sh --pack gpu-pack
#
# Release builds of burn take about 30 minutes on 2 cores; CARGO_TARGET_DIR is respected. NINA_NO_CUDA=1
# leaves nina-train out (the CUDA throughput rows are then skipped on the GPU machine).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-gpu-pack}"
T="${CARGO_TARGET_DIR:-target}"
mkdir -p "$OUT/bin"
echo "== cargo build --release -p nina-cli --features burn"
cargo build --release --locked -p nina-cli --features burn
cp "$T/release/nina" "$OUT/bin/nina"
if [ -z "${NINA_NO_CUDA:-}" ]; then
  echo "== cargo build --release -p nina-train --features cuda (NVRTC is loaded at run time: builds without CUDA here)"
  cargo build --release --locked -p nina-train --features cuda
  cp "$T/release/nina-train" "$OUT/bin/nina-train"
fi
echo "== the WGSL test binaries (cargo test --release --test wgsl --test kernels --no-run)"
cargo test --release --locked -p nina-runtime --test wgsl --test kernels --no-run --message-format=json 2> /dev/null \
  | python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m.get("target", {}).get("name") in ("wgsl", "kernels"):
        print(m["target"]["name"], m["executable"])' > "$OUT/.tests"
while read -r name exe; do
  [ "$name" = wgsl ] && cp "$exe" "$OUT/bin/wgsl-tests"
  [ "$name" = kernels ] && cp "$exe" "$OUT/bin/kernel-tests"
done < "$OUT/.tests"
rm -f "$OUT/.tests"
[ -x "$OUT/bin/wgsl-tests" ] && [ -x "$OUT/bin/kernel-tests" ] || { echo "the WGSL test binaries were not found"; exit 1; }
strip "$OUT"/bin/* 2> /dev/null || true
mkdir -p "$OUT/models" "$OUT/fixtures"
cp models/*.safetensors "$OUT/models/"
cp -r tests/fixtures/nina "$OUT/fixtures/"
git describe --always --abbrev=12 --dirty > "$OUT/REVISION" 2> /dev/null || echo unknown > "$OUT/REVISION"
du -sh "$OUT"
echo "packed $OUT (revision $(cat "$OUT/REVISION"))"
