#!/usr/bin/env python3
"""Round trip per chunk through openpi's own client (`openpi-client`: WebsocketClientPolicy.infer)
against `nina serve`'s openpi dialect, beside the protocol's floor: a server written the way openpi's
`WebsocketPolicyServer` is (websockets' asyncio server, no compression, openpi_client.msgpack_numpy,
metadata first, `server_timing` added to each reply) around a trivial policy that returns a constant
chunk of the same shape. The difference is what nina adds over the protocol itself (parsing, the
policy's rules, the model call, the reply). A third row is nina's own client (tools/nina_client.py,
the native protocol on `/ws`) against the same server, for the same observation.

Both servers get the same observation dict (the 39-d MetaWorld state and a task id), the client is the
same object type, and the rounds are interleaved (nina, floor, nina, floor, ...) so a load change hits
both. Prints one table and writes JSON with every condition.

    python3 tools/openpi_rtt.py --nina target/release/nina --model models/mt10-mlp.safetensors --calls 2000
"""
import argparse
import asyncio
import json
import os
import platform
import socket
import sys
import threading
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from nina_client import NinaClient, spawn_server, stop_server  # noqa: E402


def floor_server(port, T, D, ready):
    """openpi's server loop (serving/websocket_policy_server.py) around a constant policy, in a thread."""
    import websockets.asyncio.server as ws_server
    from openpi_client import msgpack_numpy
    chunk = np.zeros((T, D), np.float32)

    async def handler(ws):
        packer = msgpack_numpy.Packer()
        await ws.send(packer.pack({"policy": "constant", "action_horizon": T}))
        prev_total = None
        while True:
            try:
                t0 = time.monotonic()
                obs = msgpack_numpy.unpackb(await ws.recv())
                t1 = time.monotonic()
                assert "observation/state" in obs
                action = {"actions": chunk}
                action["server_timing"] = {"infer_ms": (time.monotonic() - t1) * 1000}
                if prev_total is not None:
                    action["server_timing"]["prev_total_ms"] = prev_total * 1000
                await ws.send(packer.pack(action))
                prev_total = time.monotonic() - t0
            except Exception:  # the client left
                return

    async def main():
        async with ws_server.serve(handler, "127.0.0.1", port, compression=None, max_size=None):
            ready.set()
            await asyncio.Future()

    asyncio.run(main())


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def pct(xs, q):
    return float(np.percentile(np.asarray(xs), q))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nina", default="target/release/nina")
    ap.add_argument("--model", default="models/mt10-mlp.safetensors")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--calls", type=int, default=2000, help="calls per server per round")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    from openpi_client import websocket_client_policy

    proc, url = spawn_server(args.nina, args.model, args.backend)
    port = int(url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])
    nina = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    meta = nina.get_server_metadata()
    T, D = meta["openpi"]["chunk_shape"]
    fport = free_port()
    ready = threading.Event()
    threading.Thread(target=floor_server, args=(fport, T, D, ready), daemon=True).start()
    ready.wait(10)
    floor = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=fport)

    rng = np.random.default_rng(0)
    obs = {"observation/state": rng.standard_normal(39).astype(np.float32), "task": 2}
    native = NinaClient(url)

    class Native:
        """nina's own client, its reply in the openpi form for the loop below."""
        def infer(self, o):
            a = native.infer(obs=o["observation/state"], task=o["task"])
            return {"actions": a[0, 0], "server_timing": {"server_ms": native.last_reply["timing_ms"]["server"]}}

    clients = (("nina", nina), ("floor", floor), ("native", Native()))
    times = {n: [] for n, _ in clients}
    server = {n: [] for n, _ in clients}
    try:
        for _, c in clients:  # warm-up
            for _ in range(50):
                c.infer(obs)
        for _ in range(args.rounds):
            for name, c in clients:
                for _ in range(args.calls):
                    t0 = time.perf_counter()
                    r = c.infer(obs)
                    times[name].append((time.perf_counter() - t0) * 1e3)
                    st = r["server_timing"]  # nina's own total, or (the floor) openpi's infer_ms
                    server[name].append(float(st["server_ms"] if "server_ms" in st else st["infer_ms"]))
                    assert r["actions"].shape == (T, D)
    finally:
        native.close()
        stop_server(proc)
    load = os.getloadavg()
    rows = {n: {"calls": len(v), "p50_ms": pct(v, 50), "p90_ms": pct(v, 90), "p99_ms": pct(v, 99),
                "mean_ms": float(np.mean(v)), "server_p50_ms": pct(server[n], 50)} for n, v in times.items()}
    print(f"openpi-client round trip per chunk [{T}x{D}], {args.rounds} interleaved rounds of {args.calls} calls, "
          f"{os.cpu_count()} cores, load average {load[0]:.2f} after")
    print(f"{'client -> server':48s} {'p50 ms':>8s} {'p90 ms':>8s} {'p99 ms':>8s} {'server p50':>11s}")
    labels = {"nina": f"openpi-client -> nina serve ({os.path.basename(args.model)})",
              "floor": "openpi-client -> openpi's loop, constant policy",
              "native": "nina_client.py -> nina serve (/ws)"}
    for n, r in rows.items():
        print(f"{labels[n]:48s} {r['p50_ms']:8.3f} {r['p90_ms']:8.3f} {r['p99_ms']:8.3f} {r['server_p50_ms']:11.3f}")
    print(f"nina over the floor, p50: {rows['nina']['p50_ms'] - rows['floor']['p50_ms']:+.3f} ms")
    rep = {"tool": "tools/openpi_rtt.py", "model": args.model, "backend": meta["backend"], "chunk": [T, D],
           "rounds": args.rounds, "calls_per_round": args.calls, "rows": rows, "labels": labels,
           "loadavg_after": load, "cpus": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "python": platform.python_version(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rep, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
