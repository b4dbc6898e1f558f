#!/usr/bin/env bash
# The test command (README): formatting; every crate's tests in the dev profile (the WGSL kernels on a
# real wgpu adapter when lavapipe is installed; the burn paths included); the lean CLI (no burn) built
# and run; a type-check of the CUDA training build; the Python package installed the README's way and
# its tests; the browser package built and driven in headless Chromium (WebGPU and the CPU fallback,
# parity with the native CLI, the benchmark page with onnxruntime-web beside nina) and the npm package in
# a bundled app; the MetaWorld client against a real `nina serve`;
# a small load test of the server; the docs' result tables against the raw reports. Prerequisites are
# installed by .ci/run.
set -euo pipefail
cd "$(dirname "$0")/.."

export CARGO_TERM_COLOR=never
# With lavapipe installed the WGSL tests must really run on it: NINA_REQUIRE_ADAPTER=1 makes a missing
# adapter a failure instead of a skip.
if [ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ]; then
  [ -n "${VK_ICD_FILENAMES:-}" ] || export VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
  export NINA_REQUIRE_ADAPTER="${NINA_REQUIRE_ADAPTER:-1}"
fi
# node >= 20 from .ci/run's fallback, if it installed one.
[ -x .tools/node/node_modules/.bin/node ] && export PATH="$PWD/.tools/node/node_modules/.bin:$PATH"
# The Python packages live in .venv (.ci/run); without it, the interpreter on PATH.
PY=python3; [ -x .venv/bin/python ] && PY=.venv/bin/python

step() { echo; echo "== $* ($(date +%T))"; }
t0=$(date +%s)

step "cargo fmt --check"
cargo fmt --all -- --check

step "cargo test --workspace (the full build: --features nina-cli/burn)"
cargo test --workspace --locked --features nina-cli/burn
# The `nina` binary the integration tests just used (the full one, with burn), kept apart from the lean
# build below, which writes the same path.
T="${CARGO_TARGET_DIR:-target}"
[ -x "$T/debug/nina" ] || { echo "missing $T/debug/nina after cargo test"; exit 1; }
cp "$T/debug/nina" "$T/debug/nina-full"
NINA="$T/debug/nina-full"
ROOT_NINA=$(realpath "$NINA")

step "the lean CLI (the README's first command: no burn) builds and runs"
cargo build -p nina-cli --locked
out=$("$T/debug/nina" sample --model models/lasa-mlp.safetensors --obs 0.5,-0.3 --task 13 --n 2 --seed 7 2>&1)
echo "$out" | head -4
if echo "$out" | grep -q '^error'; then echo "the lean nina printed an error line"; exit 1; fi
echo "$out" | grep -q 'sample 1: log p' || { echo "the lean nina printed no samples"; exit 1; }
note=$("$T/debug/nina" bench --models nina-mlp,flower-31m --paths cpu,burn-ndarray --batch 1 --runs 3 2>&1)
echo "$note" | grep -q 'built without burn' || { echo "the lean bench did not say what it left out: $note"; exit 1; }
lean=$("$T/debug/nina" serve --model models/mt10-flower.safetensors --port 0 2>&1 || true)
echo "$lean" | grep -q 'features burn' || { echo "the lean serve did not say how to get burn: $lean"; exit 1; }

step "cargo check -p nina-train --features cuda (offline; burn 0.21's CUDA backend compiles kernels with NVRTC at run time)"
cargo check -p nina-train --features cuda --locked

step "cargo doc --no-deps -p nina-runtime with warnings as errors (#![warn(missing_docs)]: every public item documented)"
RUSTDOCFLAGS="-D warnings" cargo doc --no-deps -p nina-runtime --locked

step "cargo package: nina-runtime, nina-cli and nina-train, each compiled from its packaged files alone"
# The kernels, nina view's demonstrations and the shared flag parsers reach the packages through links
# (runtime/shaders, native/src/view/lasa_demos.json, train/src/flags.rs); nina-web and nina-python are
# published as the npm and Python packages, not as crates. The three .crate files are unpacked into one
# scratch workspace (nina-runtime patched to its unpacked package, so the other two build on it, not on
# runtime/) with this workspace's lock file, profiles and vendored burn crates, and type-checked there:
# a file a package lacks (a kernel, an include_str!, a module) fails here. `cargo package`'s own verify
# (a full build of each crate in a workspace of its own) took 6.5 min here beside a training, a build in
# the scratch workspace 8.6 min (it reuses nothing of the test build: other features), this check 5.2.
cargo package --allow-dirty --no-verify -p nina-runtime -p nina-cli -p nina-train
VERSION=$(sed -n '/^\[workspace.package\]/,/^\[/s/^version = "\(.*\)"/\1/p' Cargo.toml)
verify=$(realpath -m "$T/package-verify")
rm -rf "$verify" && mkdir -p "$verify"
for c in nina-runtime nina-cli nina-train; do tar xzf "$T/package/$c-$VERSION.crate" -C "$verify"; done
for c in nina-runtime-$VERSION/shaders/mlp_flow.wgsl nina-cli-$VERSION/src/view/lasa_demos.json nina-train-$VERSION/src/flags.rs; do
  [ -f "$verify/$c" ] && [ ! -L "$verify/$c" ] || { echo "$c is not in its package"; exit 1; }
done
{
  echo '[workspace]'
  echo "members = [\"nina-runtime-$VERSION\", \"nina-cli-$VERSION\", \"nina-train-$VERSION\"]"
  echo 'resolver = "2"'
  echo '[patch.crates-io]'
  echo "nina-runtime = { path = \"nina-runtime-$VERSION\" }"
  sed -n '/^\[patch.crates-io\]/,$p' Cargo.toml | grep -E '^burn-[a-z]+ = ' | sed "s|path = \"|path = \"$PWD/|"
  sed -n '/^\[profile/,/^\[patch/p' Cargo.toml | grep -v -e '^\[patch' -e '^#'
} > "$verify/Cargo.toml"
cp Cargo.lock "$verify/Cargo.lock"
CARGO_TARGET_DIR=$(realpath -m "$T") cargo check --offline --manifest-path "$verify/Cargo.toml" --workspace --features nina-cli/burn
echo "the three packages compile from their own files"

# macOS (Metal) and Windows (DX12, Vulkan): type-checked here; linking and running there are not
# (README, "What it runs on"). Both targets in one cargo call, so their crates share the two cores.
targets=()
for target in aarch64-apple-darwin x86_64-pc-windows-gnu; do
  if rustup target list --installed 2> /dev/null | grep -qx "$target"; then
    targets+=(--target "$target")
  else
    echo; echo "== cargo check for $target skipped: rustup target add $target (run .ci/run)"
    [ -z "${CI:-}" ] || exit 1
  fi
done
if [ ${#targets[@]} -gt 0 ]; then
  step "cargo check ${targets[*]}: nina-runtime and nina-cli (window, burn), the Python extension (abi3)"
  cargo check --locked "${targets[@]}" -p nina-runtime -p nina-cli --features nina-cli/burn
  PYO3_CROSS_PYTHON_VERSION=3.9 cargo check --locked "${targets[@]}" -p nina-python
fi

if [ -x .venv/bin/python ]; then
  step "Python package: one abi3 wheel (maturin build --release), installed into a clean venv with no Rust toolchain on PATH, and into .venv; pytest python/tests against the installed wheel"
  wheels=$(realpath -m "$T/wheels")
  rm -rf "$wheels"
  (cd python && ../.venv/bin/maturin build --release --locked --out "$wheels")
  wheel=$(ls "$wheels"/nina-*-cp39-abi3-*.whl)
  echo "built $wheel ($(du -h "$wheel" | cut -f1))"
  clean=$(mktemp -d)
  python3 -m venv "$clean/venv"
  # No cargo, rustc or maturin on PATH: the wheel must install and import without a toolchain.
  nocargo=$(echo "$PATH" | tr ':' '\n' | grep -v -e '\.cargo' -e '\.venv' | paste -sd: -)
  PATH="$nocargo" "$clean/venv/bin/python" -m pip install -q "$wheel" pytest
  ! PATH="$nocargo" command -v cargo > /dev/null || { echo "cargo is still on PATH"; exit 1; }
  (cd "$clean" && PATH="$nocargo" NINA="$ROOT_NINA" "$clean/venv/bin/python" -m pytest -q -rs -p no:cacheprovider \
    "$OLDPWD/python/tests/test_api.py" "$OLDPWD/python/tests/test_parity.py" "$OLDPWD/python/tests/test_errors.py")
  rm -rf "$clean"
  .venv/bin/python -m pip install -q --force-reinstall --no-deps "$wheel"
  # One version everywhere: the workspace's, the CLI's, the wheel's, the Python package's, CHANGELOG.md's.
  v_cli=$("$NINA" --version | awk '{print $2}')
  v_py=$(cd /tmp && "$OLDPWD/.venv/bin/python" -c 'import nina; print(nina.__version__)')
  v_log=$(sed -n 's/^## \([0-9][0-9.]*\).*/\1/p' CHANGELOG.md | head -1)
  case "$wheel" in *"/nina-$VERSION-"*) ;; *) echo "the wheel $wheel is not version $VERSION"; exit 1 ;; esac
  [ "$v_cli" = "$VERSION" ] && [ "$v_py" = "$VERSION" ] && [ "$v_log" = "$VERSION" ] || {
    echo "versions differ: workspace $VERSION, nina --version $v_cli, nina.__version__ $v_py, CHANGELOG.md $v_log"; exit 1; }
  echo "version $VERSION: the workspace, nina --version, the wheel, nina.__version__ and CHANGELOG.md agree"
  NINA="$NINA" .venv/bin/python -m pytest -q -rs python/tests
  step "ONNX export: tools/onnx_export.py's graphs in ONNX Runtime and tract against nina sample --json and the reference fixtures (tools/test_onnx_export.py)"
  NINA="$NINA" .venv/bin/python -m pytest -q -rs tools/test_onnx_export.py
else
  echo; echo "== Python package skipped: no .venv (run .ci/run)"
  [ -z "${CI:-}" ] || exit 1
fi

if command -v chromium > /dev/null && command -v wasm-bindgen > /dev/null && [ -d web/e2e/node_modules ]; then
  step "browser: build the wasm package and the benchmark page's peers, drive the page in headless Chromium"
  bash web/build.sh
  bash web/peers.sh "$NINA" "$PY"
  parity=$(mktemp --suffix .json)
  "$NINA" sample --model models/lasa-mlp.safetensors --obs 0.5,-0.3 --task 13 --n 2 \
    --seed 7 --no-clamp --backend cpu --json "$parity" --model-url models/lasa-mlp.safetensors
  port=$("$PY" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
  # web/serve.py: cross-origin isolated, so the benchmark page's threads rows (shared memory) run.
  "$PY" web/serve.py "$port" > /dev/null 2>&1 &
  srv=$!
  trap 'kill $srv 2> /dev/null || true' EXIT
  sleep 1
  NINA_BIN="$NINA" NINA_WEB_URL="http://127.0.0.1:$port/" NINA_PARITY_JSON="$parity" node web/e2e/run.mjs
  kill $srv 2> /dev/null || true
  step "npm package: npm pack (web/pack.sh), installed into a fresh app, its types checked by tsc, a page bundled by esbuild, run in headless Chromium against nina sample"
  tgz=$(bash web/pack.sh "$T/npm" | tail -1)
  NINA_BIN="$NINA" NINA_NPM_TGZ="$tgz" NINA_PARITY_JSON="$parity" node web/e2e/npm-app.mjs
else
  echo; echo "== browser test skipped: chromium, wasm-bindgen or web/e2e/node_modules missing (run .ci/run)"
  [ -z "${CI:-}" ] || exit 1
fi

if "$PY" -c 'import metaworld, msgpack, websockets, packaging' 2> /dev/null; then
  step "MetaWorld smoke test: nina serve (shipped mt10-mlp) + tools/metaworld/eval_client.py, 2 episodes of reach-v3, + protocol.py"
  # In CI openpi-client must be there (.ci/run installs it): its run of the same episodes is not skipped.
  "$PY" tools/metaworld/smoke_test.py --nina "$NINA" --model models/mt10-mlp.safetensors --openpi "$([ -n "${CI:-}" ] && echo yes || echo auto)"
  if "$PY" -c 'import ray' 2> /dev/null; then
    step "MetaWorld on Ray: 3 short episodes of two MT50 tasks in one process and on a local Ray with 2 workers, the same outcome"
    "$PY" tools/metaworld/ray_smoke_test.py --model models/mt50-mlp-k28-100ep.safetensors
  else
    echo; echo "== Ray smoke test skipped: ray is not installed (run .ci/run)"
    [ -z "${CI:-}" ] || exit 1
  fi
  step "server load test (small): 8 clients x 20 requests bit for bit, a slow reader, a connect-and-drop storm, 300 idle sockets, 20 half-sent 8 MiB frames"
  "$PY" tools/loadtest.py --nina "$NINA" --clients 8 --requests 20 --slow-reader --storm 50 \
    --idle-sockets 300 --half-frames 20 --settle 3 --server-args "--handshake-timeout 2" --rss-bound-mb 400
  # In CI openpi-client must be there (.ci/run installs it): the soak's openpi clients are not left out.
  opi=2; "$PY" -c 'import numpy, openpi_client' 2> /dev/null || { [ -z "${CI:-}" ] || { echo "soak: numpy or openpi-client missing (.ci/run installs them)"; exit 1; }; opi=0; }
  step "soak (3 minutes): 2 native + $opi openpi control loops at 50 ms, a batch client, the hostile neighbour, dropped connections, the server SIGKILLed and restarted twice; every reply against nina sample"
  "$PY" tools/soak.py --nina "$NINA" --minutes 3 --restarts 2 --native 2 --openpi "$opi" --sample-s 10 --drop-s 10 --warm-s 20 \
    --batch-samples 64 --json "$T/soak.json"
else
  echo; echo "== MetaWorld smoke and load tests skipped: python packages metaworld, msgpack, websockets, packaging missing (run .ci/run)"
  [ -z "${CI:-}" ] || exit 1
fi

step "result tables in docs/ match docs/results (tools/results.py --check; standard library only)"
"$PY" tools/results.py --check

echo; echo "all tests passed in $(( $(date +%s) - t0 )) s"
