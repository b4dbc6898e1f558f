#!/usr/bin/env bash
# Builds the page's wasm package and serves web/www on http://127.0.0.1:${PORT:-8765}/ (no network).
set -euo pipefail
cd "$(dirname "$0")/.."
bash web/build.sh
echo "== serving http://127.0.0.1:${PORT:-8765}/ (Ctrl-C to stop)"
exec python3 -m http.server "${PORT:-8765}" --bind 127.0.0.1 --directory web/www
