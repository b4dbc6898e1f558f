#!/usr/bin/env bash
# Builds the page's wasm package and serves web/www on http://127.0.0.1:${PORT:-8780}/ (localhost only,
# cross-origin isolated so the latency figures get a fine timer: web/serve.py). 8780, not 8765: that is
# `nina serve`'s default port.
set -euo pipefail
cd "$(dirname "$0")/.."
bash web/build.sh
PORT="${PORT:-8780}"
echo "== demo http://127.0.0.1:$PORT/   benchmark http://127.0.0.1:$PORT/bench.html   (Ctrl-C to stop)"
exec python3 web/serve.py "$PORT"
