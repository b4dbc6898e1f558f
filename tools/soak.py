#!/usr/bin/env python3
"""Soak test for `nina serve`: mixed load for a long time, the server killed and restarted mid-run,
every reply checked against `nina sample` on the same seeds.

    python3 tools/soak.py --nina target/release/nina --model models/mt10-mlp.safetensors \
        --minutes 60 --restarts 2 --json soak.json

For `--minutes` it runs, each kind in its own process (so one kind's Python never delays another's):
- control-loop clients that ask for one chunk every `--period-ms` (50), half on the native protocol
  (`/ws`, tools' msgpack) and half through openpi's own client (`openpi_client.WebsocketClientPolicy`,
  the `/` dialect); each observation carries a seed, so its chunk is known in advance;
- a batch client asking for `--batch-samples` chunks of one observation per request, back to back;
- the hostile neighbour of `tools/loadtest.py --hostile` (two connections pipelining requests at the
  size limits, a never-finished fragmented message, requests dropped in flight), all the time;
- connections dropped and reopened: every client closes its connection every `--drop-s` seconds
  (the native clients alternately cleanly and abruptly with a request in flight, which they then send
  again; the openpi clients cleanly, as openpi's client can);
- the server killed with SIGKILL and started again on the same addresses `--restarts` times, evenly
  spaced; every client reconnects through its normal retry (a new connection, or for openpi a new
  `WebsocketClientPolicy`, tried every 0.2 s) and sends its unanswered request again;
- `/health` polled twice a second on the server's own health address (`--health-addr`);
- the server's RSS and open file descriptors sampled every `--sample-s` seconds (and reported first,
  last and highest over each server life's samples after its first `--warm-s`: flat or not).

Expected replies: before the run, `nina sample --seed S --json` (the same backend) for every
observation a client will send (each client cycles through its own pool, seeds distinct across
clients), packed to f32 bytes; a reply is good only if its actions and log p are those bits and its id
is the request's. The report (printed, and `--json`) gives per client: requests, replies, lost (sent and
never answered), crossed (another request's reply, or different bits), error replies, reply timeouts on
an open connection, connections broken outside the restarts, reconnects, the first good reply after
each restart; p50/p99/p99.9/max latency per client kind (requests answered at their first try; those
sent again after a broken connection are counted apart with their wait); RSS and fds per sample;
/health answers outside and inside the restart windows.

It fails (exit 1) on a lost, crossed, erroneous or timed-out reply of any well-behaved client, a
connection broken outside a restart, a client with no good reply after a restart, /health failing
outside a restart window, RSS past the server's idle RSS plus its memory budget and reserve (from /health; --max-memory-bytes
is 128 MiB here unless --server-args says) plus `--rss-slack-mb`, or a client process that did not finish.
It asserts nothing about time: latency is reported, not checked. Needs msgpack, websockets, numpy and
openpi-client (`--openpi no` leaves the openpi clients out).
"""
import argparse
import asyncio
import hashlib
import json
import multiprocessing as mp
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor

import msgpack

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from loadtest import f32_bytes, finish, hostile, raise_nofile, rss_kb  # noqa: E402
from nina_client import NinaClient, spawn_server  # noqa: E402

try:
    from websockets.asyncio.client import connect as ws_connect
except ImportError:  # websockets < 13
    from websockets import connect as ws_connect


# ---- what each client sends, and what it must get back ----

def pool_items(meta, name, n):
    """Client `name`'s observations: (key, values, task, seed), seeds distinct across clients."""
    enc = meta.get("encoder")
    dim = int(enc["state_dim"]) if enc else int(meta["config"]["vlm_dim"])
    tasks = int((enc or {}).get("num_tasks") or 0)
    out = []
    for k in range(n):
        d = hashlib.sha256(f"{name}/{k}".encode()).digest()
        vals = [((d[j % 32] + 11 * j) % 200) / 100.0 - 1.0 for j in range(dim)]
        seed = int.from_bytes(d[:6], "little")
        out.append(("obs" if enc else "h", vals, (k % tasks) if tasks else None, seed))
    return out


def expected(nina, model, backend, item, samples):
    """`nina sample` for one item: (actions f32 bytes, log p f32 bytes)."""
    _, vals, task, seed = item
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        cmd = [nina, "sample", "--model", model, "--backend", backend, "--obs", ",".join(repr(v) for v in vals),
               "--seed", str(seed), "--n", str(samples), "--json", f.name]
        if task is not None:
            cmd += ["--task", str(task)]
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        d = json.load(open(f.name))
    return f32_bytes(d["expected"]), f32_bytes(d["expected_log_prob"])


class DroppedOnPurpose(Exception):
    """A client's own abrupt drop (told apart from a connection the server or the network broke)."""


class Rec:
    """One client's counts (plain data, sent back to the main process)."""

    def __init__(self, name, kind):
        self.d = {"name": name, "kind": kind, "sent": 0, "answered": 0, "good": 0, "crossed": 0,
                  "errors": 0, "error_samples": [], "timeouts": 0, "broken": [], "reconnects": 0,
                  "abandoned": 0, "lat_ms": [], "retried_wait_ms": [], "good_times": [],
                  "unanswered_at_deadline": 0, "finished": False}

    def check(self, rep, rid, want):
        """Counts one reply: an error reply, another request's or different bits (crossed), or good."""
        self.d["answered"] += 1
        if "error" in rep:
            self.error(rep.get("error"))
            return False
        try:
            ok = rep.get("id", rid) == rid and want(rep)
        except (KeyError, TypeError, ValueError):  # a reply without the fields: not this request's answer
            ok = False
        if not ok:
            self.d["crossed"] += 1
        return ok

    def good(self, ms, first_try):
        d = self.d
        d["good"] += 1
        (d["lat_ms"] if first_try else d["retried_wait_ms"]).append(round(ms, 3))
        d["good_times"].append(round(time.time(), 3))

    def error(self, msg):
        self.d["errors"] += 1
        if len(self.d["error_samples"]) < 5:
            self.d["error_samples"].append(str(msg)[:200])


# ---- the native protocol's clients (asyncio, one process) ----

async def ws_open(url, deadline, rec):
    while time.time() < deadline:
        try:
            ws = await ws_connect(url, max_size=64 << 20, compression=None, ping_interval=None, open_timeout=5)
            rec.d["reconnects"] += 1
            return ws
        except Exception:  # noqa: BLE001 - the server is down or restarting: the normal retry
            await asyncio.sleep(0.2)
    return None


async def native_client(url, name, kind, pool, want, period_s, deadline, drop_s, samples):
    rec = Rec(name, kind)
    rec.d["reconnects"] = -1  # the first connection is not a reconnect
    ws = await ws_open(url, deadline, rec)
    next_drop = time.time() + drop_s * (0.5 + random.random())
    abrupt = False
    k = 0
    next_t = time.monotonic()
    while ws is not None and time.time() < deadline:
        key, vals, task, seed = pool[k % len(pool)]
        m = {"type": "infer", "id": k, key: f32_bytes(vals), "seed": seed, "num_samples": samples,
             "return_log_prob": True}
        if task is not None:
            m["task"] = task
        msg = msgpack.packb(m, use_bin_type=True)
        rec.d["sent"] += 1
        t0, first = time.perf_counter(), True
        rep = None
        while rep is None:
            try:
                if time.time() >= next_drop and abrupt:
                    # Abruptly, with this request in flight: it is sent again on the next connection.
                    await ws.send(msg)
                    ws.transport.abort()
                    rec.d["abandoned"] += 1
                    raise DroppedOnPurpose()
                await ws.send(msg)
                raw = await asyncio.wait_for(ws.recv(), 10)
                rep = msgpack.unpackb(raw, raw=False)
            except asyncio.TimeoutError:
                rec.d["timeouts"] += 1
                ws.transport.abort()
            except Exception as e:  # noqa: BLE001 - a broken connection: reconnect and send again
                if isinstance(e, DroppedOnPurpose):
                    next_drop, abrupt = time.time() + drop_s, not abrupt
                else:
                    rec.d["broken"].append(round(time.time(), 3))
            if rep is None:
                first = False
                ws = await ws_open(url, deadline, rec)
                if ws is None:
                    # The run ended while this request waited for a connection: not a lost reply.
                    rec.d["unanswered_at_deadline"] += 1
                    rec.d["finished"] = True
                    return rec.d
        ms = (time.perf_counter() - t0) * 1e3
        exp = want[k % len(pool)]
        if rep.get("type") == "error":
            rep = {"error": rep.get("error")}
        if rec.check(rep, k, lambda r: (bytes(r["actions"]), bytes(r["log_prob"])) == exp):
            rec.good(ms, first)
        k += 1
        if time.time() >= next_drop and not abrupt:
            await ws.close()
            next_drop, abrupt = time.time() + drop_s, True
            ws = await ws_open(url, deadline, rec)
        if period_s:
            next_t = max(next_t + period_s, time.monotonic())
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
    if ws is not None:
        await ws.close()
    rec.d["finished"] = True
    return rec.d


def native_process(url, specs, deadline, drop_s, hostile_on, meta, out_q):
    """Native control-loop clients, or the batch client with the hostile neighbour."""
    async def run():
        stop = asyncio.Event()
        stats = {}
        neighbour = asyncio.ensure_future(hostile(url, meta, stop, stats)) if hostile_on else None
        recs = await asyncio.gather(*(native_client(url, n, kind, pool, want, period, deadline, drop_s, samples)
                                      for n, kind, pool, want, period, samples in specs), return_exceptions=True)
        recs = [r if isinstance(r, dict) else {"name": s[0], "kind": s[1], "crashed": repr(r)}
                for r, s in zip(recs, specs)]
        if neighbour:
            # The neighbour runs to the end, with or without clients beside it in this process.
            await asyncio.sleep(max(0.0, deadline - time.time()))
            stop.set()
            try:
                await asyncio.wait_for(neighbour, 30)
            except asyncio.TimeoutError:
                neighbour.cancel()
        return recs, {k: sorted(v) if isinstance(v, set) else v for k, v in stats.items()}
    out_q.put(asyncio.run(run()))


# ---- openpi's own client (sync, a thread per client, one process) ----

def openpi_infer(pol, obs, timeout):
    """`WebsocketClientPolicy.infer` (the same packer, connection and error rule) with a time limit on
    the reply, which infer itself does not have: a reply that never comes raises TimeoutError."""
    from openpi_client import msgpack_numpy
    pol._ws.send(pol._packer.pack(obs))
    response = pol._ws.recv(timeout=timeout)
    if isinstance(response, str):
        raise RuntimeError(f"Error in inference server:\n{response}")
    return msgpack_numpy.unpackb(response)


def openpi_client_run(url, name, pool, want, period_s, deadline, drop_s, recs):
    import numpy as np
    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    rec = Rec(name, "control-openpi")
    recs.append(rec.d)
    try:
        openpi_loop(url, pool, want, period_s, deadline, drop_s, rec, np, WebsocketClientPolicy)
        rec.d["finished"] = True
    except Exception as e:  # noqa: BLE001 - reported, and a failure
        rec.d["crashed"] = repr(e)


def openpi_loop(url, pool, want, period_s, deadline, drop_s, rec, np, WebsocketClientPolicy):

    def open_policy():
        while time.time() < deadline:
            try:
                p = WebsocketClientPolicy(url)
                rec.d["reconnects"] += 1
                return p
            except Exception:  # noqa: BLE001 - down or restarting: try again
                time.sleep(0.2)
        return None

    pol = open_policy()
    rec.d["reconnects"] = 0
    next_drop = time.time() + drop_s * (0.5 + random.random())
    k = 0
    next_t = time.monotonic()
    while pol is not None and time.time() < deadline:
        _, vals, task, seed = pool[k % len(pool)]
        obs = {"observation/state": np.asarray(vals, np.float32), "seed": seed,
               "prompt": "soak", "observation/image": np.zeros((8, 8, 3), np.uint8)}
        if task is not None:
            obs["task"] = task
        rec.d["sent"] += 1
        t0, first = time.perf_counter(), True
        rep = None
        while rep is None:
            try:
                rep = openpi_infer(pol, obs, 10)
            except RuntimeError as e:  # an error reply (a text frame): the connection stays open
                rep = {"error": str(e)}
            except TimeoutError:  # no reply on an open connection: counted, then as a broken one
                rec.d["timeouts"] += 1
            except Exception:  # noqa: BLE001 - a broken connection: a new client, the request again
                rec.d["broken"].append(round(time.time(), 3))
            if rep is None:
                first = False
                try:
                    pol._ws.close()
                except Exception:  # noqa: BLE001
                    pass
                pol = open_policy()
                if pol is None:
                    rec.d["unanswered_at_deadline"] += 1
                    return
        ms = (time.perf_counter() - t0) * 1e3
        exp = want[k % len(pool)]
        fp = lambda r: (np.asarray(r["actions"], np.float32).tobytes(),  # noqa: E731
                        np.asarray([r["log_prob"]], np.float32).tobytes())
        if rec.check(rep, k, lambda r: fp(r) == exp):
            rec.good(ms, first)
        k += 1
        if time.time() >= next_drop:
            try:
                pol._ws.close()
            except Exception:  # noqa: BLE001
                pass
            next_drop = time.time() + drop_s
            pol = open_policy()
        next_t = max(next_t + period_s, time.monotonic())
        time.sleep(max(0.0, next_t - time.monotonic()))


def openpi_process(url, specs, deadline, drop_s, out_q):
    recs = []
    threads = [threading.Thread(target=openpi_client_run, args=(url, *s, deadline, drop_s, recs), daemon=True)
               for s in specs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(max(1.0, deadline - time.time() + 30))
    # A thread still running (hung) has `finished` False: the main process fails it.
    out_q.put(([dict(r) for r in recs], {}))


# ---- the server, and what is sampled from it ----

def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fds(pid):
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def get_health(port, timeout=2.0):
    t = time.perf_counter()
    try:
        with urllib.request.build_opener(urllib.request.ProxyHandler({})).open(
                f"http://127.0.0.1:{port}/health", timeout=timeout) as r:
            return r.status, json.loads(r.read().decode()), (time.perf_counter() - t) * 1e3
    except urllib.error.HTTPError as e:
        return e.code, None, (time.perf_counter() - t) * 1e3
    except OSError:
        return None, None, (time.perf_counter() - t) * 1e3


def start(args, port, hport):
    """The server on fixed addresses; retried while the old one's port is still being let go."""
    extra = ["--health-addr", f"127.0.0.1:{hport}", "--max-connections", "256"] + args.server_args.split()
    if "--max-memory-bytes" not in args.server_args:
        extra += ["--max-memory-bytes", str(args.max_memory_mb << 20)]
    t_end = time.time() + 30
    while True:
        try:
            return spawn_server(args.nina, args.model, args.backend, port, extra)
        except RuntimeError:
            if time.time() > t_end:
                raise
            time.sleep(0.2)


def pct(xs, p):
    if not xs:
        return None
    xs = sorted(xs)
    return round(xs[min(len(xs) - 1, int(p * (len(xs) - 1) + 0.5))], 3)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nina", default="target/release/nina")
    ap.add_argument("--model", default="models/mt10-mlp.safetensors")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--restarts", type=int, default=2, help="SIGKILL and restart the server this many times")
    ap.add_argument("--native", type=int, default=4, help="control-loop clients on the native protocol")
    ap.add_argument("--openpi", type=int, default=4, help="control-loop clients through openpi's client (0: none)")
    ap.add_argument("--period-ms", type=float, default=50.0, help="a control-loop client's period")
    ap.add_argument("--batch-samples", type=int, default=256, help="chunks per request of the batch client (0: none)")
    ap.add_argument("--pool", type=int, default=16, help="distinct observations (seeds) per client")
    ap.add_argument("--no-hostile", action="store_true", help="leave the hostile neighbour out")
    ap.add_argument("--drop-s", type=float, default=30.0, help="each client drops its connection this often")
    ap.add_argument("--sample-s", type=float, default=60.0, help="RSS and fds sampled this often")
    ap.add_argument("--max-memory-mb", type=int, default=128, help="the server's --max-memory-bytes, in MiB")
    ap.add_argument("--rss-slack-mb", type=float, default=32.0,
                    help="RSS may pass idle RSS + the memory budget by this much (allocator slack)")
    ap.add_argument("--warm-s", type=float, default=120.0,
                    help="RSS and fds are reported first -> last -> max over the samples this long into each server's life")
    ap.add_argument("--server-args", default="", help="extra `nina serve` arguments")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.openpi:
        try:
            import numpy  # noqa: F401
            import openpi_client  # noqa: F401
        except ImportError as e:
            sys.exit(f"--openpi {args.openpi} needs numpy and openpi-client ({e}); --openpi 0 leaves them out")
    raise_nofile(4096)
    port, hport = free_port(), free_port()
    url = f"ws://127.0.0.1:{port}"
    proc, _ = start(args, port, hport)
    with NinaClient(url + "/ws") as c:
        meta = c.metadata()
    st, body, _ = get_health(hport)
    if st != 200 or not body:
        sys.exit(f"the server's /health on 127.0.0.1:{hport} answered {st}")
    mem = body["memory"]
    budget = mem["budget_bytes"] + mem["reserve_bytes"]

    # Every client's pool and its expected replies, from `nina sample`.
    clients = ([(f"native-{i}", "control-native", 1) for i in range(args.native)]
               + [(f"openpi-{i}", "control-openpi", 1) for i in range(args.openpi)]
               + ([("batch-0", "batch", args.batch_samples)] if args.batch_samples else []))
    t = time.time()
    pools = {n: pool_items(meta, n, args.pool if kind != "batch" else 4) for n, kind, _ in clients}
    jobs = [(n, i, s) for n, _, s in clients for i in range(len(pools[n]))]
    with ThreadPoolExecutor(os.cpu_count() or 2) as ex:
        res = list(ex.map(lambda j: expected(args.nina, args.model, args.backend, pools[j[0]][j[1]], j[2]), jobs))
    want = {n: [] for n, _, _ in clients}
    for (n, _, _), r in zip(jobs, res):
        want[n].append(r)
    print(f"expected replies: {len(jobs)} `nina sample` runs in {time.time() - t:.1f} s", flush=True)

    time.sleep(1.0)
    idle_rss = rss_kb(proc.pid)
    t_start = time.time()
    deadline = t_start + args.minutes * 60
    period = args.period_ms / 1e3
    ctx = mp.get_context("spawn")
    out_q = ctx.Queue()
    procs = []
    nat = [(n, k, pools[n], want[n], period, 1) for n, k, _ in clients if k == "control-native"]
    if nat:
        procs.append(ctx.Process(target=native_process, args=(url + "/ws", nat, deadline, args.drop_s, False, meta, out_q)))
    opi = [(n, pools[n], want[n], period) for n, k, _ in clients if k == "control-openpi"]
    if opi:
        procs.append(ctx.Process(target=openpi_process, args=(url, opi, deadline, args.drop_s, out_q)))
    bat = [(n, k, pools[n], want[n], 0.0, args.batch_samples) for n, k, _ in clients if k == "batch"]
    if bat or not args.no_hostile:
        procs.append(ctx.Process(target=native_process,
                                 args=(url + "/ws", bat, deadline, args.drop_s, not args.no_hostile, meta, out_q)))
    for p in procs:
        p.start()

    # /health on its own address, twice a second, all the time.
    health_log = []
    stop_health = threading.Event()

    def poll():
        while not stop_health.is_set():
            st, body, ms = get_health(hport)
            health_log.append((round(time.time(), 3), st, round(ms, 2)))
            stop_health.wait(0.5)
    hp = threading.Thread(target=poll, daemon=True)
    hp.start()

    kills = [t_start + args.minutes * 60 * (i + 1) / (args.restarts + 1) for i in range(args.restarts)]
    restarts, samples, lives = [], [], [{"started": round(t_start, 3), "idle_rss_mb": round((idle_rss or 0) / 1024, 1)}]
    next_sample = t_start
    while time.time() < deadline:
        now = time.time()
        if now >= next_sample:
            st, body, _ = get_health(hport)
            samples.append({"t_s": round(now - t_start, 1), "life": len(restarts),
                            "rss_mb": round((rss_kb(proc.pid) or 0) / 1024, 1), "fds": fds(proc.pid),
                            "health": st, "held_bytes": (body or {}).get("memory", {}).get("held_bytes"),
                            "connections": (body or {}).get("connections")})
            print(f"[{samples[-1]['t_s']:7.1f} s] life {len(restarts)}: RSS {samples[-1]['rss_mb']} MB, "
                  f"fds {samples[-1]['fds']}, /health {st}", flush=True)
            next_sample += args.sample_s
        if kills and now >= kills[0]:
            kills.pop(0)
            t_kill = time.time()
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            proc, _ = start(args, port, hport)
            t_up = time.time()
            while get_health(hport)[0] != 200 and time.time() < t_up + 30:
                time.sleep(0.05)
            t_ok = time.time()
            restarts.append({"killed": round(t_kill, 3), "listening": round(t_up, 3), "healthy": round(t_ok, 3),
                             "down_s": round(t_ok - t_kill, 3)})
            lives.append({"started": round(t_up, 3), "idle_rss_mb": round((rss_kb(proc.pid) or 0) / 1024, 1)})
            print(f"[{t_kill - t_start:7.1f} s] SIGKILL; listening again after {t_up - t_kill:.2f} s, "
                  f"/health 200 after {t_ok - t_kill:.2f} s", flush=True)
            continue
        time.sleep(min(0.2, max(0.0, min([next_sample, deadline] + kills) - time.time())))

    recs, neighbour = [], {}
    unfinished = 0
    for _ in procs:
        try:
            r, s = out_q.get(timeout=120)
            recs.extend(r)
            neighbour.update(s)
        except Exception:  # noqa: BLE001 - a client process that never reported
            unfinished += 1
    for p in procs:
        p.join(10)
        if p.is_alive():
            p.kill()
    stop_health.set()
    hp.join(5)
    final = {"rss_mb": round((rss_kb(proc.pid) or 0) / 1024, 1), "fds": fds(proc.pid)}
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()

    # ---- the report ----
    windows = [(r["killed"], r["healthy"] + 1.0) for r in restarts]
    in_window = lambda t: any(a <= t <= b for a, b in windows)  # noqa: E731
    failures = []
    if unfinished:
        failures.append(f"{unfinished} client process(es) did not report")
    per_client = []
    for d in [d for d in recs if "crashed" in d and "sent" not in d]:
        failures.append(f"{d['name']}: the client crashed: {d['crashed']}")
    recs = [d for d in recs if "sent" in d]
    for d in recs:
        broken_out = [t for t in d["broken"] if not in_window(t)]
        after = []
        for r in restarts:
            later = [t for t in d["good_times"] if t >= r["killed"]]
            after.append(round(min(later) - r["killed"], 3) if later else None)
        # A request still waiting for a connection when the run ended is not a lost reply.
        lost = d["sent"] - d["answered"] - d["unanswered_at_deadline"]
        row = {k: d[k] for k in ("name", "kind", "sent", "answered", "good", "crossed", "errors", "error_samples",
                                 "timeouts", "reconnects", "abandoned", "unanswered_at_deadline", "finished")}
        row["crashed"] = d.get("crashed")
        row.update(lost=lost, broken_in_restarts=len(d["broken"]) - len(broken_out), broken_outside=len(broken_out),
                   first_good_after_kill_s=after, retried=len(d["retried_wait_ms"]),
                   retried_wait_ms_max=max(d["retried_wait_ms"], default=None))
        per_client.append(row)
        bad = {k: row[k] for k in ("lost", "crossed", "errors", "timeouts", "broken_outside") if row[k]}
        if bad or not d["finished"]:
            why = "" if d["finished"] else f" did not finish ({d.get('crashed') or 'hung'})"
            failures.append(f"{d['name']}: {bad}{why} {d['error_samples'][:2]}")
        if d["good"] == 0:
            failures.append(f"{d['name']}: no good reply at all")
        if any(a is None for a in after):
            failures.append(f"{d['name']}: no good reply after restart(s) {[i for i, a in enumerate(after) if a is None]}")
    kinds = {}
    for d in recs:
        kinds.setdefault(d["kind"], {"lat": [], "retried": []})
        kinds[d["kind"]]["lat"] += d["lat_ms"]
        kinds[d["kind"]]["retried"] += d["retried_wait_ms"]
    latency = {k: {"replies": len(v["lat"]), "p50": pct(v["lat"], 0.5), "p99": pct(v["lat"], 0.99),
                   "p99_9": pct(v["lat"], 0.999), "max": max(v["lat"], default=None),
                   "retried": len(v["retried"]), "retried_max_ms": max(v["retried"], default=None)}
               for k, v in kinds.items()}
    h_out = [h for h in health_log if not in_window(h[0])]
    h_bad = [h for h in h_out if h[1] != 200]
    health = {"polls": len(health_log), "outside_restarts": len(h_out), "failed_outside": len(h_bad),
              "failed_samples": h_bad[:5], "inside_restarts": len(health_log) - len(h_out),
              "max_ms_outside": max((h[2] for h in h_out), default=None)}
    if h_bad:
        failures.append(f"/health failed {len(h_bad)} times outside the restarts: {h_bad[:3]}")
    for i, life in enumerate(lives):
        s = [x for x in samples if x["life"] == i]
        bound = life["idle_rss_mb"] + budget / 1048576 + args.rss_slack_mb
        life.update(samples=len(s), rss_max_mb=max((x["rss_mb"] for x in s), default=None),
                    fds_max=max((x["fds"] or 0 for x in s), default=None), rss_bound_mb=round(bound, 1))
        # Flat or not: the samples after the first --warm-s seconds of this server's life.
        warm = [x for x in s if x["t_s"] >= life["started"] - t_start + args.warm_s]
        if warm:
            life["after_warmup"] = {
                "samples": len(warm), "from_s": warm[0]["t_s"],
                "rss_mb": [warm[0]["rss_mb"], warm[-1]["rss_mb"], max(x["rss_mb"] for x in warm)],
                "fds": [warm[0]["fds"], warm[-1]["fds"], max(x["fds"] or 0 for x in warm)]}
        over = [x for x in s if x["rss_mb"] > bound]
        if over:
            failures.append(f"server life {i}: RSS {over[0]['rss_mb']} MB past idle + budget + slack = {bound:.1f} MB")
    report = {"tool": "tools/soak.py", "argv": sys.argv[1:], "model": args.model, "backend": args.backend,
              "cpus": os.cpu_count(), "minutes": args.minutes, "memory_budget_bytes": budget,
              "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
              "restarts": restarts, "lives": lives, "samples": samples, "final": final, "health": health,
              "latency_ms": latency, "clients": per_client, "neighbour": neighbour, "failures": failures}
    print(f"\n{'client':<12} {'sent':>7} {'good':>7} {'lost':>5} {'crossed':>7} {'errors':>6} {'t/o':>4} "
          f"{'broken in/out':>13} {'reconn':>6} {'retried':>7}  first good after each kill (s)")
    for r in per_client:
        print(f"{r['name']:<12} {r['sent']:>7} {r['good']:>7} {r['lost']:>5} {r['crossed']:>7} {r['errors']:>6} "
              f"{r['timeouts']:>4} {r['broken_in_restarts']:>6}/{r['broken_outside']:<6} {r['reconnects']:>6} "
              f"{r['retried']:>7}  {r['first_good_after_kill_s']}")
    for k, v in latency.items():
        print(f"{k:<15} {v['replies']:>7} replies at first try: p50 {v['p50']} p99 {v['p99']} p99.9 {v['p99_9']} "
              f"max {v['max']} ms; {v['retried']} sent again after a broken connection (longest wait {v['retried_max_ms']} ms)")
    print(f"/health: {health['polls']} polls, {health['failed_outside']} failed outside the restart windows "
          f"(slowest {health['max_ms_outside']} ms); restarts: {[r['down_s'] for r in restarts]} s down")
    for i, life in enumerate(lives):
        print(f"server life {i}: idle RSS {life['idle_rss_mb']} MB, max {life['rss_max_mb']} MB "
              f"(bound {life['rss_bound_mb']}), fds max {life['fds_max']}, {life['samples']} samples", end="")
        w = life.get("after_warmup")
        print(f"; after its first {args.warm_s:g} s: RSS {w['rss_mb'][0]} -> {w['rss_mb'][1]} MB (max {w['rss_mb'][2]}), "
              f"fds {w['fds'][0]} -> {w['fds'][1]} (max {w['fds'][2]})" if w else "")
    print(f"neighbour: {neighbour}")
    finish(report, failures, args.json)


if __name__ == "__main__":
    main()
