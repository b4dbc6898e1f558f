#!/usr/bin/env python3
"""Serves web/www on http://127.0.0.1:PORT/ (standard library only, no network beyond localhost).

Like `python3 -m http.server`, plus the two headers that make the pages cross-origin isolated
(Cross-Origin-Opener-Policy: same-origin, Cross-Origin-Embedder-Policy: require-corp): browsers then
give performance.now() its fine resolution (Chromium: 5 us instead of 100 us), which the latency
figures of the demo and of bench.html need for sub-millisecond calls. Every resource the pages load is
same-origin, so the headers block nothing. Usage: python3 web/serve.py [PORT] (default 8780).
"""
import functools
import http.server
import os
import sys


class Handler(http.server.SimpleHTTPRequestHandler):
    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                      ".wasm": "application/wasm", ".js": "text/javascript", ".mjs": "text/javascript",
                      ".md": "text/markdown; charset=utf-8"}

    def end_headers(self):
        self.send_header("Cross-Origin-Opener-Policy", "same-origin")
        self.send_header("Cross-Origin-Embedder-Policy", "require-corp")
        self.send_header("Cache-Control", "no-cache")
        super().end_headers()


def main():
    port = int(sys.argv[1]) if len(sys.argv) > 1 else int(os.environ.get("PORT", "8780"))
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "www")
    handler = functools.partial(Handler, directory=root)
    with http.server.ThreadingHTTPServer(("127.0.0.1", port), handler) as srv:
        print(f"serving {root} on http://127.0.0.1:{port}/ (cross-origin isolated; Ctrl-C to stop)", flush=True)
        try:
            srv.serve_forever()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
