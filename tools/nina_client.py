#!/usr/bin/env python3
"""Small synchronous Python client for `nina serve` (docs/protocol.md).

    from nina_client import NinaClient
    with NinaClient("ws://127.0.0.1:8000/ws") as c:
        meta = c.metadata()
        acts = c.infer(obs=obs, task=3, num_samples=4)            # [B, n, T, D] float32
        acts, lp = c.infer(h=h, return_log_prob=True)              # lp: [B, n]
        lp = c.log_prob(acts, h=h)                                 # [B, n]
        c.reset(seed=0)

Every message is one binary WebSocket frame holding a msgpack map. Float inputs are sent as `bin`
(little-endian f32), and replies decode in either form (protocol 2's f32 `bin`, protocol 1's arrays);
a 1-D `h`/`obs` is one observation, a 2-D one is a batch (`batch` = rows). A server with a token needs
`NinaClient(url, token=...)` or NINA_TOKEN in the environment. An error
reply raises `NinaError` (the connection stays usable). The reply of the last request is kept in
`client.last_reply` (e.g. `timing_ms`, `batched_with`).

Needs: numpy, msgpack, websockets (>= 13, for websockets.sync).
"""
import collections
import inspect
import itertools
import json
import os
import subprocess
import threading
import time
import urllib.error
import urllib.parse
import urllib.request

import msgpack
import numpy as np
from websockets.sync.client import connect

__all__ = ["NinaClient", "NinaError", "spawn_server", "stop_server"]


def spawn_server(nina, model, backend="cpu", port=0, extra_args=()):
    """Starts `NINA serve --model MODEL --backend BACKEND --port PORT` (port 0: a free one) and returns
    (process, url) once it says where it listens. The rest of its stdout is drained by a daemon thread
    so a long run never blocks on a full pipe; stop it with stop_server(process)."""
    cmd = [nina, "serve", "--model", model, "--backend", backend, "--port", str(port), *extra_args]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    if "ws://" not in line:
        p.kill()
        raise RuntimeError(f"{' '.join(cmd)} did not start: {line!r}")
    threading.Thread(target=collections.deque, args=(p.stdout, 0), daemon=True).start()
    return p, "ws://" + line.split("ws://", 1)[1].split()[0]


def stop_server(p, timeout=10.0):
    """Stops a server started by spawn_server: SIGTERM, then SIGKILL if it has not exited in `timeout` s."""
    p.terminate()
    try:
        p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


class NinaError(RuntimeError):
    """The server answered a request with {"type": "error", ...}."""

    def __init__(self, message, reply=None):
        super().__init__(message)
        self.reply = reply


def _f32_bin(x):
    a = np.ascontiguousarray(np.asarray(x, dtype="<f4"))
    return a.tobytes()


def _floats(v):
    """A reply's float field (msgpack array or bin of little-endian f32) as a float32 array."""
    if isinstance(v, (bytes, bytearray, memoryview)):
        return np.frombuffer(bytes(v), dtype="<f4").astype(np.float32)
    return np.asarray(v, dtype=np.float32)


class NinaClient:
    def __init__(self, url="ws://127.0.0.1:8000/ws", timeout=30.0, max_size=64 << 20, open_timeout=10.0,
                 token=None):
        """Connect to `url` (ws://HOST:PORT/ws; a URL without a path gets /ws). `token`: the server's
        shared secret (`nina serve --token` / NINA_TOKEN), sent as `Authorization: Bearer`; defaults to
        the NINA_TOKEN environment variable."""
        parts = urllib.parse.urlsplit(url)
        if parts.path in ("", "/"):
            parts = parts._replace(path="/ws")
        self.url = urllib.parse.urlunsplit(parts)
        self.timeout = timeout
        self.token = token if token is not None else os.environ.get("NINA_TOKEN") or None
        self._ids = itertools.count(1)
        self.last_reply = None
        kwargs = dict(max_size=max_size, compression=None, open_timeout=open_timeout, ping_interval=None)
        params = inspect.signature(connect).parameters
        if self.token:
            headers = {"Authorization": f"Bearer {self.token}"}
            kwargs["additional_headers" if "additional_headers" in params else "extra_headers"] = headers
        if "proxy" in params:  # websockets >= 15 honours *_PROXY variables by default; a local server needs none
            kwargs["proxy"] = None
        if "legacy" in params:  # websockets >= 17: return the connection itself, not a context manager
            kwargs["legacy"] = True
        self._ws = connect(self.url, **kwargs)

    # -- plumbing -----------------------------------------------------------------------------
    def request(self, msg):
        """Send one request map, return the reply map (raises NinaError on an error reply)."""
        msg = dict(msg)
        rid = next(self._ids)
        msg.setdefault("id", rid)
        self._ws.send(msgpack.packb(msg, use_bin_type=True))
        raw = self._ws.recv(timeout=self.timeout)
        if isinstance(raw, str):
            raise NinaError(f"server sent a text frame: {raw[:200]!r}")
        reply = msgpack.unpackb(raw, raw=False)
        self.last_reply = reply
        if not isinstance(reply, dict):
            raise NinaError(f"reply is not a map: {type(reply).__name__}", reply)
        if reply.get("type") == "error":
            raise NinaError(str(reply.get("error", "unknown error")), reply)
        if reply.get("id") != msg["id"]:
            raise NinaError(f"reply id {reply.get('id')!r} does not match request id {msg['id']!r}", reply)
        return reply

    @staticmethod
    def _cond(msg, h, obs, task):
        if (h is None) == (obs is None):
            raise ValueError("give exactly one of h or obs")
        key, x = ("h", h) if h is not None else ("obs", obs)
        x = np.asarray(x, dtype=np.float32)
        if x.ndim == 1:
            batch = 1
        elif x.ndim == 2:
            batch = x.shape[0]
        else:
            raise ValueError(f"{key} must be 1-D (one observation) or 2-D [B, dim], got shape {x.shape}")
        msg[key] = _f32_bin(x)
        msg["batch"] = int(batch)
        if task is not None:
            if np.ndim(task) == 0:
                msg["task"] = int(task)
            else:
                msg["task"] = [int(t) for t in np.asarray(task).reshape(-1)]
        return batch

    # -- requests -----------------------------------------------------------------------------
    def infer(self, h=None, obs=None, task=None, num_samples=1, temperature=1.0, seed=None, noise=None,
              return_log_prob=False, clamp=None):
        """Sample action chunks. Returns actions [B, n, T, D] (float32), and log_prob [B, n] as a second
        value when return_log_prob is true."""
        msg = {"type": "infer", "num_samples": int(num_samples), "temperature": float(temperature)}
        self._cond(msg, h, obs, task)
        if seed is not None:
            msg["seed"] = int(seed)
        if noise is not None:
            msg["noise"] = _f32_bin(np.asarray(noise, dtype=np.float32).reshape(-1))
        if return_log_prob:
            msg["return_log_prob"] = True
        if clamp is not None:
            msg["clamp"] = bool(clamp)
        reply = self.request(msg)
        shape = [int(s) for s in reply["shape"]]
        actions = _floats(reply["actions"]).reshape(shape)
        if return_log_prob:
            lp = _floats(reply["log_prob"]).reshape(shape[0], shape[1])
            return actions, lp
        return actions

    def log_prob(self, actions, h=None, obs=None, task=None):
        """log p(actions | h) for actions [B, n, T, D] (or [n, T, D] / [T, D] for B = 1); returns [B, n]."""
        a = np.asarray(actions, dtype=np.float32)
        if a.ndim == 2:
            a = a[None, None]
        elif a.ndim == 3:
            a = a[None]
        if a.ndim != 4:
            raise ValueError(f"actions must be [B, n, T, D], got shape {a.shape}")
        msg = {"type": "log_prob", "num_samples": int(a.shape[1]), "actions": _f32_bin(a.reshape(-1))}
        batch = self._cond(msg, h, obs, task)
        if batch != a.shape[0]:
            raise ValueError(f"actions have B={a.shape[0]} but the observations B={batch}")
        reply = self.request(msg)
        lp = _floats(reply["log_prob"])
        shape = reply.get("shape") or [a.shape[0], a.shape[1]]
        return lp.reshape([int(s) for s in shape])

    def reset(self, seed):
        """Restart this connection's noise stream with `seed`."""
        reply = self.request({"type": "reset", "seed": int(seed)})
        return bool(reply.get("ok", False))

    def metadata(self):
        """The server's metadata map (config, backend, adapter, model, encoder, action_stats, ...)."""
        reply = self.request({"type": "metadata"})
        reply.pop("id", None)
        return reply

    def health(self, timeout=5.0):
        """GET http://HOST:PORT/health (JSON)."""
        parts = urllib.parse.urlsplit(self.url)
        scheme = "https" if parts.scheme == "wss" else "http"
        url = urllib.parse.urlunsplit((scheme, parts.netloc, "/health", "", ""))
        req = urllib.request.Request(url)
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        try:
            with opener.open(req, timeout=timeout) as r:
                return json.loads(r.read().decode())
        except urllib.error.HTTPError as e:  # 503: stuck or gone; the body says which
            body = e.read().decode(errors="replace")
            try:
                return json.loads(body)
            except ValueError:
                raise NinaError(f"/health answered {e.code}: {body}") from None

    def ping_ms(self):
        """Round-trip time of a metadata request in milliseconds."""
        t = time.perf_counter()
        self.request({"type": "metadata"})
        return (time.perf_counter() - t) * 1e3

    def close(self):
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="query a nina server once")
    ap.add_argument("--url", default="ws://127.0.0.1:8000/ws")
    args = ap.parse_args()
    with NinaClient(args.url) as c:
        meta = c.metadata()
        print(json.dumps(meta, indent=1, default=str))
        cfg = meta.get("config") or {}
        if meta.get("encoder"):
            sd = int(meta["encoder"].get("state_dim", 0))
            a = c.infer(obs=np.zeros(sd, np.float32), seed=0)
        else:
            a = c.infer(h=np.zeros(int(cfg["vlm_dim"]), np.float32), seed=0)
        print("infer ->", a.shape, "timing_ms", c.last_reply.get("timing_ms"))
