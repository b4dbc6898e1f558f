#!/usr/bin/env python3
"""MetaWorld MT10 / MT50 benchmark client for `nina serve`, openpi's client, or the Python package.

For each task and each held-out seed 1000+k (k < --episodes), builds the goal-observable env with that
seed (tools/metaworld/mw_common.py; training demos use seeds 0..19), resets it, resets the connection's
noise stream with the same seed (so a run is reproducible), then loops: send the 39-d observation and the
task id (`infer` with `obs` and `task`), execute the returned chunk of T actions open loop (T =
act_window_size from `metadata`; --exec-steps k executes only the first k), until info["success"] or
the step limit (--max-steps, default the env's max path length, 500). With --num-samples N and
--select max-log-prob, the server draws N chunks per request and the most likely one under the model is
executed (best-of-N by exact likelihood, which only a flow gives cheaply). Records success, episode length
(steps taken) and the round-trip latency of every request, writes a JSON report and prints a table.

The model must have an observation encoder (state_dim 39) trained with the task ids of the suite's list.
If the model's metadata carries `action_stats`, actions are mapped from [-1, 1] with them; actions are
clipped to [-1, 1] before they reach the env.

    python tools/metaworld/eval_client.py --url ws://127.0.0.1:8000/ws --episodes 50 --out mt10_eval.json

--in-process MODEL runs the same evaluation with the model loaded in this process through the Python package
(python/, `pip install ./python`; docs/python.md) instead of a server: the same requests (a `reset` with the
episode's seed, then `infer` with the policy's own noise stream), so the same seeds give the same chunks as
`nina serve` with the same model and backend (--backend, default cpu), and the same report; its latencies are
the in-process call, and `server_latency` is the same call timed around the policy alone.

    python tools/metaworld/eval_client.py --in-process models/mt10-mlp.safetensors --episodes 50

--openpi URL runs the same episodes through openpi's own client (`openpi-client` from PyPI:
`WebsocketClientPolicy`) against `nina serve`'s openpi dialect (the path `/`, docs/protocol.md): each
observation is a dict `{"observation/state", "task", "num_samples", "temperature"}` in msgpack-numpy, and
an episode's first one carries `reset_seed` (the native client's `reset`), so the same seeds give the
same chunks, and the same report, as through nina's own client.

    python tools/metaworld/eval_client.py --openpi ws://127.0.0.1:8000/ --episodes 50

--suite mt50 runs MetaWorld's MT50 (50 tasks; task ids are positions in mw_common.MT50_TASKS); the default
`auto` takes the suite whose task count the model's encoder has (10 or 50).

--ray fans the episodes out over Ray (https://docs.ray.io): --workers N actors (default: the CPUs Ray
sees), each with its own client of the chosen mode (each loads the policy in-process, or each opens its own
connection to --url / --openpi), one episode per call. Every episode restarts its noise stream with its own
seed, so which worker runs it, and in what order, changes nothing: the report's outcome (every episode's
seed, success, length and requests, so every rate) is the same as a run without Ray, whatever N
(`outcome()` below is what compares equal; latencies and wall time are measurements and differ).
`ray.init()` starts a local Ray by default; --address HOST:PORT (or `auto`) joins a running cluster, whose
nodes need this repository at the same path and the same Python packages (metaworld, and nina for
--in-process).

    python tools/metaworld/eval_client.py --in-process models/mt50-mlp-k28-100ep.safetensors --ray --workers 2
"""
import argparse
import functools
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.append(os.path.dirname(HERE))  # tools/ (for nina_client); appended so it never shadows packages
import mw_common  # noqa: E402
from outcome import outcome  # noqa: E402,F401  (what two runs must agree on; ray_smoke_test uses it from here)
from report import dumps as report_json  # noqa: E402


class InProcessClient:
    """What evaluate() asks of a NinaClient (metadata, reset, infer, last_reply, url, close), answered by a
    nina.Policy in this process. The policy's noise stream plays the connection's: `reset(seed)` restarts
    it and `infer` without a seed draws from it, as `nina serve` does per connection."""

    def __init__(self, model, backend="cpu"):
        import nina  # the Python package (python/); only this mode needs it
        self.policy = nina.load(model, backend=backend)
        self.model = model
        self.url = f"in-process:{model}"
        self.last_reply = None

    def metadata(self):
        # The server's layout of the same description (PolicyInfo::describe, which p.info is too): config,
        # encoder, action_stats and model_card at the top, the rest under `model` with the file's name.
        p = self.policy
        top = ("config", "encoder", "action_stats", "model_card", "path", "adapter")
        model = {k: v for k, v in p.info.items() if k not in top}
        model["name"] = os.path.basename(self.model)
        return {"config": p.config, "backend": p.backend, "adapter": p.adapter, "model": model,
                "encoder": p.encoder, "action_stats": p.action_stats, "model_card": p.card}

    def reset(self, seed):
        self.policy.reset(int(seed))
        return True

    def infer(self, h=None, obs=None, task=None, num_samples=1, temperature=1.0, seed=None, return_log_prob=False):
        """As NinaClient.infer: actions [B, n, T, D] (a 1-D observation is a batch of one), and log p [B, n]."""
        x = np.asarray(h if h is not None else obs, dtype=np.float32)
        kw = {"h": x} if h is not None else {"obs": x, "task": 0 if task is None else task}
        t0 = time.perf_counter()
        actions, lp = self.policy.sample(n=int(num_samples), seed=seed, temperature=float(temperature), **kw)
        ms = (time.perf_counter() - t0) * 1e3
        if x.ndim == 1:
            actions, lp = actions[None], (None if lp is None else lp[None])
        self.last_reply = {"type": "infer", "shape": list(actions.shape), "timing_ms": {"server": ms}}
        return (actions, lp) if return_log_prob else actions

    def close(self):
        self.policy = None


class OpenpiClient:
    """What evaluate() asks of a NinaClient, spoken through openpi's `WebsocketClientPolicy` to the
    openpi dialect of `nina serve` (`/`). `reset(seed)` is sent as `reset_seed` with the next
    observation; `infer` always asks `num_samples`, so the reply is `[n, T, D]` and log p `[n]`."""

    def __init__(self, url, api_key=None):
        from urllib.parse import urlparse
        from openpi_client import websocket_client_policy  # only this mode needs it
        u = urlparse(url)
        self.url = url
        self.policy = websocket_client_policy.WebsocketClientPolicy(host=u.hostname, port=u.port, api_key=api_key)
        self.meta = self.policy.get_server_metadata()
        self.state_key = self.meta["openpi"]["observation_keys"]["state"][0]
        self.task_key = self.meta["openpi"]["observation_keys"]["task"]
        self.pending_reset = None
        self.last_reply = None

    def metadata(self):
        return self.meta

    def reset(self, seed):
        self.pending_reset = int(seed)
        return True

    def infer(self, h=None, obs=None, task=None, num_samples=1, temperature=1.0, seed=None, return_log_prob=False):
        """As NinaClient.infer: actions [B, n, T, D] (here B = 1), and log p [B, n]."""
        if h is not None:
            raise ValueError("the openpi mode sends robot states (`obs`), not `h`")
        o = {self.state_key: np.asarray(obs, np.float32), self.task_key: 0 if task is None else int(task),
             "num_samples": int(num_samples), "temperature": float(temperature)}
        if seed is not None:
            o["seed"] = int(seed)
        if self.pending_reset is not None:
            o["reset_seed"], self.pending_reset = self.pending_reset, None
        r = self.policy.infer(o)
        actions = np.asarray(r["actions"], np.float32)[None]
        lp = np.asarray(r["log_prob"], np.float32)[None] if "log_prob" in r else None
        self.last_reply = {"type": "infer", "shape": list(actions.shape),
                           "timing_ms": {"server": float(r["server_timing"]["server_ms"])}}
        return (actions, lp) if return_log_prob else actions

    def close(self):
        self.policy = None


def pct(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q)) if len(xs) else None


def lat_stats(xs):
    return {"n": len(xs), "median_ms": pct(xs, 50), "p90_ms": pct(xs, 90), "p99_ms": pct(xs, 99), "mean_ms": float(np.mean(xs)) if xs else None,
            "max_ms": float(np.max(xs)) if xs else None}


def run_episode(client, task, task_id, seed, T, exec_steps, max_steps, temperature, num_samples, select, action_map):
    env = mw_common.make_env(task, seed)
    limit = env.max_path_length if max_steps is None else min(max_steps, env.max_path_length)
    obs, _ = env.reset()
    client.reset(seed)
    steps, success, latencies, server_ms = 0, False, [], []
    want_lp = select == "max-log-prob"
    while steps < limit and not success:
        t0 = time.perf_counter()
        reply = client.infer(obs=np.asarray(obs, dtype=np.float32), task=task_id, num_samples=num_samples,
                             temperature=temperature, return_log_prob=want_lp)
        chunk, lp = reply if want_lp else (reply, None)
        latencies.append((time.perf_counter() - t0) * 1e3)
        tm = (client.last_reply or {}).get("timing_ms") or {}
        if "server" in tm:
            server_ms.append(float(tm["server"]))
        if chunk.shape[2] != T:
            raise RuntimeError(f"server returned a chunk of {chunk.shape[2]} steps, metadata says {T}")
        # first observation; the first sample, or the most likely of the n under the model
        if want_lp and not np.all(np.isfinite(lp[0])):
            raise RuntimeError(f"server returned a non-finite log_prob: {lp[0].tolist()}")
        pick = int(np.argmax(lp[0])) if want_lp else 0
        actions = chunk[0, pick]  # [T, D]
        for a in actions[:exec_steps]:
            a = np.clip(action_map(a), -1.0, 1.0)
            obs, _r, terminated, truncated, info = env.step(a)
            steps += 1
            if info["success"]:
                success = True
                break
            if terminated or truncated or steps >= limit:
                break
    env.close()
    return {"seed": seed, "success": bool(success), "length": steps, "requests": len(latencies),
            "latency_ms": latencies, "server_ms": server_ms}


def check_model(meta, suite=None):
    """The served model's chunk length T and its action map ([-1, 1] -> env units); raises SystemExit
    when the model cannot drive MetaWorld (no encoder, or an encoder for another observation size)."""
    cfg = meta.get("config") or {}
    T = int(cfg["act_window_size"])
    D = int(cfg["action_dim"])
    if D != 4:
        print(f"warning: model action_dim {D}, MetaWorld needs 4", file=sys.stderr)
    enc = meta.get("encoder")
    if not enc:
        raise SystemExit("the served model has no observation encoder; MetaWorld evaluation sends raw 39-d obs")
    if int(enc.get("state_dim", 39)) != 39:
        raise SystemExit(f"the model's encoder expects state_dim {enc.get('state_dim')}, MetaWorld obs are 39-d")
    if suite is not None and int(enc.get("num_tasks", 0)) != len(mw_common.SUITES[suite]):
        raise SystemExit(f"the model knows {enc.get('num_tasks')} tasks and {suite.upper()} has "
                         f"{len(mw_common.SUITES[suite])}: give the suite it was trained on (--suite)")
    stats = meta.get("action_stats")
    if stats:
        # The runtime's one formula (f32), in every mode: the server's metadata carries the stats.
        import nina

        nina.to_task_units(stats, np.zeros((1, D), np.float32))  # bad stats fail here, naming the field

        def action_map(a):
            return np.asarray(nina.to_task_units(stats, np.asarray(a, np.float32)), np.float64)
    else:
        def action_map(a):
            return np.asarray(a, np.float64)
    return T, action_map


def evaluate(client, task_ids, episodes, seed_base=mw_common.EVAL_SEED_BASE, exec_steps=None, max_steps=None,
             temperature=1.0, num_samples=1, select="first", suite="mt10", ray_workers=None):
    """Runs `episodes` episodes (seeds seed_base + k) of each task in `task_ids` (ids in `suite`) and returns
    the JSON report (per-task success, lengths, latencies, the conditions). `client` is a client, or with
    `ray_workers` a picklable function that makes one (each Ray worker calls it once)."""
    tasks = mw_common.suite_tasks(suite)
    t_start = time.time()
    plan = [(tid, seed_base + k) for tid in task_ids for k in range(episodes)]
    if ray_workers is None:
        meta = client.metadata()
        T, action_map = check_model(meta, suite)
        exec_steps = T if exec_steps is None else max(1, min(exec_steps, T))
        runner = {"kind": "single process"}

        def episodes_of(tid):
            return [run_episode(client, tasks[tid], tid, seed, T, exec_steps, max_steps, temperature,
                                num_samples, select, action_map) for t, seed in plan if t == tid]
    else:
        meta, done, runner = run_on_ray(client, ray_workers, tasks, plan, exec_steps, max_steps, temperature,
                                        num_samples, select)
        T, _ = check_model(meta, suite)
        exec_steps = T if exec_steps is None else max(1, min(exec_steps, T))

        def episodes_of(tid):
            return [done[(t, seed)] for t, seed in plan if t == tid]
    cfg = meta.get("config") or {}
    per_task = {}
    all_lat = []
    for tid in task_ids:
        task = tasks[tid]
        eps = episodes_of(tid)
        lat = [x for e in eps for x in e["latency_ms"]]
        srv = [x for e in eps for x in e["server_ms"]]
        all_lat += lat
        per_task[task] = {
            "task_id": tid,
            "episodes": len(eps),
            "successes": sum(e["success"] for e in eps),
            "success_rate": sum(e["success"] for e in eps) / max(1, len(eps)),
            "mean_length": float(np.mean([e["length"] for e in eps])),
            "mean_length_success": (float(np.mean([e["length"] for e in eps if e["success"]]))
                                    if any(e["success"] for e in eps) else None),
            "latency": lat_stats(lat),
            "server_latency": lat_stats(srv),
            "per_episode": [{k: e[k] for k in ("seed", "success", "length", "requests")} for e in eps],
        }
        r = per_task[task]
        print(f"{task:28s} {r['successes']:3d}/{r['episodes']:<3d} len {r['mean_length']:6.1f} "
              f"rtt p50 {r['latency']['median_ms'] or 0:7.2f} ms p90 {r['latency']['p90_ms'] or 0:7.2f} ms",
              flush=True)
    rates = [r["success_rate"] for r in per_task.values()]
    return {
        "benchmark": f"metaworld-{suite}",
        "url": meta.get("url") or getattr(client, "url", None),
        "model": meta.get("model"),
        "backend": meta.get("backend"),
        "adapter": meta.get("adapter"),
        "config": cfg,
        "act_window_size": T,
        "exec_steps": exec_steps,
        "episodes_per_task": episodes,
        "seeds": f"{seed_base}..{seed_base + episodes - 1}",
        "max_steps": max_steps,
        "temperature": temperature,
        "num_samples": num_samples,
        "select": select,
        "mean_success_rate": float(np.mean(rates)) if rates else None,
        "latency": lat_stats(all_lat),
        "tasks": per_task,
        "runner": runner,
        "versions": mw_common.versions(),
        "wall_seconds": round(time.time() - t_start, 1),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


class _EpisodeWorker:
    """A Ray actor's state: one client, made once by `make_client`, and the model's action map."""

    def __init__(self, make_client):
        mw_common.quiet_warnings()
        self.client = make_client()
        self.meta = self.client.metadata()
        self.T, self.action_map = check_model(self.meta)

    def metadata(self):
        import socket

        import ray
        return dict(self.meta, url=getattr(self.client, "url", None), host=socket.gethostname(), pid=os.getpid(),
                    node=ray.get_runtime_context().get_node_id())

    def episode(self, task, tid, seed, exec_steps, max_steps, temperature, num_samples, select):
        steps = self.T if exec_steps is None else max(1, min(exec_steps, self.T))
        return (tid, seed), run_episode(self.client, task, tid, seed, self.T, steps, max_steps, temperature,
                                        num_samples, select, self.action_map)


def run_on_ray(make_client, workers, tasks, plan, exec_steps, max_steps, temperature, num_samples, select):
    """Runs every (task id, seed) of `plan` on `workers` Ray actors (None: one per CPU Ray sees), one
    episode per call, and returns the first worker's metadata, {(task id, seed): episode} and the runner's
    description. Ray must be initialised (main() does it)."""
    import ray
    from ray.util import ActorPool
    n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    Worker = ray.remote(num_cpus=1)(_EpisodeWorker)
    actors = [Worker.remote(make_client) for _ in range(n)]
    metas = ray.get([a.metadata.remote() for a in actors])
    first = metas[0]
    for m in metas[1:]:  # every worker must serve the same policy, or the report would mix two
        if (m.get("config"), m.get("backend"), m.get("action_stats")) != (first.get("config"), first.get("backend"), first.get("action_stats")):
            raise SystemExit(f"Ray workers disagree on the policy: {m.get('url')} on {m['node']} gives "
                             f"{m.get('config')} on {m.get('backend')}, {first.get('url')} gives {first.get('config')} on {first.get('backend')}")
    pool = ActorPool(actors)
    done, left = {}, {}
    for tid, _ in plan:
        left[tid] = left.get(tid, 0) + 1
    t0 = time.time()
    for key, ep in pool.map_unordered(
            lambda a, unit: a.episode.remote(tasks[unit[0]], unit[0], unit[1], exec_steps, max_steps, temperature,
                                             num_samples, select), plan):
        done[key] = ep
        left[key[0]] -= 1
        if left[key[0]] == 0:  # progress: a task is complete (the table comes at the end, in plan order)
            print(f"  {tasks[key[0]]} done ({len(done)}/{len(plan)} episodes, {time.time() - t0:.0f} s)", flush=True)
    runner = {"kind": "ray", "ray": ray.__version__, "workers": n,
              "nodes": sorted({m["node"] for m in metas}), "hosts": sorted({m["host"] for m in metas}),
              "address": ray.get_runtime_context().gcs_address}
    for a in actors:
        ray.kill(a)
    return first, done, runner


def print_table(report):
    print(f"{'task':28s} {'success':>9s} {'len':>6s} {'rtt p50':>9s} {'rtt p90':>9s}")
    for task, r in report["tasks"].items():
        print(f"{task:28s} {r['success_rate']*100:8.1f}% {r['mean_length']:6.1f} "
              f"{r['latency']['median_ms'] or 0:7.2f}ms {r['latency']['p90_ms'] or 0:7.2f}ms")
    L = report["latency"]
    print(f"{'mean':28s} {report['mean_success_rate']*100:8.1f}% {'':6s} "
          f"{L['median_ms'] or 0:7.2f}ms {L['p90_ms'] or 0:7.2f}ms")


def ray_env():
    """The runtime environment of this job's Ray workers: this repository's tools on their import path."""
    paths = [HERE, os.path.dirname(HERE)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return {"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}}


def suite_of(meta):
    """The suite whose task count the model's encoder has."""
    n_tasks = int((meta.get("encoder") or {}).get("num_tasks", 10))
    for name, tasks in mw_common.SUITES.items():
        if len(tasks) == n_tasks:
            return name
    raise SystemExit(f"the model's encoder has {n_tasks} tasks; no MetaWorld suite has that many "
                     f"({', '.join(f'{k}: {len(v)}' for k, v in mw_common.SUITES.items())}); give --suite")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="ws://127.0.0.1:8000/ws")
    ap.add_argument("--in-process", metavar="MODEL", default=None,
                    help="load MODEL in this process through the nina Python package instead of connecting to --url")
    ap.add_argument("--openpi", metavar="URL", default=None,
                    help="run the episodes through openpi's client (openpi-client) against nina serve's openpi "
                         "dialect at URL (ws://HOST:PORT/) instead of nina's own client")
    ap.add_argument("--api-key", default=os.environ.get("NINA_TOKEN"),
                    help="--openpi: the server's token, sent as `Authorization: Api-Key KEY` (default $NINA_TOKEN)")
    ap.add_argument("--backend", default="cpu", help="execution path for --in-process (auto, cpu, wgpu)")
    ap.add_argument("--episodes", type=int, default=50, help="episodes per task (seeds seed_base + k)")
    ap.add_argument("--suite", choices=["auto"] + sorted(mw_common.SUITES), default="auto",
                    help="MetaWorld suite (auto: the one whose task count the model's encoder has)")
    ap.add_argument("--tasks", default=None, help="comma-separated task names (default: the whole suite)")
    ap.add_argument("--out", default="mt10_eval.json")
    ap.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: env max, 500)")
    ap.add_argument("--exec-steps", type=int, default=None, help="execute only the first k actions of a chunk")
    ap.add_argument("--seed-base", type=int, default=mw_common.EVAL_SEED_BASE)
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--num-samples", type=int, default=1, help="samples per request (see --select)")
    ap.add_argument("--select", choices=["first", "max-log-prob"], default="first",
                    help="which of the --num-samples chunks to execute: the first, or the one with the highest "
                         "log p(chunk | obs) (NinA models return exact log-likelihoods)")
    ap.add_argument("--ray", action="store_true", help="fan the episodes out over Ray workers (see above)")
    ap.add_argument("--workers", type=int, default=None, help="--ray: number of workers (default: Ray's CPU count)")
    ap.add_argument("--address", default=None,
                    help="--ray: a running Ray cluster's address (HOST:PORT or auto); default: start a local one")
    args = ap.parse_args()
    if args.workers is not None and not 1 <= args.workers <= 4096:
        ap.error(f"--workers {args.workers}: give 1 to 4096")
    if (args.workers is not None or args.address) and not args.ray:
        ap.error("--workers and --address need --ray")

    mw_common.quiet_warnings()
    if args.in_process:
        make_client = functools.partial(InProcessClient, args.in_process, args.backend)
    elif args.openpi:
        make_client = functools.partial(OpenpiClient, args.openpi, args.api_key)
    else:
        from nina_client import NinaClient
        make_client = functools.partial(NinaClient, args.url)
    client = None if args.ray else make_client()
    suite = args.suite
    if suite == "auto":  # on Ray the driver runs no episode: one client here only to read the task count
        probe = client or make_client()
        suite = suite_of(probe.metadata())
        if probe is not client:
            probe.close()
    names = mw_common.suite_tasks(suite) if args.tasks is None else [t for t in args.tasks.split(",") if t]
    task_ids = mw_common.task_ids(names, suite)
    if args.ray:
        import ray
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # Ray's usage report: off unless the user asks
        local = {"include_dashboard": False} if args.address is None else {}  # a local Ray: no dashboard
        ray.init(address=args.address, runtime_env=ray_env(), log_to_driver=False, **local)
    report = evaluate(make_client if args.ray else client, task_ids, args.episodes, args.seed_base,
                      args.exec_steps, args.max_steps, args.temperature, args.num_samples, args.select,
                      suite=suite, ray_workers=(args.workers or 0) if args.ray else None)
    if client is not None:
        client.close()
    with open(args.out, "w") as f:
        f.write(report_json(report))
    print()
    print_table(report)
    print(f"wrote {args.out} ({report['wall_seconds']:.1f}s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
