#!/usr/bin/env python3
"""Training throughput, nina-train against a PyTorch eager loop on the same work, side by side in one run.

For each head (NinA-MLP, NinA-Transformer, FLOWER, MSE) and each thread count, this times:
- `nina-train throughput --data FILE` on each CPU backend asked for (`--backends`: burn-flex, the
  default, and burn-ndarray): the shipped heads' shapes for that dataset (chunk 10, vlm_dim 64, task embedding 16,
  encoder hidden 128, the `small` size preset), AdamW with its two groups, the EMA, batches drawn
  from the dataset each step;
- the same policy written in PyTorch from the reference's definitions (spec sections 1-3: Permutation,
  AffineCoupling with the MLP or the Transformer conditioner, InvertiblePLU recomputing W every step,
  the observation encoder in front), with the same loss (-log p of clamp(x + sigma eps, -1, 1)), AdamW
  with the same groups and betas (`foreach=True`: PyTorch's faster multi-tensor path), and the same
  EMA (torch._foreach_lerp_). NinA heads only: FLOWER and the MSE head get nina rows alone.
Each measurement runs in its own process (threads set before any work: for nina `--threads N`, its
data-parallel shards (and RAYON_NUM_THREADS=N, though flex is built without rayon); torch.set_num_threads(N) for
PyTorch, its intra-op threads) and reports samples/s, ms per step, the CPU time it used per wall
second (the cores it really kept busy), and its loss before and after.

Checks (the run fails if one does not hold): both sides train the same number of parameters (the
same shapes), every loss is finite, and every run's loss fell over its steps.

    python3 tools/train_bench.py --nina-train target/release/nina-train \\
        --data data/metaworld_mt10.safetensors --steps 300 --threads 1,2 --json out.json

Without torch installed the PyTorch rows are skipped, saying so. Time nothing else meanwhile: the
conditions (CPU, load average before and after) are printed and recorded.
"""
import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

HEADS = ["nina-mlp", "nina-transformer", "flower", "mse"]


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def run_child(cmd, env):
    """Runs a measurement in its own process; returns (its JSON record, cpu seconds it used)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return p.stdout, cpu, wall


def nina_row(exe, backend, head, data, batch, steps, threads, dropout):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "r.json")
        env = dict(os.environ, RAYON_NUM_THREADS=str(threads))
        cmd = [exe, "throughput", "--kind", head, "--size", "small", "--data", data,
               "--batch", str(batch), "--steps", str(steps), "--device", backend,
               "--dropout", str(dropout), "--threads", str(threads), "--json", out]
        _, cpu, wall = run_child(cmd, env)
        rec = json.load(open(out))
    rec.update(side="nina-train", backend_flag=backend, threads=threads,
               cores_busy=cpu / wall)
    return rec


def before_row(exe, head, data, batch, steps, threads, dropout):
    """An older nina-train that has no `throughput --data`: `train` on the same data for a few steps
    and for `steps` more, the difference of the two wall times over the difference of the steps (so
    start-up, data loading and export cancel out)."""
    walls = []
    for n in (10, 10 + steps):
        with tempfile.TemporaryDirectory() as d:
            cmd = [exe, "train", "--data", data, "--kind", head, "--steps", str(n), "--batch", str(batch),
                   "--checkpoint-every", "0", "--out", d, "--quiet", "--seed", "42"]
            if head == "nina-transformer":
                cmd += ["--dropout", str(dropout)]
            _, cpu, wall = run_child(cmd, dict(os.environ, RAYON_NUM_THREADS=str(threads)))
            st = json.load(open(os.path.join(d, "checkpoint", "state.json")))
            walls.append((wall, cpu, st["losses"]))
    (w0, c0, _), (w1, c1, losses) = walls
    sps = steps * batch / (w1 - w0)
    return {"kind": head, "batch": batch, "steps": steps, "params": None, "samples_per_s": sps,
            "ms_per_step": batch / sps * 1e3, "loss_first": losses[0][1], "loss_last": losses[-1][1],
            "backend": f"{exe} (train, wall-time difference)", "side": "nina-train before",
            "backend_flag": "before", "threads": threads, "cores_busy": (c1 - c0) / (w1 - w0)}


def torch_row(head, data, batch, steps, threads, dropout, sigma):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "r.json")
        cmd = [sys.executable, os.path.abspath(__file__), "--torch-worker", "--head", head,
               "--data", data, "--batch", str(batch), "--steps", str(steps),
               "--threads", str(threads), "--dropout", str(dropout), "--sigma", str(sigma),
               "--json", out]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        _, cpu, wall = run_child(cmd, env)
        rec = json.load(open(out))
    rec.update(side="pytorch-eager", threads=threads, cores_busy=cpu / wall)
    return rec


# ---------------------------------------------------------------------------------------------------
# The PyTorch side: the reference's modules (nina-reference.md sections 1-3), the shipped heads' shapes.

def torch_worker(a):
    import numpy as np
    import torch
    from safetensors.numpy import load_file
    from torch import nn
    import torch.nn.functional as F

    torch.set_num_threads(int(a.threads))
    torch.manual_seed(0)
    raw = load_file(a.data)
    states, actions = raw["states"], raw["actions"]
    offsets, task_of, split = raw["episode_offsets"], raw["episode_task"], raw["episode_split"]
    T, D = 10, actions.shape[1]
    Fdim = T * D
    # Training samples: every step of every training episode, its chunk padded with the last action.
    rows, chunks, tasks = [], [], []
    for e in range(len(task_of)):
        if split[e] != 0:
            continue
        s0, s1 = int(offsets[e]), int(offsets[e + 1])
        for t in range(s0, s1):
            idx = np.minimum(np.arange(t, t + T), s1 - 1)
            rows.append(t)
            chunks.append(actions[idx].reshape(-1))
            tasks.append(task_of[e])
    S = torch.from_numpy(states[rows].astype(np.float32))
    C = torch.from_numpy(np.stack(chunks).astype(np.float32))
    K = torch.from_numpy(np.array(tasks, dtype=np.int64))
    n_tasks = int(task_of.max()) + 1
    mean, std = S.mean(0), S.std(0).clamp_min(1e-6)

    class Encoder(nn.Module):
        def __init__(self):
            super().__init__()
            self.task_embedding = nn.Parameter(torch.randn(n_tasks, 16) * 0.02)
            self.l0 = nn.Linear(S.shape[1] + 16, 128)
            self.l1 = nn.Linear(128, 64)
            self.register_buffer("mean", mean)
            self.register_buffer("std", std)

        def forward(self, s, k):
            x = torch.cat([(s - self.mean) / self.std, self.task_embedding[k]], 1)
            return self.l1(F.gelu(self.l0(x)))

    class Permutation(nn.Module):
        def __init__(self, dim):
            super().__init__()
            perm = torch.randperm(dim)
            self.register_buffer("perm", perm)

        def forward(self, x):
            return x[:, self.perm]

    class PLU(nn.Module):
        def __init__(self, f):
            super().__init__()
            w0 = torch.empty(f, f)
            nn.init.orthogonal_(w0)
            p, lo, up = torch.linalg.lu(w0)
            s = torch.diagonal(up).clone()
            self.s = nn.Parameter(s)
            self.U = nn.Parameter(up - torch.diag(s))
            self.L = nn.Parameter(lo)
            self.P = nn.Parameter(p, requires_grad=False)
            self.P_inv = nn.Parameter(p.t().contiguous(), requires_grad=False)
            self.register_buffer("eye", torch.eye(f))

        def forward(self, x):
            lo = torch.tril(self.L, -1) + self.eye
            up = torch.triu(self.U, 1) + torch.diag(self.s)
            w = self.P @ lo @ up
            return x @ w, torch.log(torch.abs(self.s)).sum()

    def mlp(i, h, o):
        return nn.Sequential(nn.Linear(i, h), nn.LayerNorm(h), nn.GELU(), nn.Linear(h, h),
                             nn.LayerNorm(h), nn.GELU(), nn.Linear(h, o))

    class MlpCoupling(nn.Module):
        def __init__(self, f, cond, h):
            super().__init__()
            self.half = f // 2
            self.scale_net = mlp(self.half + cond, h, f - self.half)
            self.shift_net = mlp(self.half + cond, h, f - self.half)

        def forward(self, x, c):
            x1, x2 = x[:, :self.half], x[:, self.half:]
            u = torch.cat([x1, c], -1)
            s, t = torch.tanh(self.scale_net(u)), self.shift_net(u)
            return torch.cat([x1, x2 * torch.exp(s) + t], -1), s.sum(-1)

    class SubBlock(nn.Module):
        def __init__(self, h, heads, cond, p):
            super().__init__()
            self.norm1, self.norm2 = nn.LayerNorm(h), nn.LayerNorm(h)
            self.self_attn = nn.MultiheadAttention(h, heads, dropout=p, batch_first=True)
            self.cross_attn = nn.MultiheadAttention(h, heads, dropout=p, batch_first=True)
            self.cond_proj = nn.Linear(cond, h)
            self.drop = nn.Dropout(p)

        def forward(self, x, c):
            a = self.norm1(x)
            x = x + self.drop(self.self_attn(a, a, a, need_weights=False)[0])
            k = self.cond_proj(c).unsqueeze(1)
            a = self.norm2(x)
            return x + self.drop(self.cross_attn(a, k, k, need_weights=False)[0])

    class TransCoupling(nn.Module):
        def __init__(self, d, t, cond, h, heads, depth, p):
            super().__init__()
            self.d, self.half = d, t // 2
            self.input_proj = nn.Linear(d, h)
            self.blocks = nn.ModuleList([SubBlock(h, heads, cond, p) for _ in range(depth)])
            self.norm3 = nn.LayerNorm(h)
            self.ff_mult = nn.Sequential(nn.Linear(h, 2 * h), nn.GELU(), nn.Dropout(p), nn.Linear(2 * h, d))
            self.ff_shift = nn.Sequential(nn.Linear(h, 2 * h), nn.GELU(), nn.Dropout(p), nn.Linear(2 * h, d))
            self.cond_proj = nn.Linear(cond, h)  # built, never used (as the reference's)

        def forward(self, x, c):
            b = x.shape[0]
            tok = x.reshape(b, -1, self.d)
            x1, x2 = tok[:, :self.half], tok[:, self.half:]
            y = self.input_proj(x1)
            for blk in self.blocks:
                y = blk(y, c)
            f = self.norm3(y)
            s, t = torch.tanh(self.ff_mult(f)), self.ff_shift(f)
            return torch.cat([x1, x2 * torch.exp(s) + t], 1).reshape(b, -1), s.sum((1, 2))

    class TokenPermutation(nn.Module):
        def __init__(self, t, d):
            super().__init__()
            self.t, self.d = t, d
            self.register_buffer("perm", torch.randperm(t))

        def forward(self, x):
            b = x.shape[0]
            return x.reshape(b, self.t, self.d)[:, self.perm].reshape(b, -1)

    class Nina(nn.Module):
        def __init__(self, trans):
            super().__init__()
            self.encoder = Encoder()
            self.cond_proj = nn.Linear(64, 64)
            layers = []
            k = 6 if trans else 12
            for _ in range(k):
                if trans:
                    layers += [TokenPermutation(T, D), TransCoupling(D, T, 64, 64, 4, 2, a.dropout)]
                else:
                    layers += [Permutation(Fdim), MlpCoupling(Fdim, 64, 64)]
                layers.append(PLU(Fdim))
            self.layers = nn.ModuleList(layers)

        def loss(self, s, k, x):
            c = self.cond_proj(self.encoder(s, k))
            ld = torch.zeros(x.shape[0])
            for layer in self.layers:
                if isinstance(layer, (Permutation, TokenPermutation)):
                    x = layer(x)
                elif isinstance(layer, PLU):
                    x, l = layer(x)
                    ld = ld + l
                else:
                    x, l = layer(x, c)
                    ld = ld + l
            lp = -0.5 * (x.pow(2).sum(1) + Fdim * math.log(2 * math.pi)) + ld
            return -lp.mean()

    if a.head not in ("nina-mlp", "nina-transformer"):
        raise SystemExit(f"no PyTorch loop for {a.head}")
    model = Nina(a.head == "nina-transformer")
    # The reference's groups: no decay where the lower-cased name has bias, layernorm, ln or norm.
    decay, nodecay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        low = name.lower()
        (nodecay if any(w in low for w in ("bias", "layernorm", "ln", "norm")) else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 0.05},
                             {"params": nodecay, "weight_decay": 0.0}],
                            lr=1e-3, betas=(0.9, 0.95), eps=1e-8, foreach=True)
    params = [p for p in model.parameters() if p.requires_grad]
    ema = [p.detach().clone() for p in params]
    g = torch.Generator().manual_seed(1)
    n = S.shape[0]

    def step(k):
        idx = torch.randint(0, n, (a.batch,), generator=g)
        x = (C[idx] + a.sigma * torch.randn(a.batch, Fdim, generator=g)).clamp(-1, 1)
        loss = model.loss(S[idx], K[idx], x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        d = min(max(1 - (1 + max(0, k - 1)) ** (-2 / 3), 0), 0.9999)
        with torch.no_grad():
            torch._foreach_lerp_(ema, params, 1 - d)
        return loss.item()

    model.train()
    first = step(1)
    t0 = time.perf_counter()
    last = first
    for k in range(2, a.steps + 1):
        last = step(k)
    wall = time.perf_counter() - t0
    sps = (a.steps - 1) * a.batch / wall
    rec = {"kind": a.head, "batch": a.batch, "steps": a.steps,
           "params": sum(p.numel() for p in params), "samples_per_s": sps,
           "ms_per_step": a.batch / sps * 1e3, "loss_first": first, "loss_last": last,
           "backend": f"torch {torch.__version__} eager (CPU, foreach AdamW)"}
    json.dump(rec, open(a.json, "w"), indent=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nina-train", default="target/release/nina-train")
    ap.add_argument("--data", default="data/metaworld_mt10.safetensors")
    ap.add_argument("--heads", default="nina-mlp,nina-transformer,flower")
    ap.add_argument("--backends", default="cpu,ndarray", help="nina-train --device values (cpu = burn-flex, ndarray = burn-ndarray)")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--batch", type=int, default=80)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--dropout", type=float, default=0.0, help="NinA-Transformer conditioner dropout (the MT recipe: 0)")
    ap.add_argument("--sigma", type=float, default=0.03)
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--before", help="an older nina-train binary (no `throughput --data`): rows timed through `train`")
    ap.add_argument("--repeat", type=int, default=1,
                    help="rounds: every row measured this many times, round after round (so a machine "
                         "whose speed drifts slows both sides alike); the table gives medians, and each "
                         "ratio is the median of the rounds' own ratios (nina and PyTorch back to back)")
    ap.add_argument("--json")
    # The PyTorch measurement's own process.
    ap.add_argument("--torch-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--head", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.torch_worker:
        return torch_worker(a)
    if not (1 <= a.batch <= 65536 and 2 <= a.steps <= 1_000_000 and 1 <= a.repeat <= 100):
        ap.error("--batch must be in [1, 65536], --steps in [2, 1000000] and --repeat in [1, 100]")
    heads = [h for h in a.heads.split(",") if h]
    for h in heads:
        if h not in HEADS:
            ap.error(f"unknown head {h!r} (one of {', '.join(HEADS)})")
    threads = [int(t) for t in a.threads.split(",")]
    have_torch = not a.no_torch
    if have_torch:
        try:
            import torch  # noqa: F401
        except ImportError:
            print("torch is not installed: no PyTorch rows (pip install -r tools/requirements-torch.txt)")
            have_torch = False
    cond = {"cpu": cpu_model(), "cores": os.cpu_count(), "load_before": os.getloadavg(),
            "data": a.data, "batch": a.batch, "steps": a.steps, "dropout": a.dropout,
            "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    print(f"conditions: {cond['cpu']}, {cond['cores']} cores, load {cond['load_before'][0]:.2f} before; "
          f"batch {a.batch}, {a.steps} steps each (the first untimed), data {a.data}")
    rows = []
    for rnd in range(a.repeat):
        if a.repeat > 1:
            print(f"round {rnd + 1} of {a.repeat}", flush=True)
        rows += one_round(a, heads, threads, have_torch, rnd)
    cond["load_after"] = os.getloadavg()
    problems = check(rows, heads)
    print_table(a, rows, heads, threads)
    print(f"load average after: {cond['load_after'][0]:.2f}")
    if a.json:
        json.dump({"conditions": cond, "rows": rows}, open(a.json, "w"), indent=1)
    if problems:
        print("FAILED checks:\n  " + "\n  ".join(problems))
        sys.exit(1)


def one_round(a, heads, threads, have_torch, rnd):
    """Every row once, each in its own process: for each head and thread count, nina-train on each
    backend, the older binary, then the PyTorch loop."""
    rows = []
    for h in heads:
        for t in threads:
            for b in [x for x in a.backends.split(",") if x]:
                r = nina_row(a.nina_train, b, h, a.data, a.batch, a.steps, t, a.dropout)
                r["round"] = rnd
                rows.append(r)
                print(f"  {h:17} {t} thr  nina-train {b:5} {r['samples_per_s']:8.1f} samples/s "
                      f"{r['ms_per_step']:7.2f} ms/step  cores busy {r['cores_busy']:.2f}  "
                      f"loss {r['loss_first']:.2f} -> {r['loss_last']:.2f}  ({r['params']} params)", flush=True)
            if a.before:
                r = before_row(a.before, h, a.data, a.batch, a.steps, t, a.dropout)
                r["round"] = rnd
                rows.append(r)
                print(f"  {h:17} {t} thr  nina-train before {r['samples_per_s']:7.1f} samples/s "
                      f"{r['ms_per_step']:7.2f} ms/step  cores busy {r['cores_busy']:.2f}", flush=True)
            if have_torch and h.startswith("nina"):
                r = torch_row(h, a.data, a.batch, a.steps, t, a.dropout, a.sigma)
                r["round"] = rnd
                rows.append(r)
                print(f"  {h:17} {t} thr  pytorch eager    {r['samples_per_s']:8.1f} samples/s "
                      f"{r['ms_per_step']:7.2f} ms/step  cores busy {r['cores_busy']:.2f}  "
                      f"loss {r['loss_first']:.2f} -> {r['loss_last']:.2f}  ({r['params']} params)", flush=True)
    return rows


def check(rows, heads):
    problems = []
    for r in rows:
        if r["side"] == "nina-train before":
            continue  # its losses are window means, not first and last steps
        if not (math.isfinite(r["loss_first"]) and math.isfinite(r["loss_last"])):
            problems.append(f"{r['side']} {r['kind']}: loss not finite")
        elif r["loss_last"] >= r["loss_first"]:
            problems.append(f"{r['side']} {r['kind']} ({r['threads']} threads): loss did not fall "
                            f"({r['loss_first']:.3f} -> {r['loss_last']:.3f})")
    for h in heads:
        counts = {r["params"] for r in rows if r["kind"] == h and r["params"] is not None}
        if len(counts) > 1:
            problems.append(f"{h}: the two sides train different parameter counts {sorted(counts)}")
    return problems


def median(v):
    v = sorted(v)
    n = len(v)
    return v[n // 2] if n % 2 else (v[n // 2 - 1] + v[n // 2]) / 2


def cell(v):
    """A median, with the range over rounds when there are several."""
    if not v:
        return "-"
    return f"{median(v):.0f}" if len(v) == 1 else f"{median(v):.0f} ({min(v):.0f}-{max(v):.0f})"


def print_table(a, rows, heads, threads):
    cols = [b for b in a.backends.split(",") if b] + (["before"] if a.before else [])
    print("\n| head | threads | " + " | ".join(
        [f"nina-train {b} samples/s" for b in cols]) + " | PyTorch eager samples/s | nina / PyTorch |")
    print("|---|---:|" + "---:|" * (len(cols) + 2))
    for h in heads:
        for t in threads:
            sel = [r for r in rows if r["kind"] == h and r["threads"] == t]
            mine = {b: [r["samples_per_s"] for r in sel if r["side"].startswith("nina-train")
                        and r["backend_flag"] == b] for b in cols}
            pt = {r["round"]: r["samples_per_s"] for r in sel if r["side"] == "pytorch-eager"}
            # Per round: the best current nina backend over PyTorch in the same round.
            ratios = []
            for rnd, p in pt.items():
                now = [r["samples_per_s"] for r in sel if r["side"].startswith("nina-train")
                       and r["backend_flag"] != "before" and r["round"] == rnd]
                if now:
                    ratios.append(max(now) / p)
            ratio = "-" if not ratios else (f"{median(ratios):.2f}x" if len(ratios) == 1 else
                                            f"{median(ratios):.2f}x ({min(ratios):.2f}-{max(ratios):.2f})")
            cells = " | ".join(cell(mine[b]) for b in cols)
            print(f"| {h} | {t} | {cells} | {cell(list(pt.values()))} | {ratio} |")


if __name__ == "__main__":
    main()
