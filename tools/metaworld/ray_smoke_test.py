#!/usr/bin/env python3
"""CI smoke test of the MetaWorld evaluation on Ray: a few short episodes of two MT50 tasks, run once in
this process and once fanned out over a local Ray with 2 workers (each loading the policy in-process), must
give the same outcome (eval_client.outcome(): every episode's seed, success, length and requests, and every
rate), and the Ray report must say it ran on Ray with 2 workers. It asserts no success rate: episodes this
short say nothing about a policy.

    python3 tools/metaworld/ray_smoke_test.py --model models/mt50-mlp-k28-100ep.safetensors
"""
import argparse
import json
import os
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import eval_client  # noqa: E402
import smoke_test  # noqa: E402  (its run(): a client whose output shows only when it fails)


def run(args):
    smoke_test.run([sys.executable, os.path.join(HERE, "eval_client.py"), *args])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="models/mt50-mlp-k28-100ep.safetensors")
    ap.add_argument("--suite", default="mt50")
    ap.add_argument("--tasks", default="reach-v3,button-press-topdown-v3")
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=40)
    args = ap.parse_args()
    d = tempfile.mkdtemp()
    common = ["--in-process", args.model, "--suite", args.suite, "--tasks", args.tasks, "--episodes", str(args.episodes),
              "--max-steps", str(args.max_steps)]
    t0 = time.time()
    run(common + ["--out", os.path.join(d, "single.json")])
    t1 = time.time()
    run(common + ["--ray", "--workers", "2", "--out", os.path.join(d, "ray.json")])
    t2 = time.time()
    single, on_ray = (json.load(open(os.path.join(d, f))) for f in ("single.json", "ray.json"))
    assert single["benchmark"] == f"metaworld-{args.suite}" and len(single["tasks"]) == len(args.tasks.split(",")), single["tasks"].keys()
    assert single["runner"]["kind"] == "single process", single["runner"]
    assert on_ray["runner"]["kind"] == "ray" and on_ray["runner"]["workers"] == 2, on_ray["runner"]
    a, b = eval_client.outcome(single), eval_client.outcome(on_ray)
    if a != b:
        for t in a["tasks"]:
            if a["tasks"][t] != b["tasks"][t]:
                print(f"{t}: single {a['tasks'][t]['per_episode']}\n{t}: ray    {b['tasks'][t]['per_episode']}")
        raise SystemExit("the Ray run's outcome differs from the single-process run's")
    n = sum(r["episodes"] for r in single["tasks"].values())
    print(f"ray smoke test passed: {n} episodes of {args.tasks} ({args.max_steps} steps at most) gave the same outcome "
          f"in one process ({t1 - t0:.1f} s) and on a local Ray with 2 workers ({t2 - t1:.1f} s, Ray "
          f"{on_ray['runner']['ray']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
