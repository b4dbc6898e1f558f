#!/usr/bin/env python3
"""Tests for tools/export_lightning.py (no pytest; run: python3 tools/test_export_lightning.py).

Builds synthetic Lightning-style checkpoints with torch.save: a fake VLM (`vlm.*`, incl. a bf16 weight and
an int64 buffer), the NinA head's state_dict taken from the reference fixtures in tests/fixtures/nina/
(written by the reference PyTorch modules, so names, shapes, dtypes and layer order are the real ones),
an EMA list that differs from the raw weights, and hyper_parameters as FLOWERVLANF saves them. Then runs
the exporter as a command and checks tensor names, values, dtypes and metadata, plus the failure modes.
When the nina Python package is installed (`pip install ./python`), every exported file is also loaded with
`nina.load` and run end to end; the raw export must reproduce the fixture's reference outputs.
Needs: torch, safetensors (and numpy).
"""
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from collections import OrderedDict

import torch
from safetensors import safe_open
from safetensors.torch import load_file

try:
    import nina  # the Python package (python/); optional here
except ImportError:
    nina = None

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPORTER = os.path.join(ROOT, "tools", "export_lightning.py")
FIXTURES = os.path.join(ROOT, "tests", "fixtures", "nina")
CONFIG_KEYS = ("backbone", "n_layers", "affine_dim", "block_depth", "n_heads", "use_plu",
               "act_window_size", "action_dim", "vlm_dim", "cond_dim")


def natural_key(name):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def fixture(case):
    head = load_file(os.path.join(FIXTURES, case, "model.safetensors"))
    with open(os.path.join(FIXTURES, case, "config.json")) as f:
        cfg = json.load(f)
    return head, cfg


def make_checkpoint(head, hparams, seed=0, ema=True):
    """A dict shaped like a FLOWERVLANF Lightning checkpoint. Returns (ckpt, ema_by_name)."""
    g = torch.Generator().manual_seed(seed)
    sd = OrderedDict()
    # the VLM comes first in the module, as in FLOWERVLANF
    sd["vlm.vision_tower.proj.weight"] = torch.randn(16, 8, generator=g).to(torch.bfloat16)
    sd["vlm.language_model.model.encoder.layernorm.bias"] = torch.randn(8, generator=g)
    sd["vlm.language_model.model.encoder.embed_positions.position_ids"] = torch.arange(8)
    for k in sorted(head, key=natural_key):     # module order (cond_proj, nf.layers.0, 1, 2, ..., 10, ...)
        sd[k] = head[k].clone()
    ema_list = []
    for k, v in sd.items():
        if v.is_floating_point():
            ema_list.append((v.float() * 0.9 + 0.01 * torch.randn(v.shape, generator=g)).to(v.dtype))
        else:
            ema_list.append(v.clone())          # the EMA callback copies integer buffers
    callbacks = {
        "ModelCheckpoint{'monitor': None, 'mode': 'min', 'every_n_train_steps': 0}": {"best_model_score": None},
    }
    if ema:
        callbacks["EMA"] = {"cur_step": 1234, "ema_weights": ema_list}
    ckpt = {
        "epoch": 3, "global_step": 1234, "pytorch-lightning_version": "2.5.0",
        "state_dict": sd, "callbacks": callbacks, "optimizer_states": [], "lr_schedulers": [],
        "hyper_parameters": hparams,
    }
    return ckpt, dict(zip(sd.keys(), ema_list))


def run(args, expect_ok=True):
    p = subprocess.run([sys.executable, EXPORTER] + args, capture_output=True, text=True)
    if expect_ok and p.returncode != 0:
        raise AssertionError(f"exporter failed ({p.returncode}):\n{p.stdout}\n{p.stderr}")
    if not expect_ok and p.returncode == 0:
        raise AssertionError(f"exporter should have failed:\n{p.stdout}")
    return p


def check_output(path, head, expected_values, cfg, source_has):
    with safe_open(path, "pt") as f:
        meta = f.metadata()
        names = set(f.keys())
        got = {k: f.get_tensor(k) for k in names}
    assert names == set(head), f"names differ: extra {sorted(names - set(head))[:5]}, missing {sorted(set(head) - names)[:5]}"
    assert not any(k.startswith("vlm.") for k in names)
    for k, t in got.items():
        exp = expected_values[k]
        if head[k].is_floating_point():
            assert t.dtype == torch.float32, (k, t.dtype)
            assert torch.equal(t, exp.float()), f"{k}: values differ (max {(t - exp.float()).abs().max()})"
        else:
            assert t.dtype == torch.int64, (k, t.dtype)
            assert torch.equal(t, head[k]), k
    assert meta["nina.format"] == "1", meta
    got_cfg = json.loads(meta["nina.config"])
    assert got_cfg == {k: cfg[k] for k in CONFIG_KEYS}, (got_cfg, cfg)
    for s in source_has:
        assert s in meta["nina.source"], (s, meta["nina.source"])
    return meta


def check_with_nina(path, case, reference):
    """Loads an exported file with the nina package and runs it: with `reference` (the raw weights) the
    fixture's reference outputs must come out at the project's tolerances (samples and latents 1e-4
    relative to max(1, |x|), log p 1e-3); EMA exports must load with the fixture's config and give finite
    results of the right shapes. Returns the worst errors, or None."""
    import numpy as np
    from safetensors.numpy import load_file as load_np
    p = nina.load(path, backend="cpu")
    with open(os.path.join(FIXTURES, case, "config.json")) as f:
        cfg = json.load(f)
    assert {k: p.config[k] for k in CONFIG_KEYS} == {k: cfg[k] for k in CONFIG_KEYS}, (p.config, cfg)
    v = load_np(os.path.join(FIXTURES, case, "vectors.safetensors"))
    h, z, x = v["h"], v["z"], v["actions"]
    got = {"sample": p.sample_with_noise(h, z, clamp=False), "latent": p.latent(h, x), "log_prob": p.log_prob(h, x)}
    for k, a in got.items():
        assert a.shape == v[k].shape and a.dtype == np.float32 and np.all(np.isfinite(a)), (k, a.shape, a.dtype)
    if not reference:
        return None
    worst = {}
    for k, tol in (("sample", 1e-4), ("latent", 1e-4), ("log_prob", 1e-3)):
        want = v[k].astype(np.float64)
        err = np.abs(got[k] - want) / np.maximum(1.0, np.abs(want))
        worst[k] = float(err.max())
        assert worst[k] <= tol, f"{path}: {k} differs from the reference by {worst[k]:.2e} (> {tol:.0e})"
    return worst


def main():
    tmp = tempfile.mkdtemp(prefix="nina-export-test-")
    passed = []

    # ---- 1. MLP head, EMA weights, hyper_parameters under the reference's names (+ Hydra extras) ----
    head, cfg = fixture("mlp-small")
    hp = {k: cfg[k] for k in ("backbone", "n_layers", "affine_dim", "block_depth", "n_heads", "use_plu",
                              "act_window_size", "action_dim")}
    hp.update(dit_dim=cfg["vlm_dim"], vlm_path="microsoft/Florence-2-large", sampling_type="uniform",
              action_noise_mult=0.05, optimizer={"learning_rate": 2e-5, "betas": [0.9, 0.95]})
    ckpt, ema = make_checkpoint(head, hp, seed=1)
    ck = os.path.join(tmp, "mlp.ckpt")
    torch.save(ckpt, ck)
    out = os.path.join(tmp, "mlp-ema.safetensors")
    p = run([ck, "--out", out])
    assert any(not torch.equal(ema[k].float(), head[k].float()) for k in head if head[k].is_floating_point())
    check_output(out, head, ema, cfg, ["mlp.ckpt", "EMA", "cur_step 1234", "global_step 1234"])
    print(p.stdout.rstrip())
    passed.append("mlp-small: EMA weights exported, names/values/metadata")

    # ---- 2. the same with --no-ema: identical to the fixture file written by the reference ----
    out_raw = os.path.join(tmp, "mlp-raw.safetensors")
    run([ck, "--out", out_raw, "--no-ema"])
    check_output(out_raw, head, head, cfg, ["raw state_dict"])
    passed.append("mlp-small: --no-ema gives the raw weights bit for bit")

    # ---- 3. Transformer head, Hydra names act_seq_len / act_dim, no dit_dim (width from cond_proj) ----
    head_t, cfg_t = fixture("trans-small")
    hp_t = {"backbone": "trans", "n_layers": cfg_t["n_layers"], "affine_dim": cfg_t["affine_dim"],
            "block_depth": cfg_t["block_depth"], "use_plu": True,
            "act_seq_len": cfg_t["act_window_size"], "act_dim": cfg_t["action_dim"]}
    ckpt_t, ema_t = make_checkpoint(head_t, hp_t, seed=2)
    ck_t = os.path.join(tmp, "trans.ckpt")
    torch.save(ckpt_t, ck_t)
    out_t = os.path.join(tmp, "trans.safetensors")
    p = run([ck_t, "--out", out_t], expect_ok=False)      # n_heads is neither saved nor implied
    assert "n_heads" in p.stderr and "--n-heads" in p.stderr, p.stderr
    run([ck_t, "--out", out_t, "--n-heads", str(cfg_t["n_heads"])])
    check_output(out_t, head_t, ema_t, cfg_t, ["EMA"])
    passed.append("trans-small: Hydra aliases, n_heads required and taken from --n-heads")

    # ---- 4. non-LIBERO sizes (T=4, D=3, vlm 40, cond 24), if that fixture exists ----
    if os.path.isdir(os.path.join(FIXTURES, "trans-t4d3")):
        head_s, cfg_s = fixture("trans-t4d3")
        hp_s = {k: cfg_s[k] for k in ("backbone", "n_layers", "affine_dim", "block_depth", "n_heads", "use_plu",
                                      "act_window_size", "action_dim")}
        ckpt_s, ema_s = make_checkpoint(head_s, hp_s, seed=3)
        ck_s = os.path.join(tmp, "small.ckpt")
        torch.save(ckpt_s, ck_s)
        out_s = os.path.join(tmp, "small.safetensors")
        run([ck_s, "--out", out_s])
        check_output(out_s, head_s, ema_s, cfg_s, ["EMA"])
        passed.append("trans-t4d3: vlm_dim/cond_dim from cond_proj's shape")

    # ---- 5. corrupted EMA list: one entry short -> clear error, no output file ----
    bad, _ = make_checkpoint(head, hp, seed=1)
    bad["callbacks"]["EMA"]["ema_weights"] = bad["callbacks"]["EMA"]["ema_weights"][:-1]
    ck_bad = os.path.join(tmp, "bad-length.ckpt")
    torch.save(bad, ck_bad)
    out_bad = os.path.join(tmp, "bad.safetensors")
    p = run([ck_bad, "--out", out_bad], expect_ok=False)
    n = len(bad["state_dict"])
    assert f"EMA weight list has {n - 1} entries but the state_dict has {n} tensors" in p.stderr, p.stderr
    assert "--no-ema" in p.stderr and not os.path.exists(out_bad)
    print("corrupted case ->", p.stderr.strip().splitlines()[0])
    passed.append("EMA list of the wrong length is refused")

    # ---- 6. misaligned EMA list (two entries swapped) -> shape error naming the tensor ----
    bad2, _ = make_checkpoint(head, hp, seed=1)
    lst = bad2["callbacks"]["EMA"]["ema_weights"]
    i = next(j for j in range(3, len(lst) - 1) if lst[j].shape != lst[j + 1].shape)
    lst[i], lst[i + 1] = lst[i + 1], lst[i]
    ck_bad2 = os.path.join(tmp, "bad-order.ckpt")
    torch.save(bad2, ck_bad2)
    p = run([ck_bad2, "--out", out_bad], expect_ok=False)
    assert "not aligned" in p.stderr and list(bad2["state_dict"])[i] in p.stderr, p.stderr
    passed.append("misaligned EMA list is refused")

    # ---- 7. EMA copy of a permutation that differs -> refused ----
    bad3, _ = make_checkpoint(head, hp, seed=1)
    names = list(bad3["state_dict"])
    j = names.index("nf.layers.0.perm")
    bad3["callbacks"]["EMA"]["ema_weights"][j] = bad3["callbacks"]["EMA"]["ema_weights"][j].flip(0)
    ck_bad3 = os.path.join(tmp, "bad-perm.ckpt")
    torch.save(bad3, ck_bad3)
    p = run([ck_bad3, "--out", out_bad], expect_ok=False)
    assert "nf.layers.0.perm" in p.stderr, p.stderr
    passed.append("EMA permutation that differs from the raw one is refused")

    # ---- 8. no EMA state saved -> error that suggests --no-ema; --no-ema works ----
    noema, _ = make_checkpoint(head, hp, seed=1, ema=False)
    ck_noema = os.path.join(tmp, "noema.ckpt")
    torch.save(noema, ck_noema)
    p = run([ck_noema, "--out", out_bad], expect_ok=False)
    assert "no EMA callback state" in p.stderr and "--no-ema" in p.stderr, p.stderr
    run([ck_noema, "--out", out_raw, "--no-ema"])
    passed.append("missing EMA state is reported")

    # ---- 9. an override that contradicts the weights -> error; one that agrees is fine ----
    p = run([ck, "--out", out_bad, "--affine-dim", "99"], expect_ok=False)
    assert "affine_dim = 99 (from override) but the weights imply 16" in p.stderr, p.stderr
    p = run([ck, "--out", out_bad, "--act-window-size", "7"], expect_ok=False)
    assert "permutations have length 70" in p.stderr, p.stderr
    run([ck, "--out", out, "--n-heads", "8"])
    with safe_open(out, "pt") as f:
        assert json.loads(f.metadata()["nina.config"])["n_heads"] == 8
    passed.append("overrides are applied and checked against the weights")

    # ---- 10. a checkpoint that pickles more than tensors -> needs --allow-pickle ----
    hp_obj = dict(hp, optimizer=argparse.Namespace(learning_rate=2e-5))
    ckpt_obj, ema_obj = make_checkpoint(head, hp_obj, seed=1)
    ck_obj = os.path.join(tmp, "pickled.ckpt")
    torch.save(ckpt_obj, ck_obj)
    p = run([ck_obj, "--out", out_bad], expect_ok=False)
    assert "--allow-pickle" in p.stderr, p.stderr
    run([ck_obj, "--out", out, "--allow-pickle"])
    check_output(out, head, ema_obj, cfg, ["EMA"])
    passed.append("non-tensor pickles need --allow-pickle")

    # ---- 11. end to end through the nina Python package, when it is installed ----
    if nina is not None:
        w = check_with_nina(out_raw, "mlp-small", reference=True)
        print("nina.load of the raw export: worst errors", ", ".join(f"{k} {e:.1e}" for k, e in w.items()))
        check_with_nina(out_t, "trans-small", reference=False)
        out_ema = os.path.join(tmp, "mlp-ema-again.safetensors")      # (`out` was overwritten by the cases above)
        run([ck, "--out", out_ema])
        check_with_nina(out_ema, "mlp-small", reference=False)
        if os.path.isdir(os.path.join(FIXTURES, "trans-t4d3")):
            check_with_nina(out_s, "trans-t4d3", reference=False)
        passed.append("exported files run through nina.load (the raw export matches the reference outputs)")
    else:
        print("skip: the nina Python package is not installed (pip install ./python): no end-to-end check")

    for s in passed:
        print("ok  ", s)
    print(f"all {len(passed)} export tests passed")


if __name__ == "__main__":
    main()
