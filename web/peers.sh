#!/usr/bin/env bash
# The benchmark page's peers (web/www/bench.html): onnxruntime-web's runtime files, from the pinned
# npm package in web/e2e (`npm ci` there), into web/www/ort/, and the ONNX graphs of the page's models,
# exported from the same weights by tools/onnx_export.py (unclamped, as the page compares them), into
# web/www/onnx/. Both folders are build outputs (.gitignore). The presets' graphs are of seed 0's
# weights, the page's default seed.
#   bash web/peers.sh NINA PYTHON    (NINA: a nina binary for `nina convert`; PYTHON: one with onnx)
set -euo pipefail
cd "$(dirname "$0")/.."
NINA=${1:?usage: web/peers.sh NINA PYTHON}
PY=${2:?usage: web/peers.sh NINA PYTHON}
ORT=web/e2e/node_modules/onnxruntime-web
[ -f "$ORT/package.json" ] || { echo "no $ORT: run (cd web/e2e && npm ci)"; exit 1; }
mkdir -p web/www/ort web/www/onnx
# The wasm provider's bundle and its module, the WebGPU provider's bundle and its module (ort's own
# file names, which its loaders ask for).
for f in ort.wasm.min.mjs ort-wasm-simd-threaded.mjs ort-wasm-simd-threaded.wasm \
         ort.webgpu.min.mjs ort-wasm-simd-threaded.asyncify.mjs ort-wasm-simd-threaded.asyncify.wasm; do
  cp "$ORT/dist/$f" web/www/ort/
done
"$PY" -c 'import json,sys; print(json.load(open(sys.argv[1]))["version"])' "$ORT/package.json" > web/www/ort/VERSION
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for m in nina-mlp nina-transformer; do
  "$NINA" convert --model "$m" --output "$tmp/$m.safetensors" > /dev/null 2> "$tmp/log" || { cat "$tmp/log"; exit 1; }
  "$PY" tools/onnx_export.py "$tmp/$m.safetensors" --no-clamp --out "web/www/onnx/$m.onnx" > /dev/null
done
for m in lasa-mlp lasa-transformer; do
  "$PY" tools/onnx_export.py "models/$m.safetensors" --no-clamp --out "web/www/onnx/$m.onnx" > /dev/null
done
echo "web/www/ort: onnxruntime-web $(cat web/www/ort/VERSION), $(du -sb web/www/ort | cut -f1) bytes; web/www/onnx: $(ls web/www/onnx | tr '\n' ' ')($(du -sb web/www/onnx | cut -f1) bytes)"
