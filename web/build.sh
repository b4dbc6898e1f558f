#!/usr/bin/env bash
# Builds the browser package into web/www/pkg: the nina-web wasm (fast paths only, no burn), then
# wasm-bindgen (the CLI version must equal the wasm-bindgen crate in Cargo.lock).
set -euo pipefail
cd "$(dirname "$0")/.."
rustup target list --installed 2>/dev/null | grep -q wasm32-unknown-unknown || rustup target add wasm32-unknown-unknown
WBV=$(grep -A1 '^name = "wasm-bindgen"$' Cargo.lock | sed -n 's/version = "\(.*\)"/\1/p')
if ! wasm-bindgen --version 2>/dev/null | grep -qx "wasm-bindgen $WBV"; then
  echo "== installing wasm-bindgen-cli $WBV (a few minutes, once)"
  cargo install wasm-bindgen-cli --version "=$WBV"
fi
# The three builds run at once, each in its own target folder (their flags differ, and sharing one
# would rebuild everything each time): each ends in a long one-codegen-unit LTO step on one core, so
# side by side they take about the time of the longest instead of the sum.
cargo build --profile wasm-release --target wasm32-unknown-unknown -p nina-web &
pkg_build=$!
# The same package with relaxed SIMD (fused multiply-adds in the CPU path's GEMM tiles) into
# web/www/pkg-relaxed/; web/www/nina.js loads it where the browser validates relaxed SIMD.
RELAXED_TARGET="${CARGO_TARGET_DIR:-target}/wasm-relaxed"
RUSTFLAGS="-C target-feature=+simd128,+relaxed-simd" CARGO_TARGET_DIR="$RELAXED_TARGET" \
  cargo build --profile wasm-release --target wasm32-unknown-unknown -p nina-web &
relaxed_build=$!
# The threads build into web/www/pkg-threads/: relaxed SIMD and memory shared with Web Workers, so the
# CPU path's helper thread runs in a worker (nina.js loadNinaThreads; pages that are cross-origin
# isolated). Shared memory needs std rebuilt with atomics: a pinned nightly with rust-src
# (.ci/run installs it). Without that toolchain the build is skipped, saying so, and the pages and
# the e2e report the threads rows as not built.
THREADS_TC=nightly-2026-05-20
rustc +nightly --version 2>/dev/null | grep -q e50aa6fba && THREADS_TC=nightly
THREADS_TARGET="${CARGO_TARGET_DIR:-target}/wasm-threads"
rm -rf web/www/pkg-threads
if rustup component list --toolchain "$THREADS_TC" --installed 2>/dev/null | grep -q '^rust-src' &&
  rustup target list --toolchain "$THREADS_TC" --installed 2>/dev/null | grep -q wasm32-unknown-unknown; then
  # --max-memory: 4 GiB (the default 1 GiB is too little for a 38M-parameter model, its copies and
  # a batch). The link arguments are the final crate's only (cargo rustc), which wasm-bindgen's
  # threads support needs: imported shared memory and the thread-local storage exports.
  RUSTFLAGS="-C target-feature=+atomics,+bulk-memory,+mutable-globals,+simd128,+relaxed-simd -C link-arg=--max-memory=4294967296" \
    CARGO_TARGET_DIR="$THREADS_TARGET" cargo "+$THREADS_TC" rustc -Z build-std=panic_abort,std \
    --profile wasm-release --target wasm32-unknown-unknown -p nina-web --lib --crate-type cdylib -- \
    -C link-arg=--shared-memory -C link-arg=--import-memory -C link-arg=--export=__wasm_init_tls \
    -C link-arg=--export=__tls_size -C link-arg=--export=__tls_align -C link-arg=--export=__tls_base &
  threads_build=$!
else
  threads_build=""
  echo "== web/www/pkg-threads skipped: toolchain $THREADS_TC with rust-src and wasm32-unknown-unknown is not installed (.ci/run installs it)"
fi
wait "$pkg_build" || { echo "the pkg/ build failed"; exit 1; }
wait "$relaxed_build" || { echo "the pkg-relaxed/ build failed"; exit 1; }
[ -z "$threads_build" ] || wait "$threads_build" || { echo "the pkg-threads/ build failed"; exit 1; }
rm -rf web/www/pkg web/www/pkg-relaxed
wasm-bindgen --target web --remove-name-section --remove-producers-section --out-dir web/www/pkg \
  "${CARGO_TARGET_DIR:-target}/wasm32-unknown-unknown/wasm-release/nina_web.wasm"
wasm-bindgen --target web --remove-name-section --remove-producers-section --out-dir web/www/pkg-relaxed \
  "$RELAXED_TARGET/wasm32-unknown-unknown/wasm-release/nina_web.wasm"
if [ -n "$threads_build" ]; then
  wasm-bindgen --target web --remove-name-section --remove-producers-section --out-dir web/www/pkg-threads \
    "$THREADS_TARGET/wasm32-unknown-unknown/wasm-release/nina_web.wasm"
fi
# The page's revision (the benchmark page records it in its JSON, as `nina bench` records its own).
REV=$(git describe --always --abbrev=12 --dirty 2>/dev/null || echo unknown)
printf '{"revision": "%s", "wasm_bindgen": "%s", "built": "%s"}\n' "$REV" "$WBV" "$(date -u +%Y-%m-%dT%H:%M:%SZ)" \
  > web/www/pkg/build-info.json
echo "web/www/pkg: $(du -b web/www/pkg/nina_web_bg.wasm | cut -f1) bytes wasm, $(gzip -9c web/www/pkg/nina_web_bg.wasm | wc -c) gzipped"
cp web/www/pkg/build-info.json web/www/pkg-relaxed/build-info.json
echo "web/www/pkg-relaxed: $(du -b web/www/pkg-relaxed/nina_web_bg.wasm | cut -f1) bytes wasm (relaxed SIMD)"
if [ -d web/www/pkg-threads ]; then
  cp web/www/pkg/build-info.json web/www/pkg-threads/build-info.json
  echo "web/www/pkg-threads: $(du -b web/www/pkg-threads/nina_web_bg.wasm | cut -f1) bytes wasm (relaxed SIMD, shared memory)"
fi
