#!/usr/bin/env python3
"""Scripted-expert demonstrations for MetaWorld MT10 or MT50 -> data/metaworld_<suite>.safetensors.

For every task of the suite (--suite mt10 or mt50; metaworld 3.x names, task index = position in
mw_common.MT10_TASKS or MT50_TASKS) and every training seed 0..19 (--episodes), builds the goal-observable env with that
seed (mw_common.make_env), resets it and rolls out the task's scripted policy from `metaworld.policies`
(actions clipped to [-1, 1]). An episode stops `--extra-steps` (default 10) steps after the first step
with info["success"], or at the env's max path length (500). Only successful episodes are stored
(unless --keep-failures); failed seeds are reported and listed in the metadata. Episodes of seeds 18 and
19 (the last two training seeds, --held-out) get episode_split 1, the rest 0.

Evaluation (tools/metaworld/eval_client.py) uses seeds 1000+k, disjoint from these.

Runs headless and offline (no rendering). Usage:
    python tools/metaworld/generate_demos.py [--out data/metaworld_mt10.safetensors]
    python tools/metaworld/generate_demos.py --suite mt50      # -> data/metaworld_mt50.safetensors
"""
import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import mw_common  # noqa: E402


def rollout(task, seed, extra_steps, max_steps=None):
    env = mw_common.make_env(task, seed)
    policy = mw_common.make_expert(task)
    limit = env.max_path_length if max_steps is None else min(max_steps, env.max_path_length)
    obs, _ = env.reset()
    states, actions = [], []
    first_success = None
    for t in range(limit):
        a = mw_common.clip_action(policy.get_action(obs))
        states.append(np.asarray(obs, dtype=np.float64))
        actions.append(a)
        obs, _r, terminated, truncated, info = env.step(a)
        if first_success is None and info["success"]:
            first_success = t + 1  # number of steps taken when success was first reported
        if first_success is not None and t + 1 >= first_success + extra_steps:
            break
        if terminated or truncated:
            break
    env.close()
    return np.stack(states), np.stack(actions), first_success


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--suite", choices=sorted(mw_common.SUITES), default="mt10")
    ap.add_argument("--out", default=None, help="default data/metaworld_<suite>.safetensors")
    ap.add_argument("--episodes", type=int, default=20, help="training seeds 0..episodes-1 per task")
    ap.add_argument("--held-out", type=int, default=2, help="the last N seeds of each task get split 1")
    ap.add_argument("--extra-steps", type=int, default=10, help="steps kept after the first success")
    ap.add_argument("--keep-failures", action="store_true", help="also store failed episodes (500 steps)")
    ap.add_argument("--tasks", default=None, help="comma-separated task names (default: the whole suite)")
    args = ap.parse_args()
    suite = mw_common.suite_tasks(args.suite)
    if args.out is None:
        args.out = os.path.join(here, "..", "..", "data", f"metaworld_{args.suite}.safetensors")

    mw_common.quiet_warnings()
    from safetensors.numpy import save_file

    names = suite if args.tasks is None else args.tasks.split(",")
    task_names = [suite[i] for i in mw_common.task_ids(names, args.suite)]
    t_start = time.time()
    states, actions, offsets = [], [], [0]
    ep_task, ep_split, ep_seed, ep_success_step = [], [], [], []
    per_task = {}
    failed = []
    for name in task_names:
        task_id = suite.index(name)
        t0 = time.time()
        succ, lengths, first = 0, [], []
        for seed in range(args.episodes):
            s, a, fs = rollout(name, seed, args.extra_steps)
            ok = fs is not None
            succ += ok
            if ok:
                first.append(fs)
            else:
                failed.append({"task": name, "seed": seed})
            if not ok and not args.keep_failures:
                continue
            lengths.append(len(s))
            states.append(s)
            actions.append(a)
            offsets.append(offsets[-1] + len(s))
            ep_task.append(task_id)
            ep_split.append(1 if seed >= args.episodes - args.held_out else 0)
            ep_seed.append(seed)
            ep_success_step.append(fs if ok else -1)
        per_task[name] = {
            "task_id": task_id,
            "success_rate": succ / args.episodes,
            "successes": succ,
            "episodes": args.episodes,
            "stored": len(lengths),
            "mean_steps_to_success": float(np.mean(first)) if first else None,
            "max_steps_to_success": int(max(first)) if first else None,
            "mean_stored_length": float(np.mean(lengths)) if lengths else None,
            "seconds": round(time.time() - t0, 2),
        }
        print(f"{name:28s} success {succ:2d}/{args.episodes} stored {len(lengths):2d} "
              f"mean len {per_task[name]['mean_stored_length'] or 0:6.1f} ({per_task[name]['seconds']:.1f}s)",
              flush=True)
    gen_seconds = time.time() - t_start

    states = np.concatenate(states).astype(np.float32)
    actions = np.concatenate(actions).astype(np.float32)
    assert states.shape[1] == 39 and actions.shape[1] == 4
    assert np.all(np.isfinite(states)) and np.all(np.abs(actions) <= 1.0)

    env = mw_common.make_env(task_names[0], 0)
    dt = float(env.dt)
    max_path_length = int(env.max_path_length)
    env.close()
    vers = mw_common.versions()
    meta = {
        "name": f"metaworld_{args.suite}",
        "source": (
            f"MetaWorld {vers['metaworld']} (Farama Foundation, https://github.com/Farama-Foundation/Metaworld), "
            f"MuJoCo {vers['mujoco']}, gymnasium {vers['gymnasium']}: scripted expert policies "
            "(metaworld.policies.ENV_POLICY_MAP) rolled out by tools/metaworld/generate_demos.py"
        ),
        "license": "MIT (MetaWorld, Copyright (c) 2019 Meta-World Team; MuJoCo is Apache-2.0)",
        "citation": (
            "T. Yu et al., Meta-World: A Benchmark and Evaluation for Multi-Task and Meta Reinforcement "
            "Learning, CoRL 2019; R. McLean et al., Meta-World+, 2025"
        ),
        "tasks": list(suite),
        "multimodal_tasks": [],
        "state_dim": 39,
        "action_dim": 4,
        "dt": dt,
        "state_definition": mw_common.STATE_DEFINITION,
        "action_definition": mw_common.ACTION_DEFINITION,
        "env": "metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE['<task>-goal-observable'](seed=seed), then reset()",
        "train_seeds": list(range(args.episodes)),
        "held_out_seeds": list(range(args.episodes - args.held_out, args.episodes)),
        "eval_seeds": f"{mw_common.EVAL_SEED_BASE}+k (tools/metaworld/eval_client.py)",
        "episode_end": f"{args.extra_steps} steps after the first info['success'], or max_path_length {max_path_length}",
        "max_path_length": max_path_length,
        "only_successful_episodes": not args.keep_failures,
        "failed_episodes": failed,
        "episode_seed": ep_seed,
        "episode_success_step": ep_success_step,
        "expert": per_task,
        "generation_seconds": round(gen_seconds, 1),
    }
    tensors = {
        "states": states,
        "actions": actions,
        "episode_offsets": np.asarray(offsets, dtype=np.int64),
        "episode_task": np.asarray(ep_task, dtype=np.int64),
        "episode_split": np.asarray(ep_split, dtype=np.int64),
    }
    out = os.path.abspath(args.out)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    save_file(tensors, out, metadata={"nina.dataset": json.dumps(meta)})
    n_split = np.bincount(tensors["episode_split"], minlength=2)
    print(f"wrote {out} ({os.path.getsize(out)} bytes): {len(ep_task)} episodes "
          f"(train {n_split[0]}, held out {n_split[1]}), {states.shape[0]} steps; generation {gen_seconds:.1f}s")
    print(f"versions: {vers}")
    if failed:
        print(f"failed episodes (not stored unless --keep-failures): {failed}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
