#!/usr/bin/env python3
"""Throughput and latency of a nina policy on Ray Serve (nina.ray_serve) beside `nina serve`, same model,
same machine, same closed-loop clients.

Each of --clients threads sends --requests seeded requests one after the other (one observation, n=1, the
MetaWorld observation size, task k % tasks), on its own persistent connection: HTTP/1.1 keep-alive to Ray
Serve's proxy, a WebSocket to `nina serve`. Every answer is checked against the in-process policy on the
same seed (to 1e-6) so a fast wrong answer cannot count. Prints, and writes with --json, replies/s and the
client-side p50 / p99 per configuration:

- `nina serve` (its own batching, --threads as given);
- Ray Serve, 1 and 2 replicas, with Serve's batching (max 16 requests, 2 ms wait) and without it.

    python3 tools/ray_serve_bench.py --nina target/release/nina --model models/mt10-mlp.safetensors \
        --clients 8 --requests 200 --json docs/perf/ray-serve.json

Needs ray[serve], msgpack and websockets and the nina package (pip install ./python).
"""
import argparse
import concurrent.futures as cf
import http.client
import json
import os
import platform
import socket
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.append(HERE)
from nina_client import NinaClient, spawn_server, stop_server  # noqa: E402


def bodies(clients, requests, state_dim, tasks):
    rng = np.random.default_rng(0)
    out = []
    for c in range(clients):
        out.append([{"obs": rng.normal(0, 0.3, state_dim).astype(np.float32).tolist(), "task": (c + k) % tasks,
                     "seed": 100000 * c + k} for k in range(requests)])
    return out


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q))


def run_clients(one_client, work):
    """Runs one_client(list of bodies) per client at once; returns (answers per client, latencies, seconds)."""
    t0 = time.perf_counter()
    with cf.ThreadPoolExecutor(max_workers=len(work)) as ex:
        res = list(ex.map(one_client, work))
    wall = time.perf_counter() - t0
    return [r[0] for r in res], [x for r in res for x in r[1]], wall


def http_client(host, port, path):
    def one(work):
        conn = http.client.HTTPConnection(host, port, timeout=60)
        answers, lat = [], []
        for b in work:
            data = json.dumps(b).encode()
            t0 = time.perf_counter()
            conn.request("POST", path, body=data, headers={"Content-Type": "application/json"})
            r = conn.getresponse()
            ans = json.loads(r.read())
            lat.append((time.perf_counter() - t0) * 1e3)
            if r.status != 200:
                raise RuntimeError(f"Ray Serve answered {r.status}: {ans}")
            answers.append(np.asarray(ans["actions"], np.float32))
        conn.close()
        return answers, lat
    return one


def ws_client(url):
    def one(work):
        answers, lat = [], []
        with NinaClient(url) as c:
            for b in work:
                t0 = time.perf_counter()
                a = c.infer(obs=np.asarray(b["obs"], np.float32), task=b["task"], seed=b["seed"])
                lat.append((time.perf_counter() - t0) * 1e3)
                answers.append(a[0])
        return answers, lat
    return one


def check(policy, work, answers):
    worst = 0.0
    for wb, wa in zip(work, answers):
        for b, a in zip(wb, wa):
            want, _ = policy.sample(obs=np.asarray(b["obs"], np.float32), task=b["task"], n=1, seed=b["seed"])
            worst = max(worst, float(np.max(np.abs(np.asarray(a).reshape(want.shape) - want))))
    if worst > 1e-6:
        raise SystemExit(f"answers differ from the in-process policy by {worst:.3e} (> 1e-6)")
    return worst


def record(name, lat, wall, n, worst, extra=None):
    r = {"config": name, "replies": n, "replies_per_s": n / wall, "p50_ms": pct(lat, 50), "p99_ms": pct(lat, 99),
         "worst_abs_diff": worst}
    r.update(extra or {})
    print(f"{name:44s} {r['replies_per_s']:8.0f} replies/s   p50 {r['p50_ms']:7.2f} ms   p99 {r['p99_ms']:7.2f} ms",
          flush=True)
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nina", default="target/release/nina")
    ap.add_argument("--model", default="models/mt10-mlp.safetensors")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if not 1 <= args.clients <= 256 or not 1 <= args.requests <= 100000:
        ap.error("--clients 1..256, --requests 1..100000")

    import nina
    import ray
    from ray import serve

    from nina.ray_serve import NinaDeployment

    policy = nina.load(args.model, backend="cpu")
    enc = policy.encoder
    work = bodies(args.clients, args.requests, int(enc["state_dim"]), int(enc["num_tasks"]))
    n = args.clients * args.requests
    rows = []

    server, url = spawn_server(args.nina, args.model, "cpu")
    try:
        ws_client(url)([work[0][0]])  # warm
        answers, lat, wall = run_clients(ws_client(url), work)
        rows.append(record("nina serve (WebSocket, its own batching)", lat, wall, n, check(policy, work, answers)))
    finally:
        stop_server(server)

    os.environ.setdefault("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", "60")  # a slow proxy start is not a failure
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(include_dashboard=False, log_to_driver=False)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    try:
        for replicas in (1, 2):
            for batch in (16, 1):
                app = NinaDeployment.options(num_replicas=replicas, ray_actor_options={"num_cpus": 0.5}).bind(
                    args.model, backend="cpu", max_batch_size=batch, batch_wait_timeout_s=0.002 if batch > 1 else 0.0)
                serve.run(app, name="bench", route_prefix="/nina")
                one = http_client("127.0.0.1", port, "/nina")
                one([work[0][0]] * 4)  # warm every replica a little
                answers, lat, wall = run_clients(one, work)
                name = f"Ray Serve (HTTP), {replicas} replica(s), " + (f"batch <= {batch}" if batch > 1 else "no batching")
                rows.append(record(name, lat, wall, n, check(policy, work, answers),
                                   {"replicas": replicas, "max_batch_size": batch}))
                serve.delete("bench")
    finally:
        serve.shutdown()
        ray.shutdown()
    out = {"tool": "tools/ray_serve_bench.py", "model": args.model, "clients": args.clients,
           "requests_per_client": args.requests, "host": platform.node(), "cpus": os.cpu_count(),
           "cpu": next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), None),
           "ray": ray.__version__, "nina": nina.__version__, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
           "rows": rows}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
