#!/usr/bin/env python3
"""Latency of one chunk from Python (a benchmark, not a timed test; issue "A Python package").

For each model (default: models/lasa-mlp.safetensors and the paper-size `nina-mlp` preset) on the CPU path at
batch 1, in one run on one machine:

  rust        the median of `nina bench --paths cpu --batch 1` (the policy layer's `run`, no Python), when a
              `nina` binary is built
  rust here   the same request timed in Rust inside the extension (`Policy._rust_times_us`, GIL released),
              in blocks interleaved with the Python calls' (so a burst of other load hits both): the Rust
              median in the package's own build, so the overhead is measured even without a release binary
  python      the median per call of `Policy.sample_with_noise(h, z, clamp=False, return_log_prob=True)`:
              the same work as `nina bench`'s call (given noise, unclamped, with log p)
  python seed `Policy.sample(h, seed=0)`: noise drawn from a seed, clamped (the everyday call)
  websocket   tools/nina_client.py against a local `nina serve` (spawned here) with the same h and z

and the goals: Python overhead under 20 us per call over the Rust median; at least 3x faster than the WebSocket
round trip. Prints the conditions (CPU, load, build profiles, versions). Compare only numbers from one run: the
`nina` binary and the package should be built in the same profile (release: `pip install ./python` builds the
package in release; `cargo build --release -p nina-cli` the CLI). A debug `nina` is used when there is no
release one, and its numbers are then not comparable (the script says so).

    .venv/bin/python python/bench.py [--nina target/release/nina] [--seconds 2] [--json out.json]
"""
import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
# The installed package, not the source folder python/nina beside this script (it has no extension built).
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != HERE]
import nina  # noqa: E402

sys.path.append(os.path.join(ROOT, "tools"))


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def median_us(fn, seconds, min_runs=50):
    """Median wall time of fn() in microseconds over as many calls as fit in `seconds` (after warm-up)."""
    for _ in range(10):
        fn()
    times = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(times) < min_runs:
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e6, len(times)


def interleaved(p, h, z, seconds, block=100):
    """(Python median us, in-extension Rust median us, runs each): blocks of `block` calls of each, alternated
    for `seconds`, after a warm-up."""
    call = lambda: p.sample_with_noise(h, z, clamp=False, return_log_prob=True)  # noqa: E731
    for _ in range(20):
        call()
    p._rust_times_us(h[None], z, 20)
    py, rust = [], []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end or len(py) < 5 * block:
        for _ in range(block):
            t = time.perf_counter()
            call()
            py.append(time.perf_counter() - t)
        rust += p._rust_times_us(h[None], z, block)
    return statistics.median(py) * 1e6, statistics.median(rust), len(py)


def rust_median_us(exe, model, seconds):
    out = os.path.join(tempfile.mkdtemp(), "bench.json")
    sel = ["--model", model] if os.path.isfile(model) else ["--models", model]
    subprocess.run([exe, "bench", *sel, "--paths", "cpu", "--batch", "1", "--seconds", str(seconds), "--json", out],
                   check=True, capture_output=True, text=True, cwd=ROOT, timeout=600)
    with open(out) as f:
        d = json.load(f)
    rec = [r for r in d["results"] if r["path"] == "cpu" and r["batch"] == 1]
    return rec[0]["median_ms"] * 1e3, rec[0]["runs"], d.get("versions", {}).get("profile", "?")


def websocket_us(exe, model, h, z, seconds):
    try:
        from nina_client import NinaClient, spawn_server, stop_server
    except ImportError as e:
        return None, f"tools/nina_client.py needs msgpack and websockets ({e})"
    server, url = spawn_server(exe, model, "cpu")
    try:
        with NinaClient(url) as c:
            return median_us(lambda: c.infer(h=h, noise=z, clamp=False, return_log_prob=True), seconds)[0], url
    finally:
        stop_server(server)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default=f"{os.path.join(ROOT, 'models', 'lasa-mlp.safetensors')},nina-mlp")
    ap.add_argument("--nina", default=None, help="the nina binary (default: target/release/nina, else target/debug)")
    ap.add_argument("--no-nina", action="store_true", help="only the Python and in-extension figures (no CLI, no server)")
    ap.add_argument("--seconds", type=float, default=2.0, help="time budget per measurement")
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args()

    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    exe = args.nina
    if exe is None:
        for prof in ("release", "debug"):
            c = os.path.join(target, prof, "nina")
            if os.path.isfile(c):
                exe = c
                break
    if args.no_nina:
        exe = None
    elif exe is not None and not os.path.isfile(exe):
        sys.exit(f"no nina binary at {exe}")
    rows = []
    cond = {
        "cpu": cpu_name(), "cores": os.cpu_count(), "load_average": os.getloadavg(),
        "python": platform.python_version(), "numpy": np.__version__, "nina_package": nina.__version__,
        "package_profile": nina.BUILD["profile"], "package_burn": nina.BUILD["burn"], "nina_binary": exe,
        "cpu_threads": os.environ.get("NINA_CPU_THREADS", "default (the available cores)"),
    }
    for model in [m for m in args.models.split(",") if m]:
        p = nina.load(model, backend="cpu")
        cfg = p.config
        rng = np.random.default_rng(0)
        h = rng.standard_normal(cfg["vlm_dim"]).astype(np.float32)
        z = rng.standard_normal((1, cfg["act_window_size"], cfg["action_dim"])).astype(np.float32)
        name = os.path.splitext(os.path.basename(model))[0]
        if name == "model":                              # tests/fixtures/nina/CASE/model.safetensors
            name = os.path.basename(os.path.dirname(os.path.abspath(model)))
        py, here, n_py = interleaved(p, h, z, args.seconds)
        seeded, _ = median_us(lambda: p.sample(h, seed=0), args.seconds / 2)
        row = {"model": name, "backend": p.backend, "python_us": py, "python_runs": n_py, "python_seed_us": seeded,
               "rust_here_us": here, "rust_here_runs": n_py, "overhead_here_us": py - here}
        if exe:
            rust, n_rust, prof = rust_median_us(exe, model, args.seconds)
            ws, where = websocket_us(exe, model, h, z, args.seconds)
            row.update(rust_us=rust, rust_runs=n_rust, rust_profile=prof, websocket_us=ws, websocket=where,
                       overhead_us=py - rust, vs_websocket=(ws / py) if ws else None)
            cond["nina_binary_profile"] = prof
        rows.append(row)

    print("conditions:", json.dumps(cond))
    if exe is None:
        print("no nina binary: only the Python figures (build one: cargo build --release -p nina-cli)")
    comparable = exe is not None and cond.get("nina_binary_profile") == cond["package_profile"]
    if exe is not None and not comparable:
        print(f"NOTE: the nina binary is a {cond.get('nina_binary_profile')} build and the package a "
              f"{cond['package_profile']} build: its `rust us`, `overhead us` and `ws / py` are not comparable; "
              f"`rust here` (the same build as the package) is")
    print(f"{'model':12s} {'rust us':>9s} {'rust here':>10s} {'python us':>10s} {'overhead':>9s} {'ovh here':>9s} "
          f"{'py seed us':>11s} {'websocket us':>13s} {'ws / py':>8s}")
    for r in rows:
        f = lambda k, w, fmt="{:.1f}": (fmt.format(r[k]) if r.get(k) is not None else "-").rjust(w)  # noqa: E731
        print(f"{r['model']:12s} {f('rust_us', 9)} {f('rust_here_us', 10)} {f('python_us', 10)} "
              f"{f('overhead_us', 9)} {f('overhead_here_us', 9)} {f('python_seed_us', 11)} {f('websocket_us', 13)} "
              f"{f('vs_websocket', 8, '{:.1f}x')}")
    for r in rows:
        ovh = r["overhead_us"] if comparable and r.get("overhead_us") is not None else r["overhead_here_us"]
        which = "nina bench" if comparable and r.get("overhead_us") is not None else "the in-extension Rust median"
        line = f"{r['model']}: overhead {ovh:.1f} us over {which} ({'meets' if ovh < 20 else 'misses'} < 20 us)"
        if r.get("vs_websocket") is not None:
            ok = r["vs_websocket"] >= 3
            line += (f"; {r['vs_websocket']:.1f}x faster than the WebSocket round trip"
                     f"{'' if comparable else ' (server in another profile)'} ({'meets' if ok else 'misses'} >= 3x)")
        print(line)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"conditions": cond, "rows": rows}, fh, indent=1)
        print("wrote", args.json)


if __name__ == "__main__":
    main()
