"""Shared MetaWorld helpers for generate_demos.py and eval_client.py.

Episodes are identified by (task, seed): `make_env(task, seed)` builds the goal-observable MT10 task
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


def mt10_task_ids(names):
    out = []
    for n in names:
        if n not in MT10_TASKS:
            # accept names without the version suffix
            cand = [t for t in MT10_TASKS if t.rsplit("-v", 1)[0] == n]
            if not cand:
                raise ValueError(f"unknown MT10 task {n!r}; known: {', '.join(MT10_TASKS)}")
            n = cand[0]
        out.append(MT10_TASKS.index(n))
    return out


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
