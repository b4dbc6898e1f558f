"""Shared MetaWorld helpers for generate_demos.py and eval_client.py.

Two suites: MT10 and MT50 (`SUITES`); a task's id is its position in its suite's list, which is the order of
metaworld.env_dict.MT10_V3 / MT50_V3, so a model trained on a suite's data takes that suite's ids.
Episodes are identified by (task, seed): `make_env(task, seed)` builds the goal-observable task
(39-d observations, goal position included, as in the MT benchmarks) whose object/goal positions are
drawn from NumPy's global RNG seeded with `seed` at construction and then frozen, so the same seed
always gives the same initial state. Training demonstrations use seeds 0..19, evaluation uses 1000+k.
"""
import warnings

import numpy as np

# Order fixes the task index (the order of metaworld.env_dict.MT10_V3).
MT10_TASKS = [
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
]

# The order of metaworld.env_dict.MT50_V3 (metaworld 3.1.1); checked against it by suite_tasks().
MT50_TASKS = [
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3",
    "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3", "drawer-open-v3",
    "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3", "handle-press-v3",
    "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3", "pick-place-wall-v3", "pick-out-of-hole-v3",
    "pick-place-v3", "plate-slide-v3", "plate-slide-side-v3", "plate-slide-back-v3",
    "plate-slide-back-side-v3", "peg-insert-side-v3", "peg-unplug-side-v3", "soccer-v3", "stick-push-v3",
    "stick-pull-v3", "push-v3", "push-wall-v3", "push-back-v3", "reach-v3", "reach-wall-v3",
    "shelf-place-v3", "sweep-into-v3", "sweep-v3", "window-open-v3", "window-close-v3",
]

SUITES = {"mt10": MT10_TASKS, "mt50": MT50_TASKS}

EVAL_SEED_BASE = 1000

STATE_DEFINITION = (
    "MetaWorld v3 goal-observable observation (39 floats): [0:3] end-effector xyz (m), [3] gripper "
    "opening (finger distance / 0.1, clipped to [0, 1]), [4:18] object slots (pos xyz + quat wxyz of up "
    "to 2 objects, zero padded), [18:36] the same 18 values from the previous step (frame stack; equal "
    "to the current ones at reset), [36:39] goal xyz (m). Stored as recorded, no normalisation; "
    "state[t] is the observation the action at step t was chosen from."
)

ACTION_DEFINITION = (
    "4 floats in [-1, 1]: [0:3] end-effector xyz displacement (scaled by the env's action_scale 1/100 m "
    "per step), [3] gripper effort (-1 open, +1 close); the scripted policy's output clipped to [-1, 1]."
)


def quiet_warnings():
    warnings.filterwarnings("ignore", message=".*Constant\\(s\\) may be too high.*")
    warnings.filterwarnings("ignore", category=DeprecationWarning)


def suite_tasks(suite):
    """The task names of `suite` ("mt10" or "mt50") in task-id order; raises ValueError naming the known
    suites, or naming the difference when the installed metaworld orders the suite otherwise."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; known: {', '.join(SUITES)}")
    tasks = SUITES[suite]
    try:
        from metaworld import env_dict
        installed = list(getattr(env_dict, f"{suite.upper()}_V3").keys())
    except ImportError:
        return tasks
    if installed != tasks:
        raise ValueError(f"metaworld's {suite.upper()}_V3 is {installed}, not the task order this project's "
                         f"{suite} models were trained with ({tasks})")
    return tasks


def task_ids(names, suite="mt10"):
    """Ids (positions in the suite) of task `names`, with or without the -v3 suffix."""
    tasks = SUITES[suite] if suite in SUITES else suite_tasks(suite)
    out = []
    for n in names:
        if n not in tasks:
            # accept names without the version suffix
            cand = [t for t in tasks if t.rsplit("-v", 1)[0] == n]
            if not cand:
                raise ValueError(f"unknown {suite.upper()} task {n!r}; known: {', '.join(tasks)}")
            n = cand[0]
        out.append(tasks.index(n))
    return out


def mt10_task_ids(names):
    return task_ids(names, "mt10")


def make_env(task, seed):
    """Goal-observable env for `task` (name) whose goal/object positions are fixed by `seed`."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"]
    return cls(seed=int(seed))


def make_expert(task):
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task]()


def versions():
    import importlib.metadata as md

    out = {}
    for pkg in ("metaworld", "mujoco", "gymnasium", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def clip_action(a):
    return np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
