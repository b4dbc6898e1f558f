#!/usr/bin/env python3
"""nina against the runtimes users pick instead, on the same model, batch and thread count.

    python3 tools/peers_bench.py --nina target/release/nina --json peers.json
    target/release/nina bench --merge peers.json --svg peers.svg        # one table, one plot

For each model (the paper-size presets by default; `--model FILE` for a model file) it exports the ONNX
graph of the sampling call (tools/onnx_export.py, unclamped as `nina bench` times it), checks every peer's
output against `nina sample --no-clamp --json` on the same observation and noise, then times, interleaved
round by round, for each batch and thread count: `nina bench --paths cpu` (NINA_CPU_THREADS=t), ONNX Runtime
(CPU execution provider, intra-op threads = t), tract (its Python package; one thread) and PyTorch eager
(only when torch is installed: a direct port of the reference's sampling call, PLU inverses recomputed by
triangular solves every call as the reference does). Each record is the better round's median, timed like
`nina bench` (3 warm-up calls, then runs until --seconds and at least 10, or 3 for slow calls). The records
are in `nina bench --json`'s schema: path `cpu` (nina), `onnxruntime-cpu`, `tract`, `torch-eager`; the
adapter names the thread count and the runtime's version. Each record also carries `load_avg_1m` (the
1-minute load average before and after its group) and its `round`; `--max-load` waits for a quieter
machine before each group.
"""

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import onnx_export as ox  # noqa: E402


def percentile(sorted_ms, p):
    return sorted_ms[int(round((len(sorted_ms) - 1) * p))]


def time_runs(f, seconds, first_ms):
    """nina bench's protocol (native/src/bench/mod.rs time_runs)."""
    slow = first_ms > seconds * 250.0
    for _ in range(1 if slow else 3):
        f()
    min_runs = 3 if slow else 10
    t, start = [], time.perf_counter()
    while True:
        t0 = time.perf_counter()
        f()
        t.append((time.perf_counter() - t0) * 1e3)
        if (time.perf_counter() - start >= seconds and len(t) >= min_runs) or len(t) >= 1000:
            return t


def thread_label(n):
    return f"{n} thread" + ("" if n == 1 else "s")


class Ort:
    path = "onnxruntime-cpu"

    def __init__(self, graph, threads):
        import onnxruntime as ort
        self.version = "onnxruntime " + ort.__version__
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.s = ort.InferenceSession(graph, so, providers=["CPUExecutionProvider"])

    def call(self, feeds):
        return self.s.run(["actions"], feeds)[0]


class Tract:
    path = "tract"

    def __init__(self, graph, threads, feeds):
        import tract
        self.version = "tract " + tract.version()
        m = tract.onnx().load(graph)
        self.names = [m.input_name(i) for i in range(m.input_count())]
        for i, nm in enumerate(self.names):
            a = feeds[nm]
            m.set_input_fact(i, ",".join(map(str, a.shape)) + "," + ("i64" if a.dtype == np.int64 else "f32"))
        self.r = m.into_model().into_runnable()

    def call(self, feeds):
        return self.r.run([feeds[n] for n in self.names])[0].to_numpy()


class TorchEager:
    """The reference's sampling call in eager PyTorch, from the same file: cond_proj, then per step
    (last first) PLU^-1 with W^-1 rebuilt by two triangular solves (the reference recomputes it every
    call), the coupling's inverse, the inverse permutation; nothing cached but the weights."""
    path = "torch-eager"

    def __init__(self, model_file, threads):
        import torch
        self.torch = torch
        torch.set_num_threads(threads)
        self.version = "torch " + torch.__version__
        t, self.cfg, self.enc, _ = ox.load_model(model_file)
        self.t = {k: torch.from_numpy(np.array(v)) for k, v in t.items()}

    def call(self, feeds):
        torch, t, cfg = self.torch, self.t, self.cfg
        F = torch.nn.functional
        with torch.inference_mode():
            h = torch.from_numpy(feeds["h"])
            z = torch.from_numpy(feeds["z"])
            B, N, T, D = z.shape
            c = F.linear(h, t["cond_proj.weight"], t["cond_proj.bias"])
            c = c[:, None].expand(B, N, c.shape[-1]).reshape(B * N, -1)
            x = z.reshape(B * N, T * D)
            m = 3 if cfg["use_plu"] else 2
            for k in reversed(range(cfg["n_layers"])):
                pp, cp, plp = f"nf.layers.{m * k}", f"nf.layers.{m * k + 1}", f"nf.layers.{m * k + 2}"
                if cfg["use_plu"]:
                    n = T * D
                    eye = torch.eye(n)
                    lo = torch.tril(t[plp + ".L"], -1) + eye
                    up = torch.triu(t[plp + ".U"], 1) + torch.diag(t[plp + ".s"])
                    u_inv = torch.linalg.solve_triangular(up, eye, upper=True)
                    l_inv = torch.linalg.solve_triangular(lo, eye, upper=False, unitriangular=True)
                    x = x @ (u_inv @ l_inv @ t[plp + ".P_inv"])
                if cfg["backbone"] == "mlp":
                    half = T * D // 2
                    x1, x2 = x[:, :half], x[:, half:]
                    u = torch.cat([x1, c], -1)

                    def net(p):
                        y = F.linear(u, t[p + ".net.0.weight"], t[p + ".net.0.bias"])
                        y = F.gelu(F.layer_norm(y, y.shape[-1:], t[p + ".net.1.weight"], t[p + ".net.1.bias"]))
                        y = F.linear(y, t[p + ".net.3.weight"], t[p + ".net.3.bias"])
                        y = F.gelu(F.layer_norm(y, y.shape[-1:], t[p + ".net.4.weight"], t[p + ".net.4.bias"]))
                        return F.linear(y, t[p + ".net.6.weight"], t[p + ".net.6.bias"])

                    s, sh = torch.tanh(net(cp + ".scale_net")), net(cp + ".shift_net")
                    x = torch.cat([x1, (x2 - sh) * torch.exp(-s)], -1)
                    x = x[:, t[pp + ".inv_perm"]]
                else:
                    x = self.trans(x.reshape(B * N, T, D), c, cp + ".net")
                    x = x[:, t[pp + ".inv_perm"]].reshape(B * N, T * D)
            return x.reshape(B, N, T, D).numpy()

    def trans(self, x, c, net):
        torch, t, cfg = self.torch, self.t, self.cfg
        F = torch.nn.functional
        h, H, T2 = cfg["affine_dim"], cfg["n_heads"], cfg["act_window_size"] // 2
        x1, x2 = x[:, :T2], x[:, T2:]
        e = F.linear(x1, t[net + ".input_proj.weight"], t[net + ".input_proj.bias"])
        for j in range(cfg["block_depth"]):
            sb = f"{net}.subblocks.{j}"
            a = F.layer_norm(e, (h,), t[sb + ".norm1.weight"], t[sb + ".norm1.bias"])
            e = e + F.multi_head_attention_forward(
                a.transpose(0, 1), a.transpose(0, 1), a.transpose(0, 1), h, H,
                t[sb + ".self_attn.in_proj_weight"], t[sb + ".self_attn.in_proj_bias"], None, None, False, 0.0,
                t[sb + ".self_attn.out_proj.weight"], t[sb + ".self_attn.out_proj.bias"],
                training=False, need_weights=False)[0].transpose(0, 1)
            kv = F.linear(c, t[sb + ".cond_proj.weight"], t[sb + ".cond_proj.bias"])[:, None]
            a = F.layer_norm(e, (h,), t[sb + ".norm2.weight"], t[sb + ".norm2.bias"])
            e = e + F.multi_head_attention_forward(
                a.transpose(0, 1), kv.transpose(0, 1), kv.transpose(0, 1), h, H,
                t[sb + ".cross_attn.in_proj_weight"], t[sb + ".cross_attn.in_proj_bias"], None, None, False,
                0.0, t[sb + ".cross_attn.out_proj.weight"], t[sb + ".cross_attn.out_proj.bias"],
                training=False, need_weights=False)[0].transpose(0, 1)
        e = F.layer_norm(e, (h,), t[net + ".norm3.weight"], t[net + ".norm3.bias"])

        def head(p):
            y = F.gelu(F.linear(e, t[p + ".0.weight"], t[p + ".0.bias"]))
            return F.linear(y, t[p + ".3.weight"], t[p + ".3.bias"])

        s, sh = torch.tanh(head(net + ".ff_mult")), head(net + ".ff_shift")
        return torch.cat([x1, (x2 - sh) * torch.exp(-s)], 1)


def record(model, path, adapter, batch, host, times, first_ms, setup_ms, diff, status, reference, threads):
    s = sorted(times)
    med = percentile(s, 0.5)
    return {"model": model, "path": path, "adapter": adapter, "api": "cpu", "machine": host,
            "batch": batch, "setup_ms": setup_ms, "first_call_ms": first_ms, "median_ms": med,
            "p10_ms": percentile(s, 0.1), "p90_ms": percentile(s, 0.9), "per_sample_us": med * 1e3 / batch,
            "runs": len(s), "dispatches": 0, "submissions": 0, "max_abs_diff": diff, "status": status,
            "samples_ms": times, "reference": reference, "threads": threads,
            "gflop": 0.0}  # `nina bench --merge` reads the flop count off the nina record of the same model and batch


def nina_bench(nina, model_file, batch, threads, seconds, tmp):
    out = os.path.join(tmp, "nina.json")
    env = dict(os.environ, NINA_CPU_THREADS=str(threads))
    subprocess.run([nina, "bench", "--model", model_file, "--paths", "cpu", "--batch", str(batch),
                    "--seconds", str(seconds), "--json", out], check=True, env=env, capture_output=True)
    with open(out) as f:
        file = json.load(f)
    (rec,) = file["results"]
    return rec, file


def wait_for_quiet(max_load, max_wait):
    """Waits (up to max_wait s) until the 1-minute load average is below max_load; the seconds waited."""
    t0 = time.perf_counter()
    while max_load > 0 and os.getloadavg()[0] >= max_load and time.perf_counter() - t0 < max_wait:
        time.sleep(2)
    return time.perf_counter() - t0 if max_load > 0 and time.perf_counter() - t0 > 1 else 0.0


def machine():
    cpu = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    host = socket.gethostname()
    try:
        with open("/etc/hostname") as f:
            host = f.read().strip() or host
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count() or 1, "os": f"{sys.platform} {platform.machine()}",
            "hostname": host}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nina", default=os.path.join(os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target")),
                                                   "release", "nina"))
    ap.add_argument("--models", default="nina-mlp,nina-transformer", help="presets (seed 0, as nina bench)")
    ap.add_argument("--model", help="a model file instead of the presets (h input: no observation encoder)")
    ap.add_argument("--batch", default="1,64")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--peers", default="onnxruntime,tract,torch", help="any of onnxruntime, tract, torch")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds; each record keeps its best")
    ap.add_argument("--seconds", type=float, default=1.0, help="time budget per record and round")
    ap.add_argument("--max-load", type=float, default=0.0,
                    help="before each group of records, wait until the 1-minute load average is below this (0: never)")
    ap.add_argument("--max-wait", type=float, default=120.0, help="the longest such wait, seconds")
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    batches = [int(b) for b in a.batch.split(",")]
    threads = [int(t) for t in a.threads.split(",")]
    peers = a.peers.split(",")
    if "torch" in peers:
        try:
            import torch  # noqa: F401
        except ImportError:
            print("torch is not installed: no torch-eager rows (pip install -r tools/requirements-torch.txt)",
                  file=sys.stderr)
            peers.remove("torch")
    if "tract" in peers:
        try:
            import tract  # noqa: F401
        except ImportError:
            print("tract is not installed: no tract rows", file=sys.stderr)
            peers.remove("tract")
    host = machine()["hostname"]
    tmp = tempfile.mkdtemp(prefix="nina-peers-")
    subjects = []
    names = [os.path.splitext(os.path.basename(a.model))[0]] if a.model else a.models.split(",")
    for name in names:
        f = a.model or os.path.join(tmp, f"{name}.safetensors")
        if not a.model:
            subprocess.run([a.nina, "convert", "--model", name, "--output", f], check=True, capture_output=True)
        graph = os.path.join(tmp, f"{name}.onnx")
        t0 = time.perf_counter()
        _, cfg, enc = ox.export(f, graph, clamp=False)
        if enc is not None:
            raise SystemExit(f"{f} has an observation encoder: peers_bench takes h-input models (the bench's)")
        print(f"exported {name} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        subjects.append((name, f, graph, cfg))

    versions = {}
    best = {}  # (model, path, threads, batch) -> record with the lowest median
    peaks = {}  # threads -> the highest FMA peak nina bench measured
    checked = {}  # (model, batch) -> (feeds, expected, scale)
    nina_file = None
    for rnd in range(a.rounds):
        for name, f, graph, cfg in subjects:
            T, D, V = cfg["act_window_size"], cfg["action_dim"], cfg["vlm_dim"]
            for batch in batches:
                if (name, batch) not in checked:
                    hv = np.random.default_rng(batch).standard_normal(V).astype(np.float32)
                    js = os.path.join(tmp, "sample.json")
                    subprocess.run([a.nina, "sample", "--model", f, "--obs", ",".join(f"{v:.9g}" for v in hv),
                                    "--n", str(batch), "--seed", "5", "--no-clamp", "--backend", "cpu",
                                    "--json", js], check=True, capture_output=True)
                    with open(js) as fh:
                        j = json.load(fh)
                    feeds = {"h": np.asarray(j["obs"], np.float32)[None],
                             "z": np.asarray(j["z"], np.float32).reshape(1, batch, T, D)}
                    exp = np.asarray(j["expected"], np.float32).reshape(1, batch, T, D)
                    checked[(name, batch)] = (feeds, exp, max(1.0, float(np.abs(exp).max())))
                feeds, exp, scale = checked[(name, batch)]
                for th in threads:
                    waited = wait_for_quiet(a.max_load, a.max_wait)
                    load0 = os.getloadavg()[0]
                    rec, nina_file = nina_bench(a.nina, f, batch, th, a.seconds, tmp)
                    for pk in nina_file.get("fma_peak", []):  # the best of nina bench's FMA peak probes
                        if pk["threads"] not in peaks or pk["gflops"] > peaks[pk["threads"]]["gflops"]:
                            peaks[pk["threads"]] = pk
                    rec["adapter"] = f"{thread_label(th)} (nina {nina_file['versions']['nina']})"
                    rec["model"] = name
                    runs = [("cpu", rec)]
                    for p in peers:
                        if p == "tract" and th != threads[0]:
                            continue  # one thread: tract's Python package runs a call on one thread
                        t0 = time.perf_counter()
                        r = {"onnxruntime": lambda: Ort(graph, th),
                             "tract": lambda: Tract(graph, th, feeds),
                             "torch": lambda: TorchEager(f, th)}[p]()
                        setup = (time.perf_counter() - t0) * 1e3
                        versions[r.path] = r.version
                        t1 = time.perf_counter()
                        out = r.call(feeds)
                        first = (time.perf_counter() - t1) * 1e3
                        diff = float(np.abs(out.reshape(exp.shape) - exp).max())
                        status = "ok" if diff <= 1e-3 * scale else "mismatch"
                        times = time_runs(lambda: r.call(feeds), a.seconds, first)
                        adapter = f"{thread_label(1 if p == 'tract' else th)} ({r.version})"
                        runs.append((r.path, record(name, r.path, adapter, batch, host, times, first, setup, diff,
                                                    status, "nina cpu (nina sample --no-clamp, same noise)",
                                                    1 if p == "tract" else th)))
                        del r
                    load1 = os.getloadavg()[0]
                    for path, rr in runs:
                        rr["load_avg_1m"] = [round(load0, 2), round(load1, 2)]
                        rr["round"] = rnd + 1
                        key = (name, path, rr["adapter"], batch)
                        if key not in best or rr["median_ms"] < best[key]["median_ms"]:
                            best[key] = rr
                        print(f"round {rnd + 1} {name:<17} {path:<16} {rr['adapter']:<34} batch {batch:>3}: "
                              f"median {rr['median_ms']:.4f} ms, max diff {rr['max_abs_diff']:.1e} {rr['status']}, "
                              f"load {load0:.2f}-{load1:.2f}" + (f" (waited {waited:.0f} s)" if waited else ""),
                              file=sys.stderr)
    load = os.getloadavg()
    rev = subprocess.run(["git", "describe", "--always", "--dirty"], capture_output=True, text=True, cwd=ROOT)
    out = {
        "machine": machine(),
        "adapters": [],
        "versions": dict(nina_file["versions"], **versions, onnx=__import__("onnx").__version__,
                         numpy=np.__version__, python=platform.python_version()),
        "date": f"unix {int(time.time())}",
        "revision": rev.stdout.strip(),
        "runner": f"tools/peers_bench.py ({a.rounds} interleaved rounds, best median each; "
                  f"load average at the end {load[0]:.2f} {load[1]:.2f} {load[2]:.2f})",
        "fma_peak": [peaks[t] for t in sorted(peaks)],
        "results": list(best.values()),
    }
    with open(a.json, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {a.json} ({len(best)} records); `nina bench --merge {a.json}` shows the table", file=sys.stderr)


if __name__ == "__main__":
    main()
