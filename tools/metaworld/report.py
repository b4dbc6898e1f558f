#!/usr/bin/env python3
"""Turns eval_client.py reports into the MT10 results table (Markdown, in the shape of the paper's
Table 1: success per task and mean, per-chunk server latency, parameters) and a plot (SVG).

    python3 tools/metaworld/report.py --eval NinA-MLP=runs/mt10-mlp-eval.json \
        --eval FLOWER=runs/mt10-flower-eval.json [--latency NinA-MLP=runs/mt10-mlp-latency.json ...] \
        --md docs/metaworld-table.md --svg docs/metaworld.svg

--latency takes a report of a separate run on a quiet machine (eval_client.py with few episodes) whose
server latency replaces the one recorded during the full evaluation (which may have shared the CPU with
other work). Parameters come from the report's model metadata (head, without the observation encoder).
--ci adds the Wilson score 95% interval of the mean (all episodes pooled) to the mean column.
Needs matplotlib for --svg (the table needs only the standard library).

The helpers below (task names, pooled successes, Wilson interval, server latency summary) are shared
with tools/results.py, which generates the result tables in docs/ from docs/results/.
"""
import argparse
import gzip
import json
import math

SHORT = {
    "reach-v3": "reach", "push-v3": "push", "pick-place-v3": "pick-place", "door-open-v3": "door-open",
    "drawer-open-v3": "drawer-open", "drawer-close-v3": "drawer-close",
    "button-press-topdown-v3": "button-top", "peg-insert-side-v3": "peg-insert",
    "window-open-v3": "window-open", "window-close-v3": "window-close",
}


def read_report(path):
    """A report as a dict: plain JSON, or gzip-compressed JSON when the name ends in .gz (docs/results keeps
    the 2500-episode MT50 reports that way: 190 kB each as text, 17 as gzip; `zcat` shows them)."""
    with (gzip.open(path, "rt") if str(path).endswith(".gz") else open(path)) as f:
        return json.load(f)


Z95 = 1.959963984540054  # the standard normal's 97.5% quantile


def dumps(report):
    """A report as JSON, indented, with each list of flat records (the per-episode lists) one record a
    line: the same values as `json.dumps(report, indent=1)` at about two thirds of the size, which keeps
    docs/results small enough for the checkout to travel to the GPU machine (tools/gpu-pack.sh)."""
    inline = {}

    def flat(v):
        return isinstance(v, list) and len(v) > 4 and all(
            isinstance(e, dict) and all(not isinstance(x, (dict, list)) for x in e.values()) for e in v)

    def walk(x):
        if isinstance(x, dict):
            out = {}
            for k, v in x.items():
                if flat(v):
                    key = f"\0records{len(inline)}\0"
                    inline[json.dumps(key)] = "[\n" + ",\n".join(json.dumps(e, separators=(", ", ": ")) for e in v) + "\n]"
                    out[k] = key
                else:
                    out[k] = walk(v)
            return out
        return [walk(e) for e in x] if isinstance(x, list) else x

    s = json.dumps(walk(report), indent=1)
    for k, v in inline.items():
        s = s.replace(k, v, 1)
    return s


def pooled(r):
    """(successes, episodes) over all tasks of an eval_client report."""
    k = sum(t["successes"] for t in r["tasks"].values())
    n = sum(t["episodes"] for t in r["tasks"].values())
    return k, n


def wilson(k, n, z=Z95):
    """Wilson score interval (lo, hi) of a binomial proportion k / n, as fractions."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z / den * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def server_ms(r):
    """(p50, p90) server ms per chunk of a report: the median over tasks of each task's median (and p90)."""
    srv = [t["server_latency"] for t in r["tasks"].values()]
    p50 = sorted(s["median_ms"] for s in srv if s["median_ms"] is not None)
    p90 = sorted(s["p90_ms"] for s in srv if s["p90_ms"] is not None)
    return (p50[len(p50) // 2] if p50 else float("nan"), p90[len(p90) // 2] if p90 else float("nan"))


def pairs(items):
    out = []
    for it in items or []:
        name, path = it.rsplit("=", 1)
        out.append((name, read_report(path)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--eval", action="append", required=True, help="NAME=eval_client report")
    ap.add_argument("--latency", action="append", help="NAME=report of a quiet latency run")
    ap.add_argument("--ci", action="store_true", help="add the Wilson 95%% interval to the mean")
    ap.add_argument("--md")
    ap.add_argument("--svg")
    args = ap.parse_args()
    evals = pairs(args.eval)
    lat = dict(pairs(args.latency))
    tasks = list(evals[0][1]["tasks"].keys())

    head = "| policy | " + " | ".join(SHORT.get(t, t) for t in tasks) + " | **mean** | server ms/chunk (p50 / p90) | params |"
    sep = "|" + "---|" * (len(tasks) + 4)
    rows = [head, sep]
    for name, r in evals:
        cells = [f"{100 * r['tasks'][t]['success_rate']:.0f}" for t in tasks]
        p50, p90 = server_ms(lat.get(name, r))
        params = (r.get("model") or {}).get("params")
        mean = f"**{100 * r['mean_success_rate']:.1f}**"
        if args.ci:
            lo, hi = wilson(*pooled(r))
            mean += f" [{100 * lo:.1f}, {100 * hi:.1f}]"
        rows.append(f"| {name} | " + " | ".join(cells) + f" | {mean} | "
                    f"{p50:.3f} / {p90:.3f} | {params if params is not None else '?'} |")
    eps = evals[0][1]["episodes_per_task"]
    rows.append("")
    rows.append(f"Success in percent over {eps} held-out episodes per task (seeds {evals[0][1]['seeds']}), "
                f"chunks of {evals[0][1]['act_window_size']} executed open loop; sampling temperatures: "
                + ", ".join(f"{n} {r['temperature']}" for n, r in evals) + ".")
    text = "\n".join(rows) + "\n"
    print(text)
    if args.md:
        open(args.md, "w").write(text)

    if args.svg:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [3.2, 1]})
        w = 0.8 / len(evals)
        x = np.arange(len(tasks) + 1)
        for i, (name, r) in enumerate(evals):
            ys = [100 * r["tasks"][t]["success_rate"] for t in tasks] + [100 * r["mean_success_rate"]]
            a1.bar(x + (i - (len(evals) - 1) / 2) * w, ys, w, label=name)
        a1.set_xticks(x, [SHORT.get(t, t) for t in tasks] + ["mean"], rotation=35, ha="right")
        a1.set_ylabel("success (%)")
        a1.set_ylim(0, 105)
        a1.set_title(f"MetaWorld MT10, {eps} held-out episodes per task")
        a1.legend(fontsize=8)
        meds = []
        for name, r in evals:
            src = lat.get(name, r)
            m = sorted(t["server_latency"]["median_ms"] for t in src["tasks"].values()
                       if t["server_latency"]["median_ms"] is not None)
            meds.append(m[len(m) // 2] if m else float("nan"))
        a2.bar(range(len(evals)), meds, color=[f"C{i}" for i in range(len(evals))])
        a2.set_yscale("log")
        a2.set_xticks(range(len(evals)), [n for n, _ in evals], rotation=35, ha="right")
        a2.set_ylabel("server ms per chunk (median, log)")
        a2.set_title("latency at the server")
        fig.tight_layout()
        fig.savefig(args.svg)
        print(f"wrote {args.svg}")


if __name__ == "__main__":
    main()
