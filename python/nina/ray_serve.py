"""A nina policy as a Ray Serve deployment: each replica loads the policy in-process through this package,
and concurrent requests are merged into one call with Serve's dynamic batching.

    from ray import serve
    from nina.ray_serve import NinaDeployment

    app = NinaDeployment.options(num_replicas=2).bind("models/mt10-mlp.safetensors", backend="cpu")
    serve.run(app, route_prefix="/nina")
    # POST /nina  {"obs": [39 floats], "task": 3, "n": 1, "seed": 7}  ->  {"actions": [[[...]]], "log_prob": [...], ...}
    # GET  /nina  -> the policy's description (backend, adapter, config, encoder, action_stats)

A request (a JSON object over HTTP, or the same dict through a DeploymentHandle's `infer`) is one
observation: `obs` (a robot state, for models with an observation encoder; `task` its task id) or `h` (an
embedding), `n` samples (default 1), `temperature` (default 1), `seed` (optional). The answer is what
`Policy.sample(obs=..., task=..., n=n, seed=seed, temperature=temperature)` returns for that observation
alone, as JSON lists: `actions` [n, T, D] and `log_prob` [n] (None for a policy without a density), with
`seed` (the one given, or the one the replica drew, so every answer can be reproduced), `backend`,
`adapter`, and `batch` (how many requests shared the call). Batching does not change an answer: each
request's base noise is drawn from its own seed (`Policy.noise`) and the merged call runs on that noise, so
the chunks are those of the request alone up to the CPU path's summation order (tested against
`nina sample` to 1e-6).

Isolation: every request is checked on its own (fields, types, lengths, finiteness, task range, n and
temperature bounds, body size) before it joins a batch, so a malformed request is answered with its own
error (HTTP 400) and never fails, or waits on, the others; batches are bounded in requests and samples (at
most `max_batch_size` requests of at most `max_samples` samples each), so no batch grows past a bound fixed
at deployment; a merged call the runtime still refuses is rerun request by request, so only the refused one
fails.

Ray Serve's own knobs apply as usual: `num_replicas`, `autoscaling_config`, `max_ongoing_requests`
(docs/ray.md). The `__init__` arguments `max_batch_size`, `batch_wait_timeout_s` and `max_samples` tune the
batching; `max_batch_size=1` turns it off.
"""
import asyncio
import math
import secrets

import numpy as np

try:
    from ray import serve
except ImportError as e:  # pragma: no cover - the message is the point
    raise ImportError("nina.ray_serve needs Ray Serve: pip install 'ray[serve]'") from e

from . import NinaError, load

# The largest request body read (an observation of a few hundred floats is a few KiB).
MAX_BODY_BYTES = 1 << 20
FIELDS = {"obs", "h", "task", "n", "seed", "temperature"}


class RequestError(ValueError):
    """A request refused before it joins a batch; the message names the field."""


def _as_int(body, key, default, lo, hi):
    v = body.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise RequestError(f"`{key}` must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise RequestError(f"`{key}` must be in {lo}..{hi}, got {v}")
    return v


class _Parsed:
    __slots__ = ("kind", "x", "task", "n", "seed", "temperature")

    def __init__(self, kind, x, task, n, seed, temperature):
        self.kind, self.x, self.task, self.n, self.seed, self.temperature = kind, x, task, n, seed, temperature


@serve.deployment(max_ongoing_requests=64)
class NinaDeployment:
    """One replica: a loaded policy and its batcher."""

    def __init__(self, model, backend="cpu", config=None, *, max_batch_size=16, batch_wait_timeout_s=0.002,
                 max_samples=64):
        self.policy = load(model, backend=backend, config=config)
        self.model = model
        self.info = {"backend": self.policy.backend, "adapter": self.policy.adapter, "kind": self.policy.kind,
                     "config": self.policy.config, "encoder": self.policy.encoder,
                     "action_stats": self.policy.action_stats}
        enc = self.policy.encoder
        self.state_dim = int(enc["state_dim"]) if enc else None
        self.num_tasks = int(enc["num_tasks"]) if enc else None
        self.vlm_dim = int(self.policy.config["vlm_dim"])
        self.max_samples = int(max_samples)
        if not 1 <= self.max_samples <= 4096 or not 1 <= int(max_batch_size) <= 1024:
            raise ValueError(f"max_samples {max_samples} must be in 1..4096 and max_batch_size {max_batch_size} in 1..1024")
        self._batched.set_max_batch_size(int(max_batch_size))
        self._batched.set_batch_wait_timeout_s(float(batch_wait_timeout_s))

    def parse(self, body):
        """Checks one request on its own; returns a _Parsed or raises RequestError naming the field."""
        if not isinstance(body, dict):
            raise RequestError(f"a request is a JSON object, got {type(body).__name__}")
        unknown = sorted(set(body) - FIELDS)
        if unknown:
            raise RequestError(f"unknown field(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(FIELDS))}")
        if ("obs" in body) == ("h" in body):
            raise RequestError("give exactly one of `obs` (a robot state) and `h` (an embedding)")
        kind = "obs" if "obs" in body else "h"
        want = self.state_dim if kind == "obs" else self.vlm_dim
        if kind == "obs" and want is None:
            raise RequestError("this model has no observation encoder: send `h`")
        v = body[kind]
        if not isinstance(v, list) or len(v) != want:
            got = f"{len(v)} values" if isinstance(v, list) else type(v).__name__
            raise RequestError(f"`{kind}` must be a list of {want} numbers, got {got}")
        if not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v):
            raise RequestError(f"`{kind}` must hold numbers only")
        try:
            with np.errstate(over="ignore"):
                x = np.asarray(v, np.float32)
        except OverflowError:  # an integer past any float
            raise RequestError(f"`{kind}` holds a number too large for float32") from None
        if not np.all(np.isfinite(x)):
            i = int(np.argmin(np.isfinite(x)))
            raise RequestError(f"`{kind}`[{i}] is {v[i]!r}: NaN and infinity are refused (values must be finite "
                               "in float32)")
        task = None
        if kind == "obs":
            if "task" not in body and self.num_tasks > 1:
                raise RequestError(f"`task` is missing: this model has {self.num_tasks} tasks (0..{self.num_tasks - 1})")
            task = _as_int(body, "task", 0, 0, self.num_tasks - 1)
        elif "task" in body:
            raise RequestError("`task` goes with `obs`, not with `h`")
        n = _as_int(body, "n", 1, 1, self.max_samples)
        seed = _as_int(body, "seed", None, 0, 2**64 - 1) if "seed" in body else secrets.randbits(63)
        t = body.get("temperature", 1.0)
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or not 0 <= t <= 100:
            raise RequestError(f"`temperature` must be a number in [0, 100], got {t!r}")
        return _Parsed(kind, x, task, n, seed, float(t))

    async def infer(self, body):
        """One request (a dict): its answer, or {"error": message} for a refused one."""
        try:
            req = self.parse(body)
        except RequestError as e:
            return {"error": str(e)}
        return await self._batched(req)

    async def __call__(self, http_request):
        from starlette.responses import JSONResponse
        if http_request.method == "GET":
            return JSONResponse(dict(self.info, model=self.model))
        size = http_request.headers.get("content-length")
        if size is None or not size.isdigit() or int(size) > MAX_BODY_BYTES:
            return JSONResponse({"error": f"a request body needs a Content-Length of at most {MAX_BODY_BYTES} bytes "
                                          f"(got {size!r})"}, status_code=413 if size and size.isdigit() else 411)
        try:
            body = await http_request.json()
        except ValueError as e:
            return JSONResponse({"error": f"the body is not JSON: {e}"}, status_code=400)
        out = await self.infer(body)
        return JSONResponse(out, status_code=400 if "error" in out else 200)

    def _run(self, group):
        """One merged call for requests of one kind and one n: each one's noise from its own seed."""
        p = self.policy
        z = np.stack([p.noise(r.seed, n=r.n, temperature=r.temperature) for r in group])
        x = np.stack([r.x for r in group])
        if group[0].kind == "obs":
            return p.sample_with_noise(z=z, obs=x, task=[r.task for r in group], return_log_prob=True)
        return p.sample_with_noise(x, z, return_log_prob=True)

    def _answer(self, r, actions, lp, batch):
        return {"actions": actions.tolist(), "log_prob": None if lp is None else lp.tolist(), "seed": r.seed,
                "backend": self.info["backend"], "adapter": self.info["adapter"], "batch": batch}

    def _compute(self, reqs):
        out = [None] * len(reqs)
        groups = {}
        for i, r in enumerate(reqs):
            groups.setdefault((r.kind, r.n), []).append(i)
        for idx in groups.values():
            group = [reqs[i] for i in idx]
            try:
                actions, lp = self._run(group)
                for j, i in enumerate(idx):
                    out[i] = self._answer(reqs[i], actions[j], None if lp is None else lp[j], len(idx))
            except NinaError:
                # Refused as a whole (a non-finite result, say): each alone, so only the refused one fails.
                for i in idx:
                    try:
                        actions, lp = self._run([reqs[i]])
                        out[i] = self._answer(reqs[i], actions[0], None if lp is None else lp[0], 1)
                    except NinaError as e:
                        out[i] = {"error": f"{type(e).__name__}: {e}"}
        return out

    @serve.batch(max_batch_size=16, batch_wait_timeout_s=0.002)
    async def _batched(self, reqs):
        # The policy releases the GIL; a thread keeps the replica's event loop free to queue the next batch.
        return await asyncio.to_thread(self._compute, reqs)
