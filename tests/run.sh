#!/usr/bin/env bash
# The test command (README): formatting; every crate's tests in the dev profile (the WGSL kernels on
# a real wgpu adapter when lavapipe is installed); a type-check of the CUDA training build; the browser
# package built and driven in headless Chromium (WebGPU and the CPU fallback, parity with the native
# CLI); the MetaWorld client against a real `nina serve`; the result tables in docs/ against
# docs/results/. Prerequisites are installed by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."

export CARGO_TERM_COLOR=never
# With lavapipe installed the WGSL tests must really run on it: NINA_REQUIRE_ADAPTER=1 makes a missing
# adapter a failure instead of a skip.
if [ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ]; then
  [ -n "${VK_ICD_FILENAMES:-}" ] || export VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
  export NINA_REQUIRE_ADAPTER="${NINA_REQUIRE_ADAPTER:-1}"
fi
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
  XDG_RUNTIME_DIR=$(mktemp -d); chmod 700 "$XDG_RUNTIME_DIR"; export XDG_RUNTIME_DIR
fi

step() { echo; echo "== $* ($(date +%T))"; }
t0=$(date +%s)

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo test --workspace"
cargo test --workspace --locked
# The `nina` binary the integration tests just used (built with the workspace's unified features; a
# separate `cargo run -p nina-cli` would rebuild the runtime with a different feature set).
NINA="${CARGO_TARGET_DIR:-target}/debug/nina"
[ -x "$NINA" ] || { echo "missing $NINA after cargo test"; exit 1; }

step "cargo check -p nina-train --features cuda (offline; burn 0.21's CUDA backend compiles kernels with NVRTC at run time)"
cargo check -p nina-train --features cuda --locked

if command -v chromium > /dev/null && command -v wasm-bindgen > /dev/null && [ -d web/e2e/node_modules ]; then
  step "browser: build the wasm package, drive the page in headless Chromium"
  bash web/build.sh
  parity=$(mktemp --suffix .json)
  "$NINA" sample --model models/lasa-mlp.safetensors --obs 0.5,-0.3 --task 13 --n 2 \
    --seed 7 --no-clamp --backend cpu --json "$parity" --model-url models/lasa-mlp.safetensors
  port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  python3 -m http.server "$port" --bind 127.0.0.1 --directory web/www > /dev/null 2>&1 &
  srv=$!
  trap 'kill $srv 2> /dev/null || true' EXIT
  sleep 1
  NINA_WEB_URL="http://127.0.0.1:$port/" NINA_PARITY_JSON="$parity" node web/e2e/run.mjs
  kill $srv 2> /dev/null || true
else
  echo; echo "== browser test skipped: chromium, wasm-bindgen or web/e2e/node_modules missing (run .ci/run)"
  [ -z "${CI:-}" ] || exit 1
fi

if python3 -c 'import metaworld, msgpack, websockets, packaging' 2> /dev/null; then
  step "MetaWorld smoke test: nina serve (shipped mt10-mlp) + tools/metaworld/eval_client.py, 2 episodes of reach-v3, + protocol.py"
  python3 tools/metaworld/smoke_test.py --nina "$NINA" --model models/mt10-mlp.safetensors
else
  echo; echo "== MetaWorld smoke test skipped: python3 packages metaworld, msgpack, websockets, packaging missing (run .ci/run)"
  [ -z "${CI:-}" ] || exit 1
fi

step "result tables in docs/ match docs/results (tools/results.py --check; standard library only)"
python3 tools/results.py --check

echo; echo "all tests passed in $(( $(date +%s) - t0 )) s"
