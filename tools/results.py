#!/usr/bin/env python3
"""The result tables of docs/ generated from the raw reports in docs/results/ (and, for LASA, from the
shipped models' cards), so that a table cannot drift from the report it names.

One file of about 1000 lines on purpose: every table shares the report readers, the Wilson intervals,
the paired differences and the --check/--write machinery, and each study's tables are one function
(`TABLES` names them); splitting per study would scatter what --check compares.

    python3 tools/results.py --write            # regenerate every table in place
    python3 tools/results.py --check            # exit 1 with a diff if a doc's table is not what it would be
    python3 tools/results.py --check docs/metaworld.md
    python3 tools/results.py --print mt10       # one table on stdout
    python3 tools/results.py --list             # the tables and the docs that hold them

A table lives in a doc between marker comments: `<!-- results:begin NAME -->` ... `<!-- results:end -->`;
everything outside the markers is prose and is left alone. Standard library only (tests/run.sh runs
--check); the plots stay in tools/metaworld/report.py (--svg, matplotlib).

Means are pooled (all successes over all episodes, equal to the mean of the per-task rates when every
task has the same number of episodes; checked against each report's own mean), with the Wilson score
95% interval of that pooled proportion. Rows that have no report file carry their numbers here,
copied from the docs they came from, and say "(no report file)".
"""
import argparse
import datetime
import difflib
import json
import math
import re
import statistics
import struct
import sys
from decimal import ROUND_HALF_UP, Decimal
from fractions import Fraction
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "docs" / "results"
sys.path.insert(0, str(ROOT / "tools" / "metaworld"))
from report import SHORT, pooled, read_report, server_ms, wilson  # noqa: E402

TASKS = ["reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
         "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3"]
HARD = ["reach-v3", "push-v3", "pick-place-v3", "peg-insert-side-v3"]
NO_REPORT = "(no report file)"

_cache = {}


def load(name):
    if name not in _cache:
        path = RESULTS / name
        if not path.exists():
            raise SystemExit(f"tools/results.py: docs/results/{name} is missing (a table names it)")
        _cache[name] = read_report(path)
    return _cache[name]


def card(model):
    """The model card (nina.model_card metadata) of a safetensors file, read from its header."""
    key = "card:" + model
    if key not in _cache:
        with open(ROOT / model, "rb") as f:
            n = struct.unpack("<Q", f.read(8))[0]
            meta = json.loads(f.read(n)).get("__metadata__", {})
        _cache[key] = json.loads(meta["nina.model_card"])
    return _cache[key]


# ---- formatting ---------------------------------------------------------------------------------

def pct(k, n):
    """k / n in percent: exact when one or two decimals hold it (multiples of 0.2 for 500 episodes,
    of 0.25 for 400), else one decimal rounded half up."""
    v = Fraction(100 * k, n)
    for d in (1, 2):
        if (v * 10 ** d).denominator == 1:
            return f"{float(v):.{d}f}"
    return str((Decimal(v.numerator) / Decimal(v.denominator)).quantize(Decimal("0.1"), ROUND_HALF_UP))


def rate(r, t):
    """One task's success rate in percent (an integer for 5, 20, 50 or 100 episodes)."""
    x = r["tasks"][t]
    v = Fraction(100 * x["successes"], x["episodes"])
    return str(v.numerator) if v.denominator == 1 else pct(x["successes"], x["episodes"])


def ci(k, n):
    lo, hi = wilson(k, n)
    return f"[{100 * lo:.1f}, {100 * hi:.1f}]"


def temp(t):
    return "0" if t == 0 else f"{t:g}"


def link(name, prefix):
    return f"[{name}]({prefix}{name})"


def episodes_cell(r, tasks=None):
    tasks = tasks or list(r["tasks"])
    n = sum(r["tasks"][t]["episodes"] for t in tasks)
    return f"{n} ({r['seeds']})"


def counts(r, tasks=None):
    tasks = tasks or list(r["tasks"])
    k = sum(r["tasks"][t]["successes"] for t in tasks)
    n = sum(r["tasks"][t]["episodes"] for t in tasks)
    if tasks == list(r["tasks"]):
        assert (k, n) == pooled(r)
        assert abs(k / n - r["mean_success_rate"]) < 1e-9, "pooled mean differs from the report's mean"
    return k, n


def kind_of(r):
    """nina, flower or mse (the first MT10 report, mt10-mlp-eval.json, predates the field: a NinA model)."""
    return (r.get("model") or {}).get("kind", "nina")


def is_nina(r):
    return kind_of(r) == "nina"


def t_of(r):
    """The sampling temperature as the table shows it: '—' for the baselines, which do not use it."""
    return temp(r["temperature"]) if is_nina(r) else "—"


def table(head, rows):
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


MEAN_METHOD = ("Mean: all successes over all episodes of the row (the mean of the per-task rates, every "
               "task having the same number of episodes); [95% CI]: the Wilson score interval of that "
               "pooled proportion.")


# ---- MT10 success tables ------------------------------------------------------------------------

def success_table(rows, prefix="results/", params=False, tasks=TASKS):
    """rows: (label, report file[, temperature note]). One column per task, the pooled mean with its
    Wilson interval, episodes (seeds), [params,] report."""
    head = ["run", "T"] + [SHORT[t] for t in tasks] + ["**mean** [95% CI]", "episodes (seeds)"]
    head += ["params"] if params else []
    head += ["report"]
    out = []
    for spec in rows:
        label, f = spec[0], spec[1]
        r = load(f)
        t = t_of(r) + (f" {spec[2]}" if len(spec) > 2 else "")
        k, n = counts(r)
        cells = [label, t] + [rate(r, x) if x in r["tasks"] else "-" for x in tasks]
        cells += [f"**{pct(k, n)}** {ci(k, n)}", episodes_cell(r)]
        cells += [f"{r['model']['params']:,}"] if params else []
        cells += [link(f, prefix)]
        out.append(cells)
    return table(head, out)


def shipped_mt10():
    lat = {
        "mlp": "mt10-mlp-cpu-latency.json",
        "flower": "mt10-flower-burn-ndarray-latency.json",
        "mse": "mt10-mse-cpu-latency.json",
        "transformer": "mt10-transformer-cpu-latency.json",
    }
    rows = [
        ("`mt10-mlp`: NinA-MLP (small), 12000 steps", "mlp", "mt10-mlp-12k-eval.json", ""),
        ("`mt10-mlp`", "mlp", "mt10-mlp-12k-T0.5-eval.json", " (picked on training seeds)"),
        ("`mt10-flower`: FLOWER (diffusion, 4 Euler steps), 12000 steps", "flower", "mt10-flower-12k-eval.json", ""),
        ("`mt10-mse`: MSE regression head, 12000 steps", "mse", "mt10-mse-12k-eval.json", ""),
        ("`mt10-transformer`: NinA-Transformer (small), 30000 steps (26000 + 4000-step cooldown), "
         "`--dropout 0`", "transformer", "mt10-transformer-d0-30k-cool-T1.0-eval.json", ""),
        ("`mt10-transformer`", "transformer", "mt10-transformer-d0-30k-cool-T0.75-eval.json",
         " (the 20-seed sweep's pick; run after T=1 and T=0.5)"),
        ("`mt10-transformer`", "transformer", "mt10-transformer-d0-30k-cool-T0.5-eval.json",
         " (the 5-episode sweep's pick)"),
    ]
    head = ["policy (`models/NAME.safetensors`)", "T"] + [SHORT[t] for t in TASKS] + [
        "**mean** [95% CI]", "episodes (seeds)", "server ms/chunk (p50 / p90)", "params", "report"]
    out = []
    for label, kind, f, note in rows:
        r = load(f)
        k, n = counts(r)
        p50, p90 = server_ms(load(lat[kind]))
        mark = "†" if kind == "transformer" else ""
        out.append([label, t_of(r) + note] + [rate(r, t) for t in TASKS] + [
            f"**{pct(k, n)}** {ci(k, n)}", episodes_cell(r), f"{p50:.3f} / {p90:.3f}{mark}",
            f"{r['model']['params']:,}", link(f, "results/")])
    lines = table(head, out)
    day = load(lat["mlp"])["time"][:10]
    lines += ["", MEAN_METHOD + " T: sampling temperature (NinA only; the baselines do not take one).", "",
              f"Server ms/chunk: the server's own time per `infer` request, the median over tasks of each "
              f"task's p50 (and p90), from a separate short run on a quiet machine ({day}; 3 episodes of "
              f"reach, drawer-close and window-open): "
              + ", ".join(link(lat[k], "results/") for k in ("mlp", "flower", "mse", "transformer"))
              + ". NinA and the MSE head on the hand-written CPU path, FLOWER on burn-ndarray (it has no "
              "hand-written path). † the earlier same-size Transformer's (the architecture did not change; "
              "not re-measured with the shipped weights)."]
    return lines


def fresh_seeds():
    rows = [
        ("FLOWER", "mt10-flower-T1.0-confirm1050.json"),
        ("MSE head", "mt10-mse-T1.0-confirm1050.json"),
        ("NinA-MLP", "mt10-mlp-T1.0-confirm1050.json"),
        ("NinA-MLP", "mt10-mlp-T0.5-confirm1050.json"),
        ("NinA-MLP", "mt10-mlp-T0.75-confirm1050.json"),
        ("NinA-MLP, 12000 steps `--sigma 0.06` (not shipped)", "mt10-mlp-12k-s06-T0.75-confirm1050.json"),
        ("NinA-Transformer, shipped", "mt10-transformer-d0-30k-cool-T1.0-confirm1050.json"),
        ("NinA-Transformer, shipped", "mt10-transformer-d0-30k-cool-T0.75-confirm1050.json"),
        ("NinA-Transformer, 30000 steps `--no-noise-clamp` (not shipped)",
         "mt10-transformer-d0-30k-cool-noclamp-T0.75-confirm1050.json"),
        ("NinA-Transformer, 30000 steps `--sigma 0.015` over the cooldown (not shipped)",
         "mt10-transformer-d0-30k-cool-s015-T0.75-confirm1050.json"),
    ]
    head = ["policy", "T"] + [SHORT[t] for t in HARD] + [
        "**mean of the 4** [95% CI]", "10-task mean if the other 6 stay at 100", "episodes (seeds)", "report"]
    out = []
    for label, f in rows:
        r = load(f)
        assert sorted(r["tasks"]) == sorted(HARD), f
        k, n = counts(r)
        ten = sum(Fraction(100 * r["tasks"][t]["successes"], r["tasks"][t]["episodes"]) for t in HARD) + 600
        out.append([label, t_of(r)] + [rate(r, t) for t in HARD] + [
            f"**{pct(k, n)}** {ci(k, n)}", f"{float(ten / 10):.1f}", episodes_cell(r), link(f, "results/")])
    return table(head, out) + ["", MEAN_METHOD.replace("of the row", "of the four tasks")
                               + " Policies at their table temperature; models/ files unless named."]


def protocol_table(rows, prefix="results/"):
    """rows: (label, protocol file) or (label, {T: sweep file}, {T: held-out file}, pick)."""
    out = []
    for spec in rows:
        if len(spec) == 2:
            label, f = spec
            p = load(f)
            sweep = {float(t): v for t, v in p["sweep"]["mean_success"].items()}
            held = {}
            for t, v in p["heldout"]["by_temperature"].items():
                e = p["heldout"]["episodes_per_task"]
                k = sum(Fraction(x) * e / 100 for x in v["tasks"].values())
                assert k.denominator == 1
                n = e * len(v["tasks"])
                assert abs(float(Fraction(100 * int(k), n)) - v["mean"]) < 1e-9
                held[float(t)] = (int(k), n)
            pick, src = p["pick"], link(f, prefix)
        else:
            label, sw, ho, pick = spec
            sweep = {}
            for t, f in sw.items():
                r = load(f)
                assert r["temperature"] == t
                k, n = counts(r)
                sweep[t] = float(Fraction(100 * k, n))
            held = {t: counts(load(f)) for t, f in ho.items()}
            src = (", ".join(link(f, prefix) for f in list(sw.values()) + list(ho.values()))
                   + " (no protocol file: this sweep ran after the held-out rows)")
        sw_cell = " / ".join(f"{sweep[t]:.1f}" if t in sweep else "—" for t in (1.0, 0.75, 0.5))
        h1 = held.get(1.0)
        hp = held.get(pick) if pick != 1.0 else None
        out.append([label, sw_cell, f"{temp(pick)}",
                    f"**{pct(*h1)}** {ci(*h1)}" if h1 else "—",
                    f"**{pct(*hp)}** {ci(*hp)}" if hp else "—", src])
    head = ["run", "sweep: training seeds 0..19, T = 1 / 0.75 / 0.5", "pick",
            "held out T=1 [95% CI]", "held out at the pick [95% CI]", "report"]
    return table(head, out) + ["", "Sweep: 20 training seeds per task (200 episodes at each T); the pick is "
                               "the highest sweep mean, ties to the higher T, fixed before any held-out episode where the row has a protocol file; "
                               "held out: 50 episodes per task, seeds 1000..1049, Wilson 95% CI."]


def sweep_table(rows, prefix="results/"):
    """rows: (label, {T: report}) of training-seed sweeps (5 or 20 seeds per task)."""
    ts = (1.0, 0.75, 0.5, 0.0)
    out = []
    for label, files in rows:
        cells = []
        eps = set()
        for t in ts:
            f = files.get(t)
            if f is None:
                cells.append("—")
                continue
            r = load(f)
            assert r["temperature"] == t, f
            k, n = counts(r)
            eps.add(episodes_cell(r))
            cells.append(pct(k, n))
        out.append([label] + cells + [", ".join(sorted(eps)),
                                      ", ".join(link(files[t], prefix) for t in ts if t in files)])
    return table(["run", "T=1", "T=0.75", "T=0.5", "T=0", "episodes (seeds)", "reports"], out)


def latency_table(rows, prefix="results/"):
    """rows: (label, report) of the short quiet-machine latency runs."""
    out = []
    for label, f in rows:
        r = load(f)
        meds = [r["tasks"][t]["server_latency"]["median_ms"] for t in r["tasks"]]
        reqs = [r["tasks"][t]["server_latency"]["n"] for t in r["tasks"]]
        p50, p90 = server_ms(r)
        out.append([label, r["time"][:16].replace("T", " "), r["backend"].split(" ")[0],
                    " / ".join(f"{m:.3f}" for m in meds), f"{min(meds):.3f}-{max(meds):.3f}",
                    f"{p50:.3f} / {p90:.3f}", f"{r['latency']['median_ms']:.2f}",
                    "-".join(str(x) for x in (min(reqs), max(reqs))), link(f, prefix)])
    head = ["run", "time (UTC)", "server backend", "server p50 ms per task: " + " / ".join(
        SHORT[t] for t in load(rows[0][1])["tasks"]), "range", "summary p50 / p90", "client round trip p50 ms",
        "requests per task", "report"]
    return table(head, out) + ["", "Summary: the median over the tasks of each task's server p50 (and p90), "
                               "as in the results table; 3 episodes per task, seeds 1000..1002."]


# ---- LASA ---------------------------------------------------------------------------------------

def t975(df):
    """Student t 97.5% quantile (Cornish-Fisher expansion; within 1e-3 for df >= 10)."""
    z = 1.959963984540054
    return (z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df ** 2)
            + (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / (384 * df ** 3))


LASA_SHIPPED = [("`lasa-mlp`", "models/lasa-mlp.safetensors"),
                ("`lasa-transformer`", "models/lasa-transformer.safetensors")]


def lasa_shipped():
    head = ["policy (`models/NAME.safetensors`)", "T", "held-out NLL/dim", "DTW mm, all 30 [95% CI]",
            "4 multimodal", "26 single", "held-out demos", "report"]
    out = []
    desc = {"nina-mlp": "NinA-MLP (small: 12 steps, width 64)",
            "nina-transformer": "NinA-Transformer (small: 6 steps, width 64, 2 sub-blocks)"}
    # T=0 rows: `nina-train eval --temperature 0` printed them; no report was kept (docs/training.md).
    t0 = {"models/lasa-mlp.safetensors": (1.34, 1.28, 1.35),
          "models/lasa-transformer.safetensors": (1.54, 1.39, 1.57)}
    for name, model in LASA_SHIPPED:
        c = card(model)
        m = c["metrics"]
        tr = c["training"]
        per = [x["dtw_mm"] for x in m["tasks"]]
        assert len(per) == 30 and abs(statistics.mean(per) - m["dtw_mm"]) < 1e-6
        half = t975(len(per) - 1) * statistics.stdev(per) / math.sqrt(len(per))
        extra = f", `--dropout {tr['dropout']:g}`" if "dropout" in tr else ""
        label = f"{name}: {desc[c['kind']]}, {tr['steps']} steps{extra}"
        out.append([label, temp(m.get("temperature", 1.0)), f"{m['nll_per_dim']:.2f}",
                    f"**{m['dtw_mm']:.2f}** [{m['dtw_mm'] - half:.2f}, {m['dtw_mm'] + half:.2f}]",
                    f"{m['dtw_mm_multimodal']:.2f}", f"{m['dtw_mm_single']:.2f}", m["held_out_episodes"],
                    f"the model card of `{model}` (`metrics`)"])
        a, mm, s = t0[model]
        out.append([name, "0 (z = 0; what the training split picks)", f"{m['nll_per_dim']:.2f}", f"**{a:.2f}**",
                    f"{mm:.2f}", f"{s:.2f}", m["held_out_episodes"], NO_REPORT])
    # the baselines are not shipped and their runs kept no report (docs/training.md, Reproduce)
    out.append(["FLOWER (width 64, 2 blocks, 4 Euler steps), 6000 steps, not shipped", "—", "—", "**1.56**",
                "1.83", "1.52", 30, NO_REPORT])
    out.append(["MSE head (2 hidden layers of 256), 6000 steps, not shipped", "—", "—", "**1.57**", "1.54", "1.57",
                30, NO_REPORT])
    return table(head, out) + [
        "", "DTW: closed-loop rollout from each held-out demonstration's start (one per shape) against that "
        "demonstration, mm; lower is better. [95% CI]: mean over the 30 shapes ± t(29) x their standard "
        "deviation / sqrt(30); it is the spread across shapes, wider than the uncertainty of a difference "
        "between two policies on the same shapes. NLL/dim does not depend on T. No server latency: the LASA "
        "policies are run in `nina-train eval` and the browser demo, not through `nina serve`."]


def lasa_shapes():
    cards = [(name, card(model)) for name, model in LASA_SHIPPED]
    shapes = [x["task"] for x in cards[0][1]["metrics"]["tasks"]]
    out = []
    for i, s in enumerate(shapes):
        row = [s, "yes" if cards[0][1]["metrics"]["tasks"][i]["multimodal"] else ""]
        for _, c in cards:
            x = c["metrics"]["tasks"][i]
            assert x["task"] == s
            row.append(f"{x['dtw_mm']:.2f}")
        out.append(row)
    return table(["shape", "multimodal"] + [f"{n} DTW mm (T=1)" for n, _ in cards], out)


# ---- MT50 (docs/metaworld.md) -------------------------------------------------------------------

# Latency: one architecture, one report (the 12000-step and 100-epoch runs of a head share it): five
# back-to-back rounds of SUITE=mt50 tools/metaworld/latency.sh on 2026-12-25, the round with each
# model's median summary p50 (docs/perf/2026-12-25-k28/latency-rounds.json has all five).
LAT_MLP = "mt50-mlp-100ep-cpu-latency-2026-12-25.json"
LAT_MLP28 = "mt50-mlp-k28-100ep-cpu-latency-2026-12-25.json"
LAT_TR = "mt50-transformer-100ep-cpu-latency-2026-12-25.json"
LAT_FLOWER = "mt50-flower-100ep-burn-ndarray-latency-2026-12-25.json"
LAT_MSE = "mt50-mse-100ep-cpu-latency-2026-12-25.json"
PICKED = " (picked on training seeds)"

MT50_ROWS = [
    ("`mt50-mlp`: NinA-MLP (small, K=12), 12000 steps x 80 = 0.96 M samples (11 epochs)", "mt50-mlp-eval.json.gz", LAT_MLP),
    ("`mt50-mlp`", "mt50-mlp-T0.0-eval.json.gz", LAT_MLP, PICKED),
    ("`mt50-transformer`: NinA-Transformer (small, K=6), 12000 steps x 80 = 0.96 M samples (11 epochs), `--dropout 0`", "mt50-transformer-eval.json.gz",
     LAT_TR),
    ("`mt50-transformer`", "mt50-transformer-T0.5-eval.json.gz", LAT_TR, PICKED),
    ("`mt50-flower`: FLOWER (diffusion, 4 Euler steps), 12000 steps x 80 = 0.96 M samples (11 epochs)", "mt50-flower-eval.json.gz", LAT_FLOWER),
    ("`mt50-mse`: MSE regression head, 12000 steps x 80 = 0.96 M samples (11 epochs)", "mt50-mse-eval.json.gz", LAT_MSE),
    ("`mt50-mlp-100ep`: NinA-MLP (small, K=12), 96937 steps x 80 = 7.75 M samples = 100 epochs", "mt50-mlp-100ep-eval.json.gz", LAT_MLP),
    ("`mt50-mlp-100ep`", "mt50-mlp-100ep-T0.0-eval.json.gz", LAT_MLP, PICKED),
    ("`mt50-mlp-k28-100ep`: NinA-MLP (the paper's K=28, width 64), 96937 steps x 80 = 7.75 M samples = 100 epochs",
     "mt50-mlp-k28-100ep-T1.0-eval.json.gz", LAT_MLP28),
    ("`mt50-mlp-k28-100ep`", "mt50-mlp-k28-100ep-T0.5-eval.json.gz", LAT_MLP28, PICKED),
    ("`mt50-transformer-100ep`: NinA-Transformer (small, K=6), 96937 steps x 80 = 7.75 M samples = 100 epochs, `--dropout 0`",
     "mt50-transformer-100ep-eval.json.gz", LAT_TR),
    ("`mt50-transformer-100ep`", "mt50-transformer-100ep-T0.0-eval.json.gz", LAT_TR, PICKED),
    # Trained 100 epochs with its RMSNorm weights trained (2026-12-24).
    ("`mt50-flower-100ep`: FLOWER (diffusion, 4 Euler steps), 96937 steps x 80 = 7.75 M samples = 100 epochs",
     "mt50-flower-100ep-eval.json.gz", LAT_FLOWER),
    ("`mt50-mse-100ep`: MSE regression head, 96937 steps x 80 = 7.75 M samples = 100 epochs", "mt50-mse-100ep-eval.json.gz", LAT_MSE),
]


def where_of(r):
    """How the policy ran in the evaluation: in-process through the Python package, or behind nina serve."""
    path = (r.get("backend") or "?").split(" ")[0]
    how = "in-process" if (r.get("url") or "").startswith("in-process:") else "`nina serve`"
    return f"{how}, {path}"


def runner_of(r):
    run = r.get("runner") or {}
    if run.get("kind") == "ray":
        return f"Ray {run['ray']}, {run['workers']} workers"
    return "one process"


def shipped_mt50():
    head = ["policy (`models/NAME.safetensors`)", "T", "**mean** [95% CI]", "episodes (seeds)",
            "server ms/chunk (p50 / p90)", "evaluated", "params", "report"]
    out = []
    for label, f, lat, *note in MT50_ROWS:
        r = load(f)
        k, n = counts(r)
        p50, p90 = server_ms(load(lat))
        out.append([label, t_of(r) + "".join(note), f"**{pct(k, n)}** {ci(k, n)}", episodes_cell(r), f"{p50:.3f} / {p90:.3f}",
                    f"{where_of(r)}; {runner_of(r)}", f"{r['model']['params']:,}", link(f, "results/")])
    day = load(MT50_ROWS[0][2])["time"][:10]
    lats = list(dict.fromkeys(x[2] for x in MT50_ROWS))
    return table(head, out) + [
        "", MEAN_METHOD + " T: sampling temperature (NinA only; the baselines do not take one).", "",
        f"Server ms/chunk: `nina serve`'s own time per `infer` request, the median over tasks of each task's "
        f"p50 (and p90), from separate short runs on a quiet machine ({day}; 3 episodes of reach, "
        "drawer-close and window-open, `SUITE=mt50 tools/metaworld/latency.sh`, five back-to-back rounds, "
        "the round with each model's median; one report per architecture, shared by its 12000-step and "
        "100-epoch runs): " + ", ".join(link(x, "results/") for x in lats)
        + ". NinA and the MSE head on the hand-written CPU path, FLOWER on burn-ndarray."]


def paired(a, b):
    """Per-episode success differences a - b, paired by (task, seed): (mean, low, high) in points with a
    normal 95% interval on the paired differences, and (a only, b only, both, neither)."""
    d, tally = [], [0, 0, 0, 0]
    for t, ra in a["tasks"].items():
        eb = {e["seed"]: e["success"] for e in b["tasks"][t]["per_episode"]}
        for e in ra["per_episode"]:
            x, y = bool(e["success"]), bool(eb[e["seed"]])
            d.append(int(x) - int(y))
            tally[0 if x and not y else 1 if y and not x else 2 if x else 3] += 1
    n = len(d)
    m = sum(d) / n
    sd = statistics.stdev(d) if n > 1 else 0.0
    h = 1.96 * sd / math.sqrt(n)
    return 100 * m, 100 * (m - h), 100 * (m + h), tally, n


def mt50_diff():
    flower = load("mt50-flower-eval.json.gz")
    head = ["difference (paired by task and episode seed)", "points [95% CI]", "episodes", "only the first succeeded",
            "only FLOWER", "both", "neither"]
    out = []
    for label, f in [("NinA-MLP (T=1) minus FLOWER", "mt50-mlp-eval.json.gz"),
                     ("NinA-MLP (T=0, picked on training seeds) minus FLOWER", "mt50-mlp-T0.0-eval.json.gz"),
                     ("NinA-Transformer (T=1) minus FLOWER", "mt50-transformer-eval.json.gz"),
                     ("NinA-Transformer (T=0.5, picked on training seeds) minus FLOWER", "mt50-transformer-T0.5-eval.json.gz"),
                     ("MSE head minus FLOWER", "mt50-mse-eval.json.gz"),
                     ("NinA-MLP 100 epochs (T=1) minus FLOWER 12000 steps", "mt50-mlp-100ep-eval.json.gz"),
                     ("NinA-MLP 100 epochs (T=0, picked on training seeds) minus FLOWER 12000 steps",
                      "mt50-mlp-100ep-T0.0-eval.json.gz"),
                     ("NinA-Transformer 100 epochs (T=1) minus FLOWER 12000 steps", "mt50-transformer-100ep-eval.json.gz"),
                     ("NinA-Transformer 100 epochs (T=0, picked on training seeds) minus FLOWER 12000 steps",
                      "mt50-transformer-100ep-T0.0-eval.json.gz"),
                     ("MSE head 100 epochs minus FLOWER 12000 steps", "mt50-mse-100ep-eval.json.gz")]:
        m, lo, hi, tally, n = paired(load(f), flower)
        out.append([label, f"**{m:+.1f}** [{lo:+.1f}, {hi:+.1f}]", n] + tally)
    # At equal training: against FLOWER trained 100 epochs too.
    flower100 = load("mt50-flower-100ep-eval.json.gz")
    for label, f in [("NinA-MLP 100 epochs (T=0, picked) minus FLOWER 100 epochs", "mt50-mlp-100ep-T0.0-eval.json.gz"),
                     ("NinA-MLP K=28 100 epochs (T=1) minus FLOWER 100 epochs", "mt50-mlp-k28-100ep-T1.0-eval.json.gz"),
                     ("NinA-MLP K=28 100 epochs (T=0.5, picked) minus FLOWER 100 epochs",
                      "mt50-mlp-k28-100ep-T0.5-eval.json.gz"),
                     # Two more training seeds of the same recipe (not shipped), each at its own pick.
                     ("NinA-MLP K=28 100 epochs, training seed 43 (T=0, picked) minus FLOWER 100 epochs",
                      "mt50-mlp-k28-100ep-s43-T0.0-eval.json.gz"),
                     ("NinA-MLP K=28 100 epochs, training seed 44 (T=0.5, picked) minus FLOWER 100 epochs",
                      "mt50-mlp-k28-100ep-s44-T0.5-eval.json.gz"),
                     ("NinA-Transformer 100 epochs (T=0, picked) minus FLOWER 100 epochs",
                      "mt50-transformer-100ep-T0.0-eval.json.gz"),
                     ("MSE head 100 epochs minus FLOWER 100 epochs", "mt50-mse-100ep-eval.json.gz"),
                     ("FLOWER 100 epochs minus FLOWER 12000 steps", "mt50-flower-100ep-eval.json.gz")]:
        base = flower if "12000" in label else flower100
        m, lo, hi, tally, n = paired(load(f), base)
        out.append([label, f"**{m:+.1f}** [{lo:+.1f}, {hi:+.1f}]", n] + tally)
    return table(head, out) + ["", "Each episode (task, seed) was run by every policy; the difference of their "
                               "successes (+1, 0 or -1) is averaged over the episodes, with a normal 95% interval "
                               "on those paired differences (1.96 standard errors)."]


def mt50_sweep():
    return sweep_table([(f"{name} (`mt50-{m}`)", {t: f"mt50-{m}-trainseeds5-T{t}.json.gz" for t in (1.0, 0.5, 0.0)})
                        for name, m in (("NinA-MLP", "mlp"), ("NinA-Transformer", "transformer"),
                                        ("NinA-MLP, 100 epochs", "mlp-100ep"),
                                        ("NinA-MLP K=28, 100 epochs", "mlp-k28-100ep"),
                                        ("NinA-MLP K=28, 100 epochs, training seed 43", "mlp-k28-100ep-s43"),
                                        ("NinA-MLP K=28, 100 epochs, training seed 44", "mlp-k28-100ep-s44"),
                                        ("NinA-Transformer, 100 epochs", "transformer-100ep"))]) + [
        "", "Success in percent on the training seeds 0..4 (5 episodes of every task; the demonstrations were "
        "recorded from seeds 0..19), at each temperature; the pick is the highest mean, ties to the higher "
        "temperature, and only then are the held-out seeds run at it."]


def mt50_runners():
    """The same evaluation run four ways: its outcome (eval_client.outcome) compared with the one-process run's."""
    from outcome import outcome  # tools/metaworld/outcome.py (on the path above)
    rows = [("one process (no Ray)", "mt50-mlp-e10-oneprocess.json.gz"),
            ("local Ray, 1 worker", "mt50-mlp-e10-ray1.json.gz"),
            ("local Ray, 2 workers", "mt50-mlp-e10-ray2.json.gz"),
            ("`--address` of a cluster of two Ray nodes (a head and a worker, 1 CPU each), 2 workers",
             "mt50-mlp-e10-ray2-twonodes.json.gz")]
    base = load(rows[0][1])
    out = []
    for label, f in rows:
        r = load(f)
        k, n = counts(r)
        nodes = len((r.get("runner") or {}).get("nodes") or [None])
        out.append([label, nodes, f"{r['wall_seconds']:.1f}", f"{pct(k, n)}", episodes_cell(r),
                    "yes" if outcome(r) == outcome(base) else "**no**", link(f, "results/")])
    return table(["run", "Ray nodes", "wall s", "mean success", "episodes (seeds)",
                  "outcome = one process's", "report"], out) + [
        "", "`mt50-mlp`, T=1, 10 episodes of every MT50 task, in-process on the CPU path, quiet machine "
        f"({base['time'][:10]}). wall s: the report's own wall time (the actors' start and policy loads "
        "included; Ray's own start before it is not). outcome: every episode's seed, success, length and "
        "requests, and every rate (`eval_client.outcome`). The same 500 episodes inside the 50-episode "
        "evaluation of the MT50 table (2 workers, run while two trainings shared the cores): "
        + ("the same, episode by episode." if first_ten_equal(load("mt50-mlp-eval.json.gz"), base)
           else "**different**.")]


def first_ten_equal(full, part):
    """Every task's first episodes of `full` are `part`'s episodes (seed, success, length, requests)."""
    return all(full["tasks"][t]["per_episode"][:len(r["per_episode"])] == r["per_episode"]
               for t, r in part["tasks"].items())


def mt50_tasks():
    reports = [load(x[1]) for x in MT50_ROWS]
    tasks = list(reports[0]["tasks"])
    names = [("NinA-MLP 100 epochs" if "mlp-100ep" in x[1] else "NinA-MLP K=28 100 epochs" if "mlp-k28" in x[1] else "MSE 100 epochs" if "mse-100ep" in x[1] else
              "NinA-Transformer 100 epochs" if "transformer-100ep" in x[1] else
              "FLOWER 100 epochs" if "flower-100ep" in x[1] else
              "NinA-MLP" if "mlp" in x[1] else
              "NinA-Transformer" if "transformer" in x[1] else
              "FLOWER" if "flower" in x[1] else "MSE") + (f", T={t_of(r)}" if is_nina(r) else "")
             for x, r in zip(MT50_ROWS, reports)]
    out = [[t] + [rate(r, t) for r in reports] for t in tasks]
    out.append(["**mean**"] + [f"**{pct(*counts(r))}**" for r in reports])
    return table(["task"] + names, out)


# ---- docs/results/README.md --------------------------------------------------------------------

POLICY = {"mlp": "NinA-MLP", "trans": "NinA-Transformer", "flower": "FLOWER", "mse": "MSE head"}


def policy_of(name, r):
    if "results" in r and "machine" in r:
        return ", ".join(sorted({x["model"] for x in r["results"]}))
    if "dtw_mm" in r:
        return "NinA-Transformer (LASA, 6000 steps, dropout 0.1)" if name.startswith("lasa-transformer") else r["kind"]
    model = r["model"] if isinstance(r["model"], str) else r["model"]["name"]
    if isinstance(r["model"], dict):
        kind = kind_of(r)
        who = POLICY[r["config"]["backbone"]] if kind == "nina" else POLICY[kind]
    else:
        who = next(v for k, v in (("transformer", "NinA-Transformer"), ("mlp", "NinA-MLP"),
                                  ("flower", "FLOWER"), ("mse", "MSE head")) if f"-{k}" in name)
    return f"{who} `{model.replace('/model.safetensors', '')}`"


def measured(name, r):
    if "results" in r and "machine" in r:
        return "bench (`nina bench`): " + ", ".join(
            f"batch {b}" for b in sorted({x["batch"] for x in r["results"]})) + "; paths " + ", ".join(
            sorted({x["path"] for x in r["results"]}))
    if "dtw_mm" in r:
        return f"LASA eval: held-out rollouts (DTW), NLL; {r['held_out_episodes']} demos"
    if "sweep" in r and "heldout" in r:
        miss = [v for v in r["reports"].values() if not (RESULTS / v).exists()]
        s = (f"protocol: sweep {r['sweep']['episodes_per_task']} x {len(r['tasks'])} tasks (seeds "
             f"{r['sweep']['seeds']}), pick T={temp(r['pick'])}, held out {r['heldout']['episodes_per_task']} x "
             f"{len(r['tasks'])} (seeds {r['heldout']['seeds']})")
        return s + ("; names " + ", ".join(miss) + ", not in docs/results" if miss else "")
    n_t = len(r["tasks"])
    eps = r["episodes_per_task"]
    best = f", best of {r['num_samples']} by log p" if r["num_samples"] > 1 else ""
    if "latency" in name:
        return f"latency: server ms per chunk, {eps} x {n_t} tasks, {r['backend'].split(' ')[0]}"
    if "confirm" in name:
        return f"confirm on fresh seeds: {eps} x {n_t} tasks (seeds {r['seeds']}){best}"
    if r["seeds"].startswith("0.."):
        return f"trainseeds sweep: {eps} x {n_t} tasks (training seeds {r['seeds']}){best}"
    return f"eval (held out): {eps} x {n_t} tasks (seeds {r['seeds']}){best}"


def temperature_of(r):
    if "sweep" in r and "heldout" in r:
        return ("sweep " + " / ".join(temp(float(t)) for t in r["sweep"]["mean_success"]) + "; held out "
                + " / ".join(temp(float(t)) for t in r["heldout"]["by_temperature"]))
    if "temperature" in r and ("dtw_mm" in r or is_nina(r)):
        return temp(r["temperature"])
    return "-"


def result_of(name, r):
    if "results" in r and "machine" in r:
        return f"{len(r['results'])} (model, path, batch) records"
    if "dtw_mm" in r:
        return f"DTW {r['dtw_mm']:.2f} mm, NLL/dim {r['nll_per_dim']:.2f}"
    if "sweep" in r and "heldout" in r:
        return "held out " + " / ".join(f"{v['mean']:.1f}" for v in r["heldout"]["by_temperature"].values())
    k, n = counts(r)
    if "latency" in name:
        p50, p90 = server_ms(r)
        return f"server {p50:.3f} / {p90:.3f} ms"
    return f"{pct(k, n)}% {ci(k, n)}"


def date_of(r):
    if "time" in r:
        return r["time"][:16].replace("T", " ")
    d = r.get("date", "")
    if d.startswith("unix "):
        return datetime.datetime.fromtimestamp(int(d[5:]), datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")
    return "-"


def host_of(r):
    m = r.get("machine")
    v = r.get("versions")
    parts = []
    if m:
        parts.append(f"{m['hostname']}: {m['cpu']}, {m['cores']} cores, {m['os']}")
    if v:
        parts.append(", ".join(f"{k} {x}" for k, x in v.items()))
    return "; ".join(parts) or "-"


def index():
    files = sorted(p.name for p in RESULTS.iterdir() if p.name.endswith((".json", ".json.gz")))
    out = []
    for f in files:
        r = load(f)
        out.append([link(f, ""), policy_of(f, r), measured(f, r), temperature_of(r), result_of(f, r),
                    date_of(r), host_of(r)])
    others = sorted(p.name for p in RESULTS.iterdir() if not p.name.endswith((".json", ".json.gz", "README.md")))
    lines = table(["file", "policy / model", "what it measured", "T", "result", "date (UTC)", "host / versions"], out)
    lines += ["", f"{len(files)} reports" + (f"; other files: {', '.join(others)}" if others else "") + ". "
              "result: the pooled success rate [Wilson 95% CI] for an eval, the protocol's held-out means (T "
              "in the order of the T column), the summary server latency (median over tasks of the per-task "
              "p50 / p90) for a latency run. T: the sampling temperature (NinA only: '-' for FLOWER, the MSE "
              "head and the benches). date: the report's `time` (or a bench's `date`); host / versions: the "
              "report's `machine` and `versions` fields, '-' where it has neither."]
    return lines


# ---- ablations (docs/ablations.md) -------------------------------------------------------------

def ab_steps():
    return success_table([
        ("NinA-MLP, 4000 steps", "mt10-mlp-eval.json"),
        ("NinA-MLP, 4000 steps", "mt10-mlp-T0.5-eval.json"),
        ("NinA-MLP, 12000 steps (shipped)", "mt10-mlp-12k-eval.json"),
        ("NinA-MLP, 12000 steps (shipped)", "mt10-mlp-12k-T0.5-eval.json"),
        ("FLOWER, 4000 steps", "mt10-flower-eval.json"),
        ("FLOWER, 12000 steps (shipped)", "mt10-flower-12k-eval.json"),
        ("MSE head, 4000 steps", "mt10-mse-eval.json"),
        ("MSE head, 12000 steps (shipped)", "mt10-mse-12k-eval.json"),
        ("NinA-Transformer, 3000 steps (dropout 0.1)", "mt10-transformer-eval.json"),
        ("NinA-Transformer, 3000 steps (dropout 0.1)", "mt10-transformer-T0.5-eval.json"),
        ("NinA-Transformer, 8000 steps (dropout 0.1)", "mt10-transformer-8k-eval.json"),
        ("NinA-Transformer, 8000 steps (dropout 0.1)", "mt10-transformer-8k-T0.5-eval.json"),
        ("NinA-Transformer, 12000 steps, `--dropout 0`", "mt10-transformer-d0-12k-eval.json"),
        ("NinA-Transformer, 12000 steps, `--dropout 0`", "mt10-transformer-d0-12k-T0.5-eval.json"),
        ("NinA-Transformer, 20000 steps (12000 + warm restart), `--dropout 0`", "mt10-transformer-d0-20k-eval.json"),
        ("NinA-Transformer, 20000 steps (12000 + warm restart), `--dropout 0`",
         "mt10-transformer-d0-20k-T0.5-eval.json"),
        ("NinA-Transformer, 26000 steps (20000 + warm restart), `--dropout 0`",
         "mt10-transformer-d0-26k-T1.0-eval.json"),
        ("NinA-Transformer, 26000 steps (20000 + warm restart), `--dropout 0`",
         "mt10-transformer-d0-26k-T0.5-eval.json"),
    ]) + ["", MEAN_METHOD]


def ab_cooldown():
    return success_table([
        ("26000 steps, at the schedule's floor (half the peak lr)", "mt10-transformer-d0-26k-T1.0-eval.json"),
        ("26000 steps, at the schedule's floor (half the peak lr)", "mt10-transformer-d0-26k-T0.5-eval.json"),
        ("30000: 26000 + 4000-step cooldown to lr 0 (shipped)", "mt10-transformer-d0-30k-cool-T1.0-eval.json"),
        ("30000: 26000 + 4000-step cooldown to lr 0 (shipped)", "mt10-transformer-d0-30k-cool-T0.5-eval.json"),
        ("30000: 26000 + 4000-step cooldown to lr 0 (shipped)", "mt10-transformer-d0-30k-cool-T0.75-eval.json",
         "(run after T=1 and T=0.5)"),
        ("36000: 30000 + warm restart + a second 4000-step cooldown", "mt10-transformer-d0-36k-cool2-T1.0-eval.json"),
        ("36000: 30000 + warm restart + a second 4000-step cooldown",
         "mt10-transformer-d0-36k-cool2-T0.75-eval.json", "(`protocol.py`'s pick)"),
    ]) + ["", "NinA-Transformer (small), `--dropout 0`, every row. " + MEAN_METHOD]


def ab_cooldown_protocol():
    return protocol_table([
        ("30000 steps, shipped",
         {1.0: "mt10-transformer-d0-30k-cool-trainseeds20-T1.0.json",
          0.75: "mt10-transformer-d0-30k-cool-trainseeds20-T0.75.json",
          0.5: "mt10-transformer-d0-30k-cool-trainseeds20-T0.5.json"},
         {1.0: "mt10-transformer-d0-30k-cool-T1.0-eval.json", 0.75: "mt10-transformer-d0-30k-cool-T0.75-eval.json"},
         0.75),
        ("36000 steps, two cooldowns", "mt10-transformer-d0-36k-cool2-protocol.json"),
    ])


def ab_sigma():
    return success_table([
        ("Transformer cooldown, sigma 0.015", "mt10-transformer-d0-30k-cool-s015-T1.0-eval.json"),
        ("Transformer cooldown, sigma 0.015", "mt10-transformer-d0-30k-cool-s015-T0.75-eval.json", "(pick)"),
        ("Transformer cooldown, sigma 0.03 (shipped)", "mt10-transformer-d0-30k-cool-T1.0-eval.json"),
        ("Transformer cooldown, sigma 0.03 (shipped)", "mt10-transformer-d0-30k-cool-T0.75-eval.json"),
        ("Transformer cooldown, sigma 0.06", "mt10-transformer-d0-30k-cool-s06-T1.0-eval.json"),
        ("Transformer cooldown, sigma 0.06", "mt10-transformer-d0-30k-cool-s06-T0.75-eval.json", "(pick)"),
        ("NinA-MLP 12000 steps, sigma 0.015", "mt10-mlp-12k-s015-T1.0-eval.json"),
        ("NinA-MLP 12000 steps, sigma 0.015", "mt10-mlp-12k-s015-T0.5-eval.json", "(pick)"),
        ("NinA-MLP 12000 steps, sigma 0.03 (shipped)", "mt10-mlp-12k-eval.json"),
        ("NinA-MLP 12000 steps, sigma 0.03 (shipped)", "mt10-mlp-12k-T0.5-eval.json", "(pick)"),
        ("NinA-MLP 12000 steps, sigma 0.06", "mt10-mlp-12k-s06-T1.0-eval.json"),
        ("NinA-MLP 12000 steps, sigma 0.06", "mt10-mlp-12k-s06-T0.75-eval.json", "(pick)"),
    ]) + ["", "Transformer: the shipped run's last leg (26000 -> 30000 steps, `--cooldown 4000`) with the sigma "
          "from step 26000; NinA-MLP: 12000 steps from scratch with the sigma throughout. " + MEAN_METHOD]


def ab_sigma_protocol():
    return protocol_table([
        ("Transformer cooldown, sigma 0.015", "mt10-transformer-d0-30k-cool-s015-protocol.json"),
        ("Transformer cooldown, sigma 0.03 (shipped)",
         {1.0: "mt10-transformer-d0-30k-cool-trainseeds20-T1.0.json",
          0.75: "mt10-transformer-d0-30k-cool-trainseeds20-T0.75.json",
          0.5: "mt10-transformer-d0-30k-cool-trainseeds20-T0.5.json"},
         {1.0: "mt10-transformer-d0-30k-cool-T1.0-eval.json", 0.75: "mt10-transformer-d0-30k-cool-T0.75-eval.json"},
         0.75),
        ("Transformer cooldown, sigma 0.06", "mt10-transformer-d0-30k-cool-s06-protocol.json"),
        ("NinA-MLP, sigma 0.015", "mt10-mlp-12k-s015-protocol.json"),
        ("NinA-MLP, sigma 0.03 (shipped; the protocol re-run, 2026-12-17)", "mt10-mlp-12k-protocol.json"),
        ("NinA-MLP, sigma 0.06", "mt10-mlp-12k-s06-protocol.json"),
    ])


def ab_clamp():
    return success_table([
        ("NinA-MLP 12000 steps, clamp (shipped)", "mt10-mlp-12k-eval.json"),
        ("NinA-MLP 12000 steps, clamp (shipped)", "mt10-mlp-12k-T0.5-eval.json"),
        ("NinA-MLP 12000 steps, `--no-noise-clamp`", "mt10-mlp-12k-noclamp-T1.0-eval.json"),
        ("NinA-MLP 12000 steps, `--no-noise-clamp`", "mt10-mlp-12k-noclamp-T0.5-eval.json", "(pick)"),
        ("Transformer 26000 -> 30000 cooldown, clamp (shipped)", "mt10-transformer-d0-30k-cool-T1.0-eval.json"),
        ("Transformer 26000 -> 30000 cooldown, clamp (shipped)", "mt10-transformer-d0-30k-cool-T0.75-eval.json"),
        ("Transformer 26000 -> 30000 cooldown, `--no-noise-clamp`",
         "mt10-transformer-d0-30k-cool-noclamp-T1.0-eval.json"),
        ("Transformer 26000 -> 30000 cooldown, `--no-noise-clamp`",
         "mt10-transformer-d0-30k-cool-noclamp-T0.75-eval.json", "(pick)"),
        ("Transformer 30000 -> 36000 (restart + cooldown), clamp", "mt10-transformer-d0-36k-cool2-T1.0-eval.json"),
        ("Transformer 30000 -> 36000 (restart + cooldown), clamp", "mt10-transformer-d0-36k-cool2-T0.75-eval.json",
         "(pick)"),
        ("Transformer 30000 -> 36000 (restart + cooldown), `--no-noise-clamp`",
         "mt10-transformer-d0-36k-cool2-noclamp-T1.0-eval.json"),
        ("Transformer 30000 -> 36000 (restart + cooldown), `--no-noise-clamp`",
         "mt10-transformer-d0-36k-cool2-noclamp-T0.75-eval.json", "(pick)"),
    ]) + ["", "The Transformer runs turn the clamp off only from the resumed step on. " + MEAN_METHOD]


def ab_clamp_protocol():
    return protocol_table([
        ("NinA-MLP, clamp (shipped; the protocol re-run, 2026-12-17)", "mt10-mlp-12k-protocol.json"),
        ("NinA-MLP, `--no-noise-clamp`", "mt10-mlp-12k-noclamp-protocol.json"),
        ("Transformer 30000, clamp (shipped)",
         {1.0: "mt10-transformer-d0-30k-cool-trainseeds20-T1.0.json",
          0.75: "mt10-transformer-d0-30k-cool-trainseeds20-T0.75.json",
          0.5: "mt10-transformer-d0-30k-cool-trainseeds20-T0.5.json"},
         {1.0: "mt10-transformer-d0-30k-cool-T1.0-eval.json", 0.75: "mt10-transformer-d0-30k-cool-T0.75-eval.json"},
         0.75),
        ("Transformer 30000, `--no-noise-clamp`", "mt10-transformer-d0-30k-cool-noclamp-protocol.json"),
        ("Transformer 36000, clamp", "mt10-transformer-d0-36k-cool2-protocol.json"),
        ("Transformer 36000, `--no-noise-clamp`", "mt10-transformer-d0-36k-cool2-noclamp-protocol.json"),
    ])


def ab_depth():
    return success_table([
        ("K=6 (the small preset), 12000 steps, `--dropout 0`", "mt10-transformer-d0-12k-eval.json"),
        ("K=6 (the small preset), 12000 steps, `--dropout 0`", "mt10-transformer-d0-12k-T0.5-eval.json"),
        ("K=12 (`--flow-steps 12`), 12000 steps, `--dropout 0`", "mt10-transformer-f12-d0-12k-T1.0-eval.json"),
        ("K=12 (`--flow-steps 12`), 12000 steps, `--dropout 0`", "mt10-transformer-f12-d0-12k-T0.75-eval.json",
         "(`protocol.py`'s pick)"),
    ], params=True) + ["", "NinA-Transformer (small, width 64, 2 sub-blocks). " + MEAN_METHOD]


def ab_depth_protocol():
    return protocol_table([("K=12, 12000 steps", "mt10-transformer-f12-d0-12k-protocol.json")])


def ab_depth_latency():
    return latency_table([
        ("FLOWER", "mt10-flower-burn-ndarray-latency-2026-12-17-f12ab.json"),
        ("NinA-Transformer K=6 (shipped)", "mt10-transformer-cpu-latency-2026-12-17-f12ab.json"),
        ("NinA-Transformer K=12", "mt10-transformer-f12-cpu-latency-2026-12-17-f12ab.json"),
    ])


DATA_RUNS = [
    ("NinA-MLP", "mlp"), ("FLOWER", "flower"), ("MSE head", "mse"), ("NinA-Transformer", "transformer")]


def ab_data():
    out = []
    for label, k in DATA_RUNS:
        for seeds, tag in (("60 seeds", "ft60"), ("20 seeds (control)", "ft20")):
            p = load(f"mt10-{k}-{tag}-protocol.json")
            held = p["heldout"]["by_temperature"]
            pick = p["pick"]
            files = {float(t): f for t, f in ((float(x.split("T=")[1]), v) for x, v in p["reports"].items()
                                              if x.startswith("held out"))}
            r1 = load(files[1.0])
            rp = load(files[pick]) if pick != 1.0 else None
            for r in filter(None, (r1, rp)):
                assert all(r["tasks"][t]["successes"] == r["tasks"][t]["episodes"] for t in TASKS if t not in HARD)
            sweep = " / ".join(f"{v:.1f}" for v in p["sweep"]["mean_success"].values())
            cells = [rate(r1, t) + (f" / {rate(rp, t)}" if rp else "") for t in HARD]
            k1 = counts(r1)
            assert abs(float(Fraction(100 * k1[0], k1[1])) - held["1.0"]["mean"]) < 1e-9
            mp = "—"
            if rp:
                kp = counts(rp)
                mp = f"**{pct(*kp)}** {ci(*kp)} (T={temp(pick)})"
            out.append([label, seeds, sweep] + cells + [f"**{pct(*k1)}** {ci(*k1)}", mp,
                                                        link(f"mt10-{k}-{tag}-protocol.json", "results/")])
    head = ["policy (+4000 steps from the shipped model)", "data", "sweep (T = 1 / 0.75 / 0.5)"] + [
        SHORT[t] for t in HARD] + ["**mean** (T=1) [95% CI]", "**mean** (the pick) [95% CI]", "report"]
    return table(head, out) + ["", "Per-task cells: T=1 / the pick for NinA; the other six tasks are at 100 in "
                               "every row (checked). Held out: 50 episodes per task, seeds 1000..1049; "
                               "the held-out eval reports are the protocol file's `reports`. " + MEAN_METHOD]


def ab_bestofn():
    return success_table([
        ("12000 steps `--dropout 0`, plain sampling", "mt10-transformer-d0-12k-trainseeds-T1.0.json"),
        ("12000 steps `--dropout 0`, plain sampling", "mt10-transformer-d0-12k-trainseeds-T0.5.json"),
        ("12000 steps `--dropout 0`, best of 16", "mt10-transformer-d0-12k-trainseeds-T1.0-best16.json"),
        ("30000 steps (shipped), plain sampling", "mt10-transformer-d0-30k-cool-trainseeds-T1.0.json"),
        ("30000 steps (shipped), best of 4", "mt10-transformer-d0-30k-cool-trainseeds-T1.0-best4.json"),
        ("30000 steps (shipped), best of 16", "mt10-transformer-d0-30k-cool-trainseeds-T1.0-best16.json"),
        ("30000 steps (shipped), plain sampling, held out", "mt10-transformer-d0-30k-cool-T1.0-eval.json"),
        ("30000 steps (shipped), best of 4, held out", "mt10-transformer-d0-30k-cool-T1.0-best4-eval.json"),
    ]) + ["", "NinA-Transformer, every row; best of N: `eval_client.py --num-samples N --select max-log-prob`. "
          "Training seeds 0..4 (5 per task) unless held out. " + MEAN_METHOD]


def ab_temperature():
    def tr(prefix, ts):
        return {t: f"{prefix}{t}.json" for t in ts}
    return sweep_table([
        ("NinA-MLP, 4000 steps", tr("mt10-mlp-trainseeds-T", (1.0, 0.5, 0.0))),
        ("NinA-Transformer, 3000 steps (dropout 0.1)", tr("mt10-transformer-trainseeds-T", (1.0, 0.5, 0.0))),
        ("NinA-Transformer, 12000 steps `--dropout 0`", tr("mt10-transformer-d0-12k-trainseeds-T", (1.0, 0.5, 0.0))),
        ("NinA-Transformer, 20000 steps", tr("mt10-transformer-d0-20k-trainseeds-T", (1.0, 0.5, 0.0))),
        ("NinA-Transformer, 26000 steps", tr("mt10-transformer-d0-26k-trainseeds-T", (1.0, 0.5, 0.0))),
        ("NinA-Transformer, 30000 steps (shipped)",
         tr("mt10-transformer-d0-30k-cool-trainseeds-T", (1.0, 0.75, 0.5, 0.0))),
        ("NinA-Transformer, 30000 steps (shipped), 20 seeds",
         tr("mt10-transformer-d0-30k-cool-trainseeds20-T", (1.0, 0.75, 0.5))),
        ("NinA-MLP, 12000 steps (shipped), 20 seeds", tr("mt10-mlp-12k-trainseeds20-T", (1.0, 0.75, 0.5))),
    ]) + ["", "Mean success in percent on the training seeds (all episodes pooled). The later runs' 20-seed "
          "sweeps are in the protocol tables of each group."]


def ab_lasa_dropout():
    out = []
    for name, f in (("T=1", "lasa-transformer-6k.json"), ("T=0.5", "lasa-transformer-6k-T0.5.json"),
                    ("T=0", "lasa-transformer-6k-T0.0.json")):
        r = load(f)
        out.append([f"dropout 0.1, {name}", f"{r['nll_per_dim']:.2f}", f"{r['dtw_mm']:.2f}",
                    f"{r['dtw_mm_multimodal']:.2f}", f"{r['dtw_mm_single']:.2f}", link(f, "results/")])
    c = card("models/lasa-transformer.safetensors")["metrics"]
    out.append(["`--dropout 0` (shipped), T=1", f"{c['nll_per_dim']:.2f}", f"{c['dtw_mm']:.2f}",
                f"{c['dtw_mm_multimodal']:.2f}", f"{c['dtw_mm_single']:.2f}",
                "the model card of `models/lasa-transformer.safetensors`"])
    for t, v in (("T=0.5", (1.71, 1.54, 1.73)), ("T=0", (1.54, 1.39, 1.57))):
        out.append([f"`--dropout 0` (shipped), {t}", f"{c['nll_per_dim']:.2f}"] + [f"{x:.2f}" for x in v] + [NO_REPORT])
    return table(["NinA-Transformer, LASA, 6000 steps", "held-out NLL/dim", "DTW mm (all 30)", "4 multimodal",
                  "26 single", "report"], out)


TABLES = {
    "mt50": shipped_mt50,
    "mt50-diff": mt50_diff,
    "mt50-tasks": mt50_tasks,
    "mt50-runners": mt50_runners,
    "mt50-sweep": mt50_sweep,
    "mt10": shipped_mt10,
    "mt10-fresh": fresh_seeds,
    "mt10-latency": lambda: latency_table([
        ("NinA-MLP", "mt10-mlp-cpu-latency.json"),
        ("NinA-MLP on burn-ndarray", "mt10-mlp-burn-ndarray-latency.json"),
        ("NinA-Transformer (the earlier same-size model)", "mt10-transformer-cpu-latency.json"),
        ("NinA-Transformer on burn-ndarray (the same)", "mt10-transformer-burn-ndarray-latency.json"),
        ("FLOWER", "mt10-flower-burn-ndarray-latency.json"),
        ("MSE head", "mt10-mse-cpu-latency.json"),
        ("NinA-MLP", "mt10-mlp-cpu-latency-2026-12-16.json"),
        ("NinA-Transformer, 20000 steps", "mt10-transformer-d0-20k-cpu-latency-2026-12-16.json"),
        ("NinA-Transformer, 20000 steps, on burn-ndarray", "mt10-transformer-d0-20k-burn-ndarray-latency-2026-12-16.json"),
        ("FLOWER", "mt10-flower-burn-ndarray-latency-2026-12-16.json"),
        ("NinA-MLP", "mt10-mlp-cpu-latency-2026-12-16-night.json"),
        ("NinA-Transformer", "mt10-transformer-cpu-latency-2026-12-16-night.json"),
        ("NinA-Transformer on burn-ndarray", "mt10-transformer-burn-ndarray-latency-2026-12-16-night.json"),
        ("FLOWER", "mt10-flower-burn-ndarray-latency-2026-12-16-night.json"),
        ("NinA-Transformer", "mt10-transformer-cpu-latency-2026-12-17-f12ab.json"),
        ("NinA-Transformer K=12 (not shipped)", "mt10-transformer-f12-cpu-latency-2026-12-17-f12ab.json"),
        ("FLOWER", "mt10-flower-burn-ndarray-latency-2026-12-17-f12ab.json"),
    ]),
    "lasa": lasa_shipped,
    "lasa-shapes": lasa_shapes,
    "index": index,
    "ablation-steps": ab_steps,
    "ablation-cooldown": ab_cooldown,
    "ablation-cooldown-protocol": ab_cooldown_protocol,
    "ablation-lasa-dropout": ab_lasa_dropout,
    "ablation-sigma": ab_sigma,
    "ablation-sigma-protocol": ab_sigma_protocol,
    "ablation-clamp": ab_clamp,
    "ablation-clamp-protocol": ab_clamp_protocol,
    "ablation-depth": ab_depth,
    "ablation-depth-protocol": ab_depth_protocol,
    "ablation-depth-latency": ab_depth_latency,
    "ablation-data": ab_data,
    "ablation-bestofn": ab_bestofn,
    "ablation-temperature": ab_temperature,
}

# Which doc holds which tables (--check also fails when one of these is missing from its doc).
DOCS = {
    "docs/metaworld.md": ["mt50", "mt50-diff", "mt50-tasks", "mt50-runners", "mt50-sweep", "mt10", "mt10-fresh", "mt10-latency"],
    "docs/training.md": ["lasa", "lasa-shapes"],
    "docs/ablations.md": ["ablation-steps", "ablation-cooldown", "ablation-cooldown-protocol",
                          "ablation-lasa-dropout", "ablation-sigma", "ablation-sigma-protocol", "ablation-clamp",
                          "ablation-clamp-protocol", "ablation-depth", "ablation-depth-protocol",
                          "ablation-depth-latency", "ablation-data", "ablation-bestofn", "ablation-temperature"],
    "docs/results/README.md": ["index"],
}

BLOCK = re.compile(r"(<!-- results:begin ([\w.-]+) -->\n)(.*?)(<!-- results:end -->)", re.S)


def generate(name):
    if name not in TABLES:
        raise SystemExit(f"tools/results.py: unknown table {name!r} (known: {', '.join(TABLES)})")
    return "\n".join(TABLES[name]()) + "\n"


def expected_for(path):
    try:
        rel = Path(path).resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return []
    return DOCS.get(rel, [])


def render(path):
    """(current text, regenerated text, problems) of one doc."""
    text = Path(path).read_text()
    found = [m.group(2) for m in BLOCK.finditer(text)]
    problems = [f"{path}: no <!-- results:begin {n} --> block" for n in expected_for(path) if n not in found]
    problems += [f"{path}: table {n!r} appears {found.count(n)} times" for n in set(found) if found.count(n) > 1]
    new = BLOCK.sub(lambda m: m.group(1) + generate(m.group(2)) + m.group(4), text)
    return text, new, problems


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--check", nargs="*", metavar="FILE", help="compare (default: every doc that holds a table)")
    g.add_argument("--write", nargs="*", metavar="FILE", help="regenerate in place (default: every doc)")
    g.add_argument("--print", metavar="NAME", help="print one table")
    g.add_argument("--list", action="store_true", help="the tables and their docs")
    args = ap.parse_args()
    if args.print:
        sys.stdout.write(generate(args.print))
        return 0
    if args.list:
        for doc, names in DOCS.items():
            print(f"{doc}: {', '.join(names)}")
        return 0
    files = (args.check if args.check is not None else args.write) or [str(ROOT / d) for d in DOCS]
    bad = 0
    for f in files:
        text, new, problems = render(f)
        for p in problems:
            print(p)
            bad += 1
        if args.write is not None:
            if new != text:
                Path(f).write_text(new)
                print(f"wrote {f}")
            continue
        if new != text:
            bad += 1
            sys.stdout.writelines(difflib.unified_diff(
                text.splitlines(True), new.splitlines(True), f"{f} (as committed)", f"{f} (generated)"))
    if args.check is not None:
        if bad:
            print("\nresult tables differ from docs/results; regenerate with: python3 tools/results.py --write")
            return 1
        print(f"result tables match docs/results ({len(files)} doc{'' if len(files) == 1 else 's'})")
    return 1 if bad and args.write is not None else 0


if __name__ == "__main__":
    sys.exit(main())
