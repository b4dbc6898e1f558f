#!/usr/bin/env python3
"""Write a tiny stand-in model file for testing the page against the MOCK nina-web package.

It carries only the metadata a LASA policy would (nina.config with action_dim 2, a 2-D state encoder with
30 tasks, a model card whose data section has action_to_state) and one dummy tensor; the real runtime
would reject it (no weights). Default output: web/www/pkg/mock-lasa.safetensors (gitignored).

    python3 web/tools/make_mock_model.py [--out PATH] [--T 10]
"""
import argparse
import json
import os

import numpy as np
from safetensors.numpy import save_file

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(ROOT, "web", "www", "pkg", "mock-lasa.safetensors"))
    ap.add_argument("--T", type=int, default=10)
    a = ap.parse_args()
    config = {"backbone": "mlp", "n_layers": 4, "affine_dim": 64, "block_depth": 2, "n_heads": 1,
              "use_plu": True, "act_window_size": a.T, "action_dim": 2, "vlm_dim": 64, "cond_dim": 64}
    encoder = {"state_dim": 2, "num_tasks": 30, "task_dim": 16, "hidden": [64],
               "state_mean": [0.0, 0.0], "state_std": [0.5, 0.5]}
    card = {"name": "mock-lasa", "notes": "metadata-only stand-in for the MOCK nina-web package",
            "data": {"dataset": "lasa", "action_to_state": 0.06253157980863847, "position_scale": 50.0},
            "training": "none", "metrics": {}}
    meta = {"nina.format": "1", "nina.config": json.dumps(config), "nina.encoder": json.dumps(encoder),
            "nina.model_card": json.dumps(card), "nina.source": "web/tools/make_mock_model.py"}
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    save_file({"mock.dummy": np.zeros(4, dtype=np.float32)}, a.out, metadata=meta)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
