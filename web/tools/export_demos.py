#!/usr/bin/env python3
"""Write web/www/lasa_demos.json for the browser demo from data/lasa.safetensors.

For each of the 30 LASA shapes (in task-index order): its name, whether it is one of the dataset's
multimodal tasks, and the held-out demo's (episode_split == 1) states as [x, y] lists in state units.
The dataset's scale factors (action_to_state, position_scale, subsample, dt) come along so the page
can integrate rollouts when a model card does not carry them.

    python3 web/tools/export_demos.py [--data data/lasa.safetensors] [--out web/www/lasa_demos.json]

Needs numpy and safetensors (tools/requirements.txt).
"""
import argparse
import json
import os
import sys

import numpy as np
from safetensors import safe_open

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=os.path.join(ROOT, "data", "lasa.safetensors"))
    ap.add_argument("--out", default=os.path.join(ROOT, "web", "www", "lasa_demos.json"))
    ap.add_argument("--decimals", type=int, default=4, help="rounding of the states (default 4)")
    args = ap.parse_args(argv)

    with safe_open(args.data, "np") as f:
        meta = json.loads(f.metadata()["nina.dataset"])
        states = f.get_tensor("states")
        offsets = f.get_tensor("episode_offsets")
        ep_task = f.get_tensor("episode_task")
        ep_split = f.get_tensor("episode_split")

    if meta.get("state_dim") != 2 or states.shape[1] != 2:
        sys.exit(f"expected a 2-D state (LASA), got state_dim {meta.get('state_dim')}")
    tasks = meta["tasks"]
    multimodal = set(meta.get("multimodal_tasks", []))

    shapes = []
    for t, name in enumerate(tasks):
        eps = np.nonzero((ep_task == t) & (ep_split == 1))[0]
        if len(eps) != 1:
            sys.exit(f"task {t} ({name}): expected exactly one held-out episode, found {len(eps)}")
        e = int(eps[0])
        s = states[offsets[e]:offsets[e + 1]].astype(np.float64)
        demo = [[round(float(x), args.decimals), round(float(y), args.decimals)] for x, y in s]
        shapes.append({"index": t, "name": name, "multimodal": name in multimodal,
                       "episode": e, "demo": demo})

    out = {
        "dataset": meta.get("name", "lasa"),
        "source_file": "data/lasa.safetensors",
        "generated_by": "web/tools/export_demos.py",
        "state_dim": 2,
        "action_dim": int(meta.get("action_dim", 2)),
        "action_to_state": meta["action_to_state"],
        "position_scale": meta.get("position_scale"),
        "subsample": meta.get("subsample"),
        "dt": meta.get("dt"),
        "citation": meta.get("citation"),
        "shapes": shapes,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, separators=(",", ":"))
        fh.write("\n")
    print(f"wrote {args.out}: {len(shapes)} shapes, {os.path.getsize(args.out)} bytes")


if __name__ == "__main__":
    main()
