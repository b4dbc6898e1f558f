#!/usr/bin/env python3
"""The MT10 evaluation protocol of docs/metaworld.md in one command: pick the sampling temperature on
the training seeds, then measure on the held-out seeds.

1. Starts `nina serve` on a free port with --model (backend --backend).
2. Sweep: runs --sweep-episodes episodes per task on the demonstration seeds (--sweep-seed-base + k,
   default 0..19, all 20 of them: a 5-seed sweep picked a setting that lost 1.6 points held out) at each
   temperature of --temperatures.
3. Pick: the temperature with the highest mean success on the sweep; a tie goes to the higher
   temperature (the model's own distribution). The rule is fixed here, before any held-out episode runs.
4. Held-out: runs --episodes episodes per task on seeds --seed-base + k (default 1000..1049) at each
   temperature of --heldout (default "1,pick": the plain sample and the pick; "pick" alone for one run).

Writes OUT_DIR/NAME-trainseeds{E}-T{t}.json and OUT_DIR/NAME-T{t}-eval.json (eval_client.py reports)
and OUT_DIR/NAME-protocol.json (the sweep means, the pick and its rule, the held-out means per task),
and prints a summary. Everything runs through the real server and client, as the smoke test does.

    python3 tools/metaworld/protocol.py --model models/mt10-transformer.safetensors --name mt10-transformer
"""
import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.append(os.path.dirname(HERE))
import mw_common  # noqa: E402
from eval_client import evaluate  # noqa: E402
from nina_client import NinaClient, spawn_server, stop_server  # noqa: E402


def floats(s, what):
    try:
        xs = [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"{what}: expected comma-separated numbers, got {s!r}")
    if not xs or any(not (x >= 0.0) for x in xs):
        raise SystemExit(f"{what}: expected one or more temperatures >= 0, got {s!r}")
    return xs


def pick_temperature(sweep):
    """The temperature with the best mean success; ties go to the higher temperature."""
    return max(sweep, key=lambda t: (round(sweep[t], 9), t))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True)
    ap.add_argument("--name", required=True, help="prefix of the report files")
    ap.add_argument("--nina", default="target/release/nina")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--out-dir", default="runs")
    ap.add_argument("--tasks", default=",".join(mw_common.MT10_TASKS), help="comma-separated MT10 task names")
    ap.add_argument("--temperatures", default="1,0.75,0.5", help="the sweep's temperatures")
    ap.add_argument("--sweep-episodes", type=int, default=20)
    ap.add_argument("--sweep-seed-base", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=50, help="held-out episodes per task")
    ap.add_argument("--seed-base", type=int, default=mw_common.EVAL_SEED_BASE)
    ap.add_argument("--heldout", default="1,pick", help='held-out temperatures; "pick" is the sweep\'s choice')
    ap.add_argument("--max-steps", type=int, default=None, help="step limit per episode (default: env max, 500)")
    args = ap.parse_args()

    temps = floats(args.temperatures, "--temperatures")
    heldout_spec = [x if x == "pick" else floats(x, "--heldout")[0]
                    for x in (x.strip() for x in args.heldout.split(",")) if x]
    if not heldout_spec:
        raise SystemExit('--heldout: expected temperatures and/or "pick"')
    if args.sweep_episodes < 1 or args.episodes < 1:
        raise SystemExit("--sweep-episodes and --episodes must be at least 1")
    if args.sweep_seed_base + args.sweep_episodes > args.seed_base and args.seed_base + args.episodes > args.sweep_seed_base:
        raise SystemExit(f"the sweep seeds {args.sweep_seed_base}..{args.sweep_seed_base + args.sweep_episodes - 1} "
                         f"overlap the held-out seeds {args.seed_base}..{args.seed_base + args.episodes - 1}")
    mw_common.quiet_warnings()
    task_ids = mw_common.mt10_task_ids([t for t in args.tasks.split(",") if t])
    os.makedirs(args.out_dir, exist_ok=True)

    def write(report, name):
        path = os.path.join(args.out_dir, name)
        with open(path, "w") as f:
            json.dump(report, f, indent=1)
        return path

    def written(report, name):  # the summary names its reports relative to itself (they move together)
        return os.path.basename(write(report, name))

    def per_task(report):
        return {t: round(100 * r["success_rate"], 1) for t, r in report["tasks"].items()}

    t0 = time.time()
    try:
        server, url = spawn_server(args.nina, args.model, args.backend)
    except (OSError, RuntimeError) as e:
        raise SystemExit(f"could not start the server: {e}")
    summary = {"model": args.model, "backend": args.backend, "url": url, "tasks": [mw_common.MT10_TASKS[i] for i in task_ids]}
    try:
        with NinaClient(url) as client:
            sweep, files = {}, {}
            for t in temps:
                print(f"== sweep T={t}: {args.sweep_episodes} episodes per task, seeds "
                      f"{args.sweep_seed_base}..{args.sweep_seed_base + args.sweep_episodes - 1}", flush=True)
                rep = evaluate(client, task_ids, args.sweep_episodes, args.sweep_seed_base,
                               max_steps=args.max_steps, temperature=t)
                summary["server_backend"], summary["adapter"] = rep["backend"], rep["adapter"]
                sweep[t] = rep["mean_success_rate"]
                files[f"sweep T={t}"] = written(rep, f"{args.name}-trainseeds{args.sweep_episodes}-T{t}.json")
            pick = pick_temperature(sweep)
            heldout_temps = list(dict.fromkeys(pick if x == "pick" else x for x in heldout_spec))
            heldout = {}
            for t in heldout_temps:
                print(f"== held out T={t}{' (the pick)' if t == pick else ''}: {args.episodes} episodes per task, "
                      f"seeds {args.seed_base}..{args.seed_base + args.episodes - 1}", flush=True)
                rep = evaluate(client, task_ids, args.episodes, args.seed_base, max_steps=args.max_steps,
                               temperature=t)
                heldout[t] = {"mean": round(100 * rep["mean_success_rate"], 1), "tasks": per_task(rep)}
                files[f"held out T={t}"] = written(rep, f"{args.name}-T{t}-eval.json")
    finally:
        stop_server(server)

    summary.update({
        "sweep": {"episodes_per_task": args.sweep_episodes,
                  "seeds": f"{args.sweep_seed_base}..{args.sweep_seed_base + args.sweep_episodes - 1}",
                  "mean_success": {str(t): round(100 * m, 1) for t, m in sweep.items()}},
        "pick": pick,
        "rule": "highest mean success on the sweep seeds; ties to the higher temperature",
        "heldout": {"episodes_per_task": args.episodes,
                    "seeds": f"{args.seed_base}..{args.seed_base + args.episodes - 1}",
                    "by_temperature": {str(t): v for t, v in heldout.items()}},
        "reports": files,
        "wall_seconds": round(time.time() - t0, 1),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    })
    path = write(summary, f"{args.name}-protocol.json")
    print()
    print("sweep (training seeds): " + ", ".join(f"T={t} {100 * m:.1f}%" for t, m in sweep.items()) + f" -> pick T={pick}")
    for t, v in heldout.items():
        print(f"held out T={t}: {v['mean']:.1f}%  " + " ".join(f"{k.split('-v3')[0]} {s:g}" for k, s in v["tasks"].items() if s < 100))
    print(f"wrote {path} ({summary['wall_seconds']:.0f} s, backend {summary['server_backend']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
