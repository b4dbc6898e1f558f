#!/usr/bin/env python3
"""A stand-in for `nina serve` (docs/protocol.md) that returns zeros, for smoke-testing Python clients.

Speaks the same protocol: binary msgpack frames on ws://HOST:PORT/ws, GET /health, the request types
infer / log_prob / reset / metadata, input validation with {"type": "error", "id", "error"} replies
(the connection stays open), code 1009 for frames over --max-frame-bytes. Actions are all zero (shape
[B, n, T, D]) and log-probs are zero. Not a model: only for tests.

--metaworld-expert: for `infer` with `obs`, answer with the MetaWorld scripted policy of MT10 task `task`
(tools/metaworld/mw_common.py order) applied to the observation, repeated T times: an oracle for checking
tools/metaworld/eval_client.py end to end (use --window 1 to get closed-loop expert behaviour).

    python tools/fake_nina_server.py --port 8765 --action-dim 4 --window 8 --state-dim 39 --num-tasks 10
"""
import argparse
import json
import math
import threading
import time

import msgpack
import numpy as np
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Response
from websockets.sync.server import serve


class BadRequest(Exception):
    pass


def floats(msg, key, expected=None):
    if key not in msg:
        raise BadRequest(f"missing field '{key}'")
    v = msg[key]
    if isinstance(v, (bytes, bytearray)):
        if len(v) % 4:
            raise BadRequest(f"'{key}': bin length {len(v)} is not a multiple of 4 (little-endian f32)")
        a = np.frombuffer(bytes(v), dtype="<f4")
    elif isinstance(v, list):
        if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
            raise BadRequest(f"'{key}': expected an array of numbers")
        a = np.asarray(v, dtype=np.float32)
    else:
        raise BadRequest(f"'{key}': expected an array of floats or bin, got {type(v).__name__}")
    if expected is not None and a.size != expected:
        raise BadRequest(f"'{key}': expected {expected} values, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise BadRequest(f"'{key}': NaN or infinity in input")
    return a


def integer(msg, key, default=None, lo=None):
    if key not in msg:
        if default is None:
            raise BadRequest(f"missing field '{key}'")
        return default
    v = msg[key]
    if not isinstance(v, int) or isinstance(v, bool):
        raise BadRequest(f"'{key}': expected an integer, got {type(v).__name__}")
    if lo is not None and v < lo:
        raise BadRequest(f"'{key}': must be >= {lo}, got {v}")
    return v


class FakeModel:
    def __init__(self, args):
        self.args = args
        self.T = args.window
        self.D = args.action_dim
        self.vlm_dim = args.vlm_dim
        self.config = {
            "backbone": "mlp", "n_layers": 4, "affine_dim": 64, "block_depth": 2, "n_heads": 4,
            "use_plu": True, "act_window_size": self.T, "action_dim": self.D, "vlm_dim": self.vlm_dim,
            "cond_dim": 64,
        }
        self.encoder = None
        if args.state_dim > 0:
            self.encoder = {
                "state_dim": args.state_dim, "num_tasks": args.num_tasks, "task_dim": 16,
                "hidden": [128], "state_mean": [0.0] * args.state_dim, "state_std": [1.0] * args.state_dim,
            }
        self.started = time.time()
        self.experts = {}

    def cond(self, msg):
        batch = integer(msg, "batch", 1, lo=1)
        has_h, has_obs = "h" in msg, "obs" in msg
        if has_h == has_obs:
            raise BadRequest("give exactly one of 'h' or 'obs'")
        if has_h:
            floats(msg, "h", batch * self.vlm_dim)
        else:
            if self.encoder is None:
                raise BadRequest("'obs': this model has no observation encoder; send 'h'")
            floats(msg, "obs", batch * self.encoder["state_dim"])
        task = msg.get("task", 0)
        tasks = task if isinstance(task, list) else [task]
        if isinstance(task, list) and len(task) != batch:
            raise BadRequest(f"'task': expected {batch} task ids, got {len(task)}")
        for t in tasks:
            if not isinstance(t, int) or isinstance(t, bool):
                raise BadRequest("'task': expected an integer or a list of integers")
            n_tasks = self.encoder["num_tasks"] if self.encoder else 0
            if has_obs and n_tasks > 0 and not 0 <= t < n_tasks:
                raise BadRequest(f"'task': task id {t} out of range (the model knows {n_tasks} tasks)")
        return batch

    def expert_actions(self, msg, b, n):
        import os
        import sys

        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "metaworld"))
        import mw_common

        mw_common.quiet_warnings()
        obs = floats(msg, "obs").reshape(b, -1).astype(np.float64)
        task = msg.get("task", 0)
        tasks = task if isinstance(task, list) else [task] * b
        out = np.zeros((b, n, self.T, self.D), np.float32)
        for i in range(b):
            name = mw_common.MT10_TASKS[tasks[i]]
            if name not in self.experts:
                self.experts[name] = mw_common.make_expert(name)
            out[i, :, :, :] = mw_common.clip_action(self.experts[name].get_action(obs[i]))[: self.D]
        return out.reshape(-1).tolist()

    def handle(self, msg):
        t0 = time.perf_counter()
        kind = msg.get("type")
        if not isinstance(kind, str):
            raise BadRequest("missing or non-string field 'type'")
        if kind == "infer":
            b = self.cond(msg)
            n = integer(msg, "num_samples", 1, lo=1)
            temp = msg.get("temperature", 1.0)
            if not isinstance(temp, (int, float)) or isinstance(temp, bool) or not math.isfinite(temp):
                raise BadRequest("'temperature': expected a finite number")
            if "seed" in msg:
                integer(msg, "seed")
            if "noise" in msg:
                floats(msg, "noise", b * n * self.T * self.D)
            for key in ("return_log_prob", "clamp"):
                if key in msg and not isinstance(msg[key], bool):
                    raise BadRequest(f"'{key}': expected a bool")
            time.sleep(self.args.delay_ms / 1e3)
            acts = [0.0] * (b * n * self.T * self.D)
            if self.args.metaworld_expert and "obs" in msg:
                acts = self.expert_actions(msg, b, n)
            reply = {
                "type": "infer",
                "actions": acts,
                "shape": [b, n, self.T, self.D],
                "batched_with": 1,
            }
            if msg.get("return_log_prob"):
                reply["log_prob"] = [0.0] * (b * n)
            ms = (time.perf_counter() - t0) * 1e3
            reply["timing_ms"] = {"server": ms, "compute": ms, "queue": 0.0}
            return reply
        if kind == "log_prob":
            b = self.cond(msg)
            n = integer(msg, "num_samples", 1, lo=1)
            floats(msg, "actions", b * n * self.T * self.D)
            return {"type": "log_prob", "log_prob": [0.0] * (b * n), "shape": [b, n]}
        if kind == "reset":
            integer(msg, "seed")
            return {"type": "reset", "ok": True}
        if kind == "metadata":
            return {
                "type": "metadata",
                "config": self.config,
                "backend": "fake",
                "adapter": "none",
                "model": {"name": "fake-zeros", "params": 0, "format": "nina/1"},
                "encoder": self.encoder,
                "action_stats": None,
                "max_frame_bytes": self.args.max_frame_bytes,
            }
        raise BadRequest(f"'type': unknown request type {kind!r}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--action-dim", type=int, default=4)
    ap.add_argument("--window", type=int, default=8, help="act_window_size T")
    ap.add_argument("--vlm-dim", type=int, default=64)
    ap.add_argument("--state-dim", type=int, default=39, help="0 = no observation encoder")
    ap.add_argument("--num-tasks", type=int, default=10)
    ap.add_argument("--max-frame-bytes", type=int, default=8 << 20)
    ap.add_argument("--delay-ms", type=float, default=0.0, help="pretend compute time per infer")
    ap.add_argument("--metaworld-expert", action="store_true",
                    help="answer infer(obs, task) with the MT10 scripted expert's action (an oracle for eval_client)")
    args = ap.parse_args()
    model = FakeModel(args)
    lock = threading.Lock()

    def process_request(connection, request):
        path = request.path.split("?", 1)[0]
        if path == "/health":
            body = json.dumps({"status": "ok", "model": "fake-zeros", "backend": "fake",
                               "uptime_s": time.time() - model.started}).encode()
            return Response(200, "OK", Headers([("Content-Type", "application/json"),
                                                ("Content-Length", str(len(body)))]), body)
        if path != "/ws":
            return connection.respond(404, "not found: use /ws or /health\n")
        return None

    def handler(ws):
        try:
            serve_connection(ws)
        except ConnectionClosed:
            pass  # e.g. an oversized frame (closed with 1009 by websockets) or a client gone away

    def serve_connection(ws):
        for raw in ws:
            rid = None
            try:
                if isinstance(raw, str):
                    raise BadRequest("text frames are not accepted; send one binary msgpack map")
                try:
                    msg = msgpack.unpackb(raw, raw=False)
                except Exception as e:  # noqa: BLE001
                    raise BadRequest(f"malformed msgpack: {type(e).__name__}: {e}")
                if not isinstance(msg, dict):
                    raise BadRequest("the request must be a msgpack map")
                rid = msg.get("id")
                with lock:
                    reply = model.handle(msg)
            except BadRequest as e:
                reply = {"type": "error", "error": str(e)}
            if rid is not None:
                reply["id"] = rid
            ws.send(msgpack.packb(reply, use_bin_type=True, use_single_float=True))

    with serve(handler, args.host, args.port, process_request=process_request,
               max_size=args.max_frame_bytes, compression=None) as server:
        print(f"fake nina server on ws://{args.host}:{args.port}/ws (T={args.window}, D={args.action_dim}, "
              f"vlm_dim={args.vlm_dim}, state_dim={args.state_dim})", flush=True)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
