#!/usr/bin/env python3
"""Load and soak test for `nina serve`: many clients, each reply checked bit for bit.

One file (about 570 lines) so it runs with one command and no package: the client, the server
control, the checks and the report are sections of it.

    python3 tools/loadtest.py --nina target/release/nina --model models/mt10-mlp.safetensors \
        --clients 8,64,256 --requests 200 --json out.json

For each client count it starts a fresh server (or uses --url), then:

1. runs every client's seeded request sequence on ONE connection first (the expected replies);
2. runs all clients at once, each on its own connection, and checks every reply against (1) bit for
   bit (`actions` and `log_prob` bytes): a reply lost, timed out, crossed with another client's, or
   different in one bit counts as a failure;
3. reports throughput (replies/s), client-side latency p50/p90/p99, server RSS before and after.

Scenarios beside the load (each also checks that `/health` answers and the server still serves):
- `--slow-reader`: one client pipelines requests and reads its replies slowly while the others run;
- `--storm N`: N connections opened and dropped abruptly (half of them mid-frame);
- `--idle-sockets N`: N TCP sockets that never speak (the handshake timeout and connection limit
  must turn them away while /health answers);
- `--half-frames N`: N connections each holding a half-sent maximum-size frame (the partial-frame
  budget must close them, RSS must stay bounded);
- `--hostile`: a hostile neighbour beside 8 well-behaved clients: two connections pipelining
  requests at the size limits (reading their replies), one sending a message in 256 KiB continuation
  fragments with a ping between each and never finishing it, one sending 8 large requests and
  dropping the connection with them in flight, over and over. The well-behaved clients' replies are
  checked bit for bit; the scenario fails on any error, lost or crossed reply, on a p99 past
  2 x their p99 alone plus the longest call the server made meanwhile, and on server RSS past its
  RSS before plus its memory budget (from /health).

Needs msgpack and websockets (the MetaWorld smoke test's packages); no numpy.
"""
import argparse
import asyncio
import hashlib
import json
import os
import resource
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import msgpack

try:
    from websockets.asyncio.client import connect as ws_connect
except ImportError:  # websockets < 13
    from websockets import connect as ws_connect

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from nina_client import NinaClient, spawn_server, stop_server  # noqa: E402


def f32_bytes(values):
    return struct.pack(f"<{len(values)}f", *values)


def observation(meta, client, i):
    """A deterministic observation for request i of client c (a state for encoder models, else h)."""
    enc = meta.get("encoder")
    if enc:
        n = int(enc["state_dim"])
        key, tasks = "obs", int(enc.get("num_tasks") or 0)
    else:
        n = int(meta["config"]["vlm_dim"])
        key, tasks = "h", 0
    seed = hashlib.sha256(f"{client}/{i}".encode()).digest()
    vals = [((seed[j % 32] + 7 * j) % 200) / 100.0 - 1.0 for j in range(n)]
    return key, vals, (client + i) % tasks if tasks else None


def request(meta, client, i, samples):
    key, vals, task = observation(meta, client, i)
    m = {"type": "infer", "id": i, key: f32_bytes(vals), "num_samples": samples,
         "seed": (client << 20) + i, "return_log_prob": meta["model"]["kind"] == "nina"}
    if task is not None:
        m["task"] = task
    return msgpack.packb(m, use_bin_type=True)


def fingerprint(reply):
    """What must match bit for bit: the chunk and log-likelihood bytes (protocol 2 `bin`)."""
    a = reply.get("actions")
    lp = reply.get("log_prob")
    return (bytes(a) if isinstance(a, (bytes, bytearray)) else msgpack.packb(a),
            bytes(lp) if isinstance(lp, (bytes, bytearray)) else msgpack.packb(lp))


def rss_kb(pid):
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def health(url, timeout=5.0):
    http = url.replace("ws://", "http://").rsplit("/ws", 1)[0] + "/health"
    t = time.perf_counter()
    try:
        with urllib.request.build_opener(urllib.request.ProxyHandler({})).open(http, timeout=timeout) as r:
            body = json.loads(r.read().decode())
            return r.status, body, (time.perf_counter() - t) * 1e3
    except urllib.error.HTTPError as e:
        return e.code, e.read().decode(errors="replace"), (time.perf_counter() - t) * 1e3
    except OSError as e:
        return None, str(e), (time.perf_counter() - t) * 1e3


async def one_client(url, reqs, timeout, lat):
    """Sends the requests one after another on one connection; returns the replies' fingerprints."""
    out = []
    async with ws_connect(url, max_size=64 << 20, compression=None, ping_interval=None, open_timeout=30) as ws:
        for r in reqs:
            t = time.perf_counter()
            await ws.send(r)
            raw = await asyncio.wait_for(ws.recv(), timeout)
            lat.append((time.perf_counter() - t) * 1e3)
            rep = msgpack.unpackb(raw, raw=False)
            out.append((rep.get("type"), rep.get("id"), fingerprint(rep), rep.get("error")))
    return out


async def load(url, meta, clients, n_req, samples, timeout, expected=None):
    """All clients at once against their expected replies (computed first, each client's sequence on one
    connection after another, unless given: the hostile scenario reuses those of the run alone, so the
    neighbour cannot change what is expected). The result carries `expected` for reuse."""
    reqs = {c: [request(meta, c, i, samples) for i in range(n_req)] for c in range(clients)}
    if expected is None:
        expected = {}
        for c in range(clients):
            expected[c] = await one_client(url, reqs[c], timeout, [])
    bad_expected = sum(1 for c in expected for r in expected[c] if r[0] != "infer")
    lat = []
    t0 = time.perf_counter()
    results = await asyncio.gather(*(one_client(url, reqs[c], timeout, lat) for c in range(clients)),
                                   return_exceptions=True)
    wall = time.perf_counter() - t0
    lost = crossed = errors = 0
    for c, res in enumerate(results):
        if isinstance(res, BaseException):
            lost += n_req
            continue
        lost += n_req - len(res)
        for i, (got, want) in enumerate(zip(res, expected[c])):
            if got[0] != "infer":
                errors += 1
            elif got[1] != i or got[2] != want[2]:
                crossed += 1
    lat.sort()
    pct = lambda p: round(lat[min(len(lat) - 1, int(p * (len(lat) - 1) + 0.5))], 3) if lat else None
    return {"clients": clients, "requests_per_client": n_req, "samples_per_request": samples,
            "replies": len(lat), "lost": lost, "crossed": crossed, "errors": errors,
            "expected_errors": bad_expected, "wall_s": round(wall, 3),
            "throughput_per_s": round(len(lat) / wall, 1) if wall > 0 else None,
            "latency_ms": {"p50": pct(0.5), "p90": pct(0.9), "p99": pct(0.99), "max": round(lat[-1], 3) if lat else None},
            "expected": expected}


async def slow_reader(url, meta, n, delay):
    """Pipelines n requests, then reads one reply every `delay` s; returns how many came back."""
    async with ws_connect(url, max_size=64 << 20, compression=None, ping_interval=None) as ws:
        for i in range(n):
            await ws.send(request(meta, 9999, i, 1))
        got = 0
        for _ in range(n):
            await asyncio.sleep(delay)
            await asyncio.wait_for(ws.recv(), 30)
            got += 1
        return got


def storm(url, n, half_frame_bytes=1 << 16):
    """n connections opened and dropped abruptly; every other one after sending half a frame."""
    host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
    dropped = 0
    for i in range(n):
        s = socket.create_connection((host, int(port)), timeout=5)
        if i % 2:
            s.sendall(f"GET /ws HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n".encode())
            try:
                s.recv(1024)
            except OSError:
                pass
            s.sendall(bytes([0x82, 0xFF]) + struct.pack(">Q", half_frame_bytes) + b"\x01\x02\x03\x04"
                      + b"\x00" * (half_frame_bytes // 2))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # RST, not FIN
        s.close()
        dropped += 1
    return dropped


async def protocol_rtt(url, meta, samples, reps=50):
    """Median round trip and reply size of one request in each reply form (protocol 1: msgpack arrays;
    2: f32 bin), alternated on one connection."""
    out = {}
    async with ws_connect(url, max_size=256 << 20, compression=None, ping_interval=None) as ws:
        times = {1: [], 2: []}
        size = {}
        for i in range(reps + 2):
            for proto in (1, 2):
                m = msgpack.unpackb(request(meta, 7, i, samples), raw=False)
                m["protocol"] = proto
                raw = msgpack.packb(m, use_bin_type=True)
                t = time.perf_counter()
                await ws.send(raw)
                rep = await asyncio.wait_for(ws.recv(), 60)
                if i >= 2:  # warm-up
                    times[proto].append((time.perf_counter() - t) * 1e3)
                size[proto] = len(rep)
        for proto in (1, 2):
            ts = sorted(times[proto])
            out[f"protocol_{proto}"] = {"median_ms": round(ts[len(ts) // 2], 3), "reply_bytes": size[proto]}
    return out


def max_request(meta, i):
    """An infer request at the size limits: as many chunks as --max-result-bytes allows."""
    cfg, lim = meta["config"], meta["limits"]
    flat = int(cfg["act_window_size"]) * int(cfg["action_dim"])
    rows = min(int(lim["max_rows"]), int(lim["max_result_bytes"]) // (4 * (flat + 1)))
    per = min(int(lim["max_samples"]), rows)
    batch = max(1, rows // per)
    key, vals, task = observation(meta, 7777, i)
    m = {"type": "infer", "id": i, key: f32_bytes(vals * batch), "batch": batch, "num_samples": per}
    if task is not None:
        m["task"] = [task] * batch
    return msgpack.packb(m, use_bin_type=True), batch * per


async def hostile(url, meta, stop, stats):
    """The hostile neighbour: pipelining at the size limits, fragments around pings, dropped work."""
    host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)

    async def pipeliner(k):
        while not stop.is_set():
            try:
                async with ws_connect(url, max_size=256 << 20, compression=None, ping_interval=None) as ws:
                    while not stop.is_set():
                        for i in range(8):
                            await ws.send(max_request(meta, k * 1000 + i)[0])
                        for _ in range(8):
                            rep = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 120), raw=False)
                            if rep.get("type") == "error":
                                stats["refused"] = stats.get("refused", 0) + 1
                                stats.setdefault("refusals", set()).add(rep["error"][:60])
                            else:
                                stats["served"] = stats.get("served", 0) + 1
                                stats["max_compute_ms"] = max(stats.get("max_compute_ms", 0),
                                                              rep["timing_ms"]["compute"])
            except Exception as e:  # noqa: BLE001 - the neighbour keeps trying
                stats.setdefault("pipeliner_errors", set()).add(type(e).__name__)
                await asyncio.sleep(0.1)

    async def fragmenter():
        part = b"\x5a" * (256 << 10)
        ping = bytes([0x89, 0x80, 0, 0, 0, 0])
        while not stop.is_set():
            try:
                r, w = await asyncio.open_connection(host, int(port))
                w.write(f"GET /ws HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n".encode())
                await r.read(1024)
                for i in range(24):
                    if stop.is_set():
                        break
                    w.write(bytes([0x02 if i == 0 else 0x00, 0xFF]) + struct.pack(">Q", len(part))
                            + b"\0\0\0\0" + part + ping)
                    await asyncio.wait_for(w.drain(), 5)
                    stats["fragments"] = stats.get("fragments", 0) + 1
                await asyncio.sleep(0.5)
                w.close()
            except Exception:  # noqa: BLE001 - closed by the budget (1013), as it should be
                stats["fragmenter_closed"] = stats.get("fragmenter_closed", 0) + 1
                await asyncio.sleep(0.1)

    async def dropper():
        while not stop.is_set():
            try:
                async with ws_connect(url, max_size=256 << 20, compression=None, ping_interval=None) as ws:
                    for i in range(8):
                        await ws.send(max_request(meta, 5000 + i)[0])
                    ws.transport.abort()
                    stats["dropped"] = stats.get("dropped", 0) + 8
            except Exception:  # noqa: BLE001 - the abort itself ends the context noisily
                pass
            await asyncio.sleep(0.3)

    await asyncio.gather(pipeliner(1), pipeliner(2), fragmenter(), dropper())


def neighbour_process(url, meta, stop_mp, out_q):
    """The hostile neighbour in its own process (its own interpreter and event loop), so building its
    large frames never delays the well-behaved clients' own loop: what they measure is the server."""
    async def run():
        stop = asyncio.Event()
        stats = {}
        task = asyncio.ensure_future(hostile(url, meta, stop, stats))
        while not stop_mp.is_set():
            await asyncio.sleep(0.05)
        stop.set()
        try:
            await asyncio.wait_for(task, 30)
        except asyncio.TimeoutError:
            task.cancel()
        return {k: sorted(v) if isinstance(v, set) else v for k, v in stats.items()}
    out_q.put(asyncio.run(run()))


def neighbour_run(url, meta, n_req, timeout, expected):
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    stop, q = ctx.Event(), ctx.Queue()
    p = ctx.Process(target=neighbour_process, args=(url, meta, stop, q), daemon=True)
    p.start()
    time.sleep(2.0)  # the neighbour first
    r = asyncio.run(load(url, meta, 8, n_req, 1, timeout, expected))
    stop.set()
    try:
        stats = q.get(timeout=60)
    except Exception:  # noqa: BLE001 - a neighbour that did not report
        stats = {"report": "missing"}
    p.join(10)
    if p.is_alive():
        p.kill()
    return r, stats


def raise_nofile(n):
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = min(hard, max(soft, n + 256))
    if want > soft:
        resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
    return resource.getrlimit(resource.RLIMIT_NOFILE)[0]


def hold_sockets(url, n, half_frame_bytes=0):
    """Opens n sockets that never finish (idle, or with a half-sent frame); returns them."""
    host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
    socks = []
    for _ in range(n):
        try:
            s = socket.create_connection((host, int(port)), timeout=5)
        except OSError:
            break
        if half_frame_bytes:
            try:
                s.sendall(f"GET /ws HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                          f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n".encode())
                s.settimeout(2)
                s.recv(1024)
                s.sendall(bytes([0x82, 0xFF]) + struct.pack(">Q", half_frame_bytes) + b"\x01\x02\x03\x04")
                s.setblocking(False)
                chunk = b"\x00" * (1 << 16)
                sent, goal = 0, half_frame_bytes - 1024
                while sent < goal:
                    try:
                        sent += s.send(chunk[: min(len(chunk), goal - sent)])
                    except BlockingIOError:
                        break  # the server stopped reading this one (budget) or its buffer is full
                    except OSError:
                        break
            except OSError:
                pass
        socks.append(s)
    return socks


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nina", default="target/release/nina")
    ap.add_argument("--model", default="models/mt10-mlp.safetensors")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--url", help="use a running server instead of starting one (no RSS figures)")
    ap.add_argument("--server-args", default="", help="extra `nina serve` arguments")
    ap.add_argument("--clients", default="8", help="comma-separated client counts, one run each")
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--timeout", type=float, default=60.0)
    ap.add_argument("--slow-reader", action="store_true")
    ap.add_argument("--protocol-samples", default="",
                    help="comma-separated sample counts: round trip and reply size in each reply form (protocol 1 vs 2)")
    ap.add_argument("--storm", type=int, default=0)
    ap.add_argument("--idle-sockets", type=int, default=0)
    ap.add_argument("--half-frames", type=int, default=0)
    ap.add_argument("--hostile", action="store_true", help="the hostile-neighbour scenario (see above)")
    ap.add_argument("--hostile-requests", type=int, default=50,
                    help="requests per well-behaved client in the hostile scenario (alone, then beside it)")
    ap.add_argument("--rss-bound-mb", type=float, default=0, help="fail if server RSS ever exceeds this")
    ap.add_argument("--settle", type=float, default=11.0,
                    help="seconds to wait for the server's handshake timeout (default 10 s) to drop idle sockets")
    ap.add_argument("--json")
    args = ap.parse_args()
    report = {"model": args.model, "backend": args.backend, "cpu": os.cpu_count(), "runs": [], "scenarios": []}
    failed = []
    for clients in [int(c) for c in args.clients.split(",") if c]:
        raise_nofile(clients * 2 + args.idle_sockets + args.half_frames)
        proc, url = (None, args.url) if args.url else spawn_server(
            args.nina, args.model, args.backend, 0,
            ["--max-connections", str(max(256, 2 * clients + 16))] + args.server_args.split())
        try:
            with NinaClient(url) as c:
                meta = c.metadata()
            rss0 = rss_kb(proc.pid) if proc else None
            r = asyncio.run(load(url, meta, clients, args.requests, args.samples, args.timeout))
            r["server_rss_mb"] = {"before": rss0 and round(rss0 / 1024, 1),
                                  "after": (rss_kb(proc.pid) or 0) / 1024 if proc else None}
            r.pop("expected")
            report["runs"].append(r)
            print(f"{clients:4d} clients x {args.requests}: {r['replies']} replies, lost {r['lost']}, crossed "
                  f"{r['crossed']}, errors {r['errors']}; {r['throughput_per_s']} replies/s; latency ms p50 "
                  f"{r['latency_ms']['p50']} p90 {r['latency_ms']['p90']} p99 {r['latency_ms']['p99']}; server RSS "
                  f"{r['server_rss_mb']['before']} -> {r['server_rss_mb']['after'] and round(r['server_rss_mb']['after'], 1)} MB",
                  flush=True)
            if r["lost"] or r["crossed"] or r["errors"] or r["expected_errors"]:
                failed.append(f"{clients} clients: lost {r['lost']}, crossed {r['crossed']}, errors {r['errors']}")
            scen = scenarios(args, url, meta, proc)
            report["scenarios"].extend(scen)
            failed.extend(s["failure"] for s in scen if s.get("failure"))
        finally:
            if proc:
                stop_server(proc)
    report["failures"] = failed
    finish(report, failed, args.json)


def finish(report, failed, json_path):
    """Writes the report (if asked) and ends: exit 1 listing the failures, or says all passed."""
    if json_path:
        with open(json_path, "w") as f:
            json.dump(report, f, indent=1)
    if failed:
        print("FAILED:\n  " + "\n  ".join(failed))
        sys.exit(1)
    print("all checks passed")


def scenarios(args, url, meta, proc):
    out = []

    def check(name, extra, serve=True):
        code, body, ms = health(url)
        rss = rss_kb(proc.pid) / 1024 if proc else None
        rec = {"scenario": name, "health": code, "health_ms": round(ms, 1),
               "server_rss_mb": rss and round(rss, 1), **extra}
        rec["serves"] = None
        if serve:
            try:
                with NinaClient(url, timeout=30) as c:
                    key, vals, task = observation(meta, 1, 1)
                    kw = {key: vals}
                    if task is not None:
                        kw["task"] = task
                    c.infer(**kw, seed=1)
                rec["serves"] = True
            except Exception as e:  # noqa: BLE001 - any failure to serve is the finding
                rec["serves"] = False
                rec["serve_error"] = str(e)
        problems = []
        if code != 200:
            problems.append(f"/health answered {code}")
        if rec["serves"] is False:
            problems.append(f"a request was not served ({rec.get('serve_error')})")
        if args.rss_bound_mb and rss and rss > args.rss_bound_mb:
            problems.append(f"server RSS {rss:.0f} MB over the bound of {args.rss_bound_mb} MB")
        if problems:
            rec["failure"] = f"{name}: " + "; ".join(problems)
        print(f"  {name}: /health {code} in {ms:.1f} ms, serves {rec['serves']}, server RSS "
              f"{rec['server_rss_mb']} MB {extra}", flush=True)
        out.append(rec)

    if args.protocol_samples:
        for n in [int(x) for x in args.protocol_samples.split(",")]:
            r = asyncio.run(protocol_rtt(url, meta, n))
            rec = {"scenario": f"reply forms at {n} samples", **r}
            print(f"  reply forms, 1 observation x {n} samples: protocol 1 (arrays) {r['protocol_1']['median_ms']} ms, "
                  f"{r['protocol_1']['reply_bytes']} bytes; protocol 2 (f32 bin) {r['protocol_2']['median_ms']} ms, "
                  f"{r['protocol_2']['reply_bytes']} bytes", flush=True)
            out.append(rec)
    if args.slow_reader:
        res = {}
        t = threading.Thread(target=lambda: res.update(got=asyncio.run(slow_reader(url, meta, 32, 0.05))))
        t.start()
        fast = asyncio.run(load(url, meta, 4, 50, 1, args.timeout))
        t.join()
        check("slow reader", {"slow_reader_replies": res.get("got"), "others_lost": fast["lost"],
                              "others_crossed": fast["crossed"], "others_p99_ms": fast["latency_ms"]["p99"]})
        if fast["lost"] or fast["crossed"] or res.get("got") != 32:
            out[-1]["failure"] = "slow reader: " + json.dumps({k: out[-1][k] for k in ("slow_reader_replies", "others_lost", "others_crossed")})
    if args.storm:
        t0 = time.perf_counter()
        n = storm(url, args.storm)
        check("connect-and-drop storm", {"connections": n, "wall_s": round(time.perf_counter() - t0, 2)})
    if args.idle_sockets:
        socks = hold_sockets(url, args.idle_sockets)
        time.sleep(1.0)
        # While they fill every slot /health still answers (new work gets a 503 naming the limit) ...
        check("idle sockets (held)", {"held": len(socks)}, serve=False)
        # ... and once the handshake timeout has dropped them, work is served again, the idle
        # sockets still open on this side.
        time.sleep(args.settle)
        check("idle sockets (after the handshake timeout)", {"held": len(socks), "waited_s": args.settle})
        for s in socks:
            s.close()
    if args.hostile:
        out.append(neighbour(args, url, meta, proc))
    if args.half_frames:
        frame = 8 << 20
        socks = hold_sockets(url, args.half_frames, half_frame_bytes=frame)
        time.sleep(1.0)
        check("half-sent maximum-size frames", {"held": len(socks), "frame_bytes": frame})
        for s in socks:
            s.close()
    return out


def neighbour(args, url, meta, proc):
    """8 well-behaved clients alone, then beside the hostile neighbour; RSS sampled throughout."""
    n_req = args.hostile_requests
    alone = asyncio.run(load(url, meta, 8, n_req, 1, args.timeout))
    code, h, _ = health(url)
    budget_mb = (h["memory"]["budget_bytes"] + h["memory"]["reserve_bytes"]) / 2**20 if code == 200 else 0
    rss0 = rss_kb(proc.pid) / 1024 if proc else None
    peak = [rss0 or 0]
    done = threading.Event()

    def sample():
        while not done.is_set():
            if proc:
                peak[0] = max(peak[0], (rss_kb(proc.pid) or 0) / 1024)
            time.sleep(0.05)

    t = threading.Thread(target=sample)
    t.start()
    near, stats = neighbour_run(url, meta, n_req, args.timeout, alone["expected"])
    done.set()
    t.join()
    code, h, ms = health(url)
    longest = stats.get("max_compute_ms", 0.0)
    bound = 2 * alone["latency_ms"]["p99"] + longest
    rec = {"scenario": "hostile neighbour", "alone": {k: alone[k] for k in ("latency_ms", "errors", "lost", "crossed", "throughput_per_s")},
           "with_neighbour": {k: near[k] for k in ("latency_ms", "errors", "lost", "crossed", "throughput_per_s")},
           "neighbour": stats, "p99_bound_ms": round(bound, 3), "longest_call_ms": round(longest, 3),
           "server_rss_mb": {"before": rss0 and round(rss0, 1), "peak": round(peak[0], 1),
                             "bound": rss0 and round(rss0 + budget_mb, 1)},
           "health_after": code, "memory_after": h.get("memory") if isinstance(h, dict) else h,
           "cancelled": h.get("model_thread", {}).get("cancelled") if isinstance(h, dict) else None}
    problems = []
    if near["errors"] or near["lost"] or near["crossed"]:
        problems.append(f"well-behaved clients: errors {near['errors']}, lost {near['lost']}, crossed {near['crossed']}")
    if near["latency_ms"]["p99"] > bound:
        problems.append(f"p99 {near['latency_ms']['p99']} ms past the bound {bound:.1f} ms")
    if proc and rss0 and peak[0] > rss0 + budget_mb:
        problems.append(f"RSS peak {peak[0]:.0f} MB past {rss0:.0f} MB + the budget {budget_mb:.0f} MB")
    if code != 200:
        problems.append(f"/health answered {code} after")
    if problems:
        rec["failure"] = "hostile neighbour: " + "; ".join(problems)
    a, w = alone["latency_ms"], near["latency_ms"]
    print(f"  hostile neighbour: 8 clients x {n_req} alone p50 {a['p50']} p99 {a['p99']} ms, errors {alone['errors']}; "
          f"with the neighbour p50 {w['p50']} p99 {w['p99']} ms (bound {bound:.1f}), errors {near['errors']}, lost "
          f"{near['lost']}, crossed {near['crossed']}; RSS {rec['server_rss_mb']}; neighbour {stats}; /health {code}",
          flush=True)
    return rec


if __name__ == "__main__":
    main()
