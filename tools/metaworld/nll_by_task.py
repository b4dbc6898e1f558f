#!/usr/bin/env python3
"""Held-out likelihood against success, per task: where does a NinA policy fail?

For every held-out demonstration episode of the dataset (episode_split 1), scores each step's chunk of
the next T actions (padded with the last, noised with sigma and clamped exactly as training does, one
fixed noise stream) under the NinA model through the Python package, and averages -log p / (T D) per
task (held-out NLL per dimension). Then, against an evaluation report of that model and one of another
policy on the same episodes, prints the Spearman rank correlation of the per-task NLL with the model's
success and with its success gap to the other policy, the tasks where it loses and wins most, and the
gap on the worse-fit and better-fit halves of the tasks.

    python tools/metaworld/nll_by_task.py --model models/mt50-mlp-k28-100ep.safetensors \\
        --report docs/results/mt50-mlp-k28-100ep-T0.5-eval.json.gz --other docs/results/mt50-mse-100ep-eval.json.gz

Needs numpy, scipy, safetensors and the nina package (the .venv that .ci/run makes, plus scipy).
"""
import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import mw_common  # noqa: E402
from report import read_report  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--data", default=os.path.join(HERE, "..", "..", "data", "metaworld_mt50.safetensors"))
    ap.add_argument("--suite", default="mt50")
    ap.add_argument("--report", required=True, help="the model's evaluation report")
    ap.add_argument("--other", required=True, help="another policy's report on the same episodes")
    ap.add_argument("--sigma", type=float, default=0.03)
    a = ap.parse_args()
    import nina
    from safetensors.numpy import load_file
    from scipy.stats import spearmanr
    d = load_file(a.data)
    S, A, off, task, split = d["states"], d["actions"], d["episode_offsets"], d["episode_task"], d["episode_split"]
    p = nina.load(a.model, backend="cpu")
    T, D = 10, A.shape[1]
    rng = np.random.default_rng(0)
    per = {}
    for e in range(len(task)):
        if split[e] != 1:
            continue
        s0, s1 = int(off[e]), int(off[e + 1])
        idx = np.minimum(np.arange(s0, s1)[:, None] + np.arange(T)[None], s1 - 1)
        ch = np.clip(A[idx] + a.sigma * rng.standard_normal((s1 - s0, T, D)), -1, 1).astype(np.float32)
        lp = p.log_prob(actions=ch, obs=S[s0:s1], task=np.full(s1 - s0, task[e], dtype=np.int64))
        per.setdefault(int(task[e]), []).extend((-np.asarray(lp) / (T * D)).tolist())
    names = mw_common.suite_tasks(a.suite)
    mine, other = read_report(a.report)["tasks"], read_report(a.other)["tasks"]
    rate = lambda r, n: float(np.mean([x["success"] for x in r[n]["per_episode"]]))  # noqa: E731
    rows = sorted(((names[t], float(np.mean(v)), rate(mine, names[t]), rate(other, names[t]))
                   for t, v in per.items()), key=lambda r: r[2] - r[3])
    nll, succ, gap = [r[1] for r in rows], [r[2] for r in rows], [r[2] - r[3] for r in rows]
    print(f"{len(rows)} tasks, held-out NLL/dim {np.mean(nll):.3f} (mean over tasks)")
    s1, s2 = spearmanr(nll, succ), spearmanr(nll, gap)
    print(f"Spearman, NLL against success: {s1.statistic:+.2f} (p {s1.pvalue:.1e}); "
          f"against the gap to the other: {s2.statistic:+.2f} (p {s2.pvalue:.1e})")
    for r in rows[:6] + rows[-4:]:
        print(f"  {r[0]:28} NLL/dim {r[1]:+.2f}  this {100 * r[2]:3.0f}%  other {100 * r[3]:3.0f}%")
    med = float(np.median(nll))
    worse = [r[2] - r[3] for r in rows if r[1] > med]
    better = [r[2] - r[3] for r in rows if r[1] <= med]
    print(f"gap on the worse-fit half of the tasks {100 * np.mean(worse):+.1f} points, "
          f"on the better-fit half {100 * np.mean(better):+.1f}")


if __name__ == "__main__":
    main()
