#!/usr/bin/env bash
# Makes the npm package @nina-rs/nina from the browser builds: web/npm/ (package.json, the TypeScript
# declarations of the loader and NinaWorkers, the package's README) plus web/www's loader (nina.js),
# NinaWorkers (workers.js, nina-worker.js), the threads build's helper (nina-helper.js) and the three
# wasm-bindgen builds (pkg/, pkg-relaxed/, pkg-threads/, each with its .d.ts), packed by `npm pack`.
#
#     bash web/build.sh && bash web/pack.sh [OUT_DIR]    # default OUT_DIR: target/npm
#
# Prints the tarball's path last. Fails when a build is missing (pkg-threads/ may be absent: web/build.sh
# skips it without its nightly, and the package then says so in its build list) or when package.json's
# version is not the workspace's.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="$(realpath -m "${1:-${CARGO_TARGET_DIR:-target}/npm}")"
VERSION=$(sed -n '/^\[workspace.package\]/,/^\[/s/^version = "\(.*\)"/\1/p' Cargo.toml)
v_npm=$(node -p 'require("./web/npm/package.json").version')
[ "$v_npm" = "$VERSION" ] || { echo "web/npm/package.json has version $v_npm, the workspace $VERSION"; exit 1; }
for d in pkg pkg-relaxed; do
  [ -f "web/www/$d/nina_web_bg.wasm" ] && [ -f "web/www/$d/nina_web.d.ts" ] || { echo "web/www/$d is not built (bash web/build.sh)"; exit 1; }
done
stage="$OUT/package"
rm -rf "$stage"
mkdir -p "$stage"
cp web/npm/package.json web/npm/README.md web/npm/nina.d.ts web/npm/workers.d.ts "$stage/"
cp web/www/nina.js web/www/workers.js web/www/nina-worker.js web/www/nina-helper.js "$stage/"
for d in pkg pkg-relaxed pkg-threads; do
  [ -d "web/www/$d" ] || { echo "== web/www/$d not built: the package leaves it out (loadNinaThreads then says it is missing)"; continue; }
  mkdir -p "$stage/$d"
  cp web/www/$d/nina_web.js web/www/$d/nina_web.d.ts web/www/$d/nina_web_bg.wasm web/www/$d/nina_web_bg.wasm.d.ts \
    web/www/$d/build-info.json "$stage/$d/"
done
tgz=$(cd "$OUT" && npm pack --silent "$stage" | tail -1)
echo "$OUT/$tgz: $(du -b "$OUT/$tgz" | cut -f1) bytes, $(tar tzf "$OUT/$tgz" | wc -l) files"
echo "$OUT/$tgz"
