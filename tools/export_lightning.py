#!/usr/bin/env python3
"""Export the NinA action head of a PyTorch Lightning checkpoint (`.ckpt`) into our model format.

The output is one safetensors file in format `nina/1` (docs/formats.md): the reference's own state_dict
names `cond_proj.*` and `nf.layers.*` (everything else in the checkpoint, i.e. the `vlm.*` encoder, is
dropped), floats as f32, `perm`/`inv_perm` as i64, and the metadata `nina.format`, `nina.config` (the head's
hyperparameters as JSON) and `nina.source`.

Weights. By default the EMA weights are exported, because the reference evaluates with them
(`evaluate_ema_weights_instead: True`). The EMA callback stores them in the checkpoint as a plain list,
`ckpt["callbacks"][<key>]["ema_weights"]`, in the order of the module's `state_dict().values()` (parameters
and buffers interleaved, VLM included), so the list is zipped with the key order of `ckpt["state_dict"]`,
the same pairing the callback itself uses when it swaps the weights in. The callback entry is found by name
(a key containing "EMA", e.g. Lightning's default state key `EMA`); `--ema-key` picks one explicitly. The
list length and every shape must match, otherwise the export fails: a misaligned list would silently
produce a wrong model. Integer tensors (the permutations) are copied verbatim by the callback and must
equal the raw ones. `--no-ema` exports the raw `ckpt["state_dict"]` instead.

Hyperparameters come from `ckpt["hyper_parameters"]` (the `FLOWERVLANF.__init__` arguments saved by
`save_hyperparameters()`): `backbone`, `n_layers`, `affine_dim`, `block_depth`, `n_heads`, `use_plu`,
`act_window_size` (or the Hydra name `act_seq_len`), `action_dim` (or `act_dim`); `vlm_dim` is the input
width of `cond_proj.weight` (the reference builds it as Linear(dit_dim, 256)), `cond_dim` its output width.
Every value can be overridden (`--n-heads 16`, ...). Whatever the weights themselves determine (backbone,
K, h, N, PLU, T, D, widths) is checked against the final config; a disagreement is an error.

Loading. The checkpoint is first opened with `torch.load(weights_only=True)`. Hydra/Lightning checkpoints
often pickle other objects (OmegaConf configs, ...), which that refuses; `--allow-pickle` then loads it
with full unpickling, which can run arbitrary code: use it only on checkpoints you trust (the packages the
pickle refers to, e.g. omegaconf, must be installed).

Usage:
    python3 tools/export_lightning.py run/last.ckpt --out models/nina-mlp.safetensors
    python3 tools/export_lightning.py run/last.ckpt --no-ema --n-heads 16 --allow-pickle
"""
import argparse
import json
import os
import re
import sys

KEEP_PREFIXES = ("cond_proj.", "nf.")
FORMAT_VERSION = "1"
CONFIG_KEYS = ("backbone", "n_layers", "affine_dim", "block_depth", "n_heads", "use_plu",
               "act_window_size", "action_dim", "vlm_dim", "cond_dim")
# our name -> names it may have in ckpt["hyper_parameters"] (first found wins)
HPARAM_ALIASES = {
    "backbone": ("backbone",),
    "n_layers": ("n_layers",),
    "affine_dim": ("affine_dim",),
    "block_depth": ("block_depth",),
    "n_heads": ("n_heads",),
    "use_plu": ("use_plu",),
    "act_window_size": ("act_window_size", "act_seq_len"),
    "action_dim": ("action_dim", "act_dim"),
    "vlm_dim": ("vlm_dim", "dit_dim"),
    "cond_dim": ("cond_dim",),
}


class ExportError(Exception):
    pass


# --------------------------------------------------------------------------- loading

def load_checkpoint(path, allow_pickle):
    import torch
    if not os.path.isfile(path):
        raise ExportError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError for non-allowlisted globals, and friends
        if not allow_pickle:
            raise ExportError(
                f"torch.load(weights_only=True) refused {path}: {str(e).splitlines()[0]}\n"
                "  The checkpoint pickles more than tensors (typical for Hydra/Lightning runs). If you trust "
                "it, rerun with --allow-pickle (full unpickling; the packages it refers to must be "
                "installed).") from None
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise ExportError(f"could not load {path}: {type(e).__name__}: {e}") from None


def find_ema_entry(ckpt, ema_key=None):
    """Returns (key, entry) of the EMA callback state in ckpt['callbacks']."""
    callbacks = ckpt.get("callbacks")
    if not isinstance(callbacks, dict) or not callbacks:
        raise ExportError("the checkpoint has no `callbacks` state, so no EMA weights; "
                          "use --no-ema to export the raw state_dict")
    if ema_key is not None:
        if ema_key not in callbacks:
            raise ExportError(f"--ema-key {ema_key!r} is not among the callback states: "
                              f"{sorted(map(str, callbacks))}")
        key = ema_key
    else:
        named = [k for k in callbacks if "ema" in str(k).lower()]
        with_weights = [k for k in named if isinstance(callbacks[k], dict) and "ema_weights" in callbacks[k]]
        if not named:
            raise ExportError(f"no EMA callback state in the checkpoint (callback states: "
                              f"{sorted(map(str, callbacks))}); use --no-ema or --ema-key")
        if len(with_weights) > 1:
            raise ExportError(f"several EMA callback states hold weights: {with_weights}; pick one with --ema-key")
        key = with_weights[0] if with_weights else named[0]
    entry = callbacks[key]
    if not isinstance(entry, dict) or entry.get("ema_weights") is None:
        raise ExportError(
            f"callback state {key!r} holds no `ema_weights` (keys: {sorted(entry) if isinstance(entry, dict) else type(entry).__name__}); "
            "the EMA callback only saves them with save_ema_weights_in_callback_state=True. Use --no-ema "
            "to export the raw state_dict")
    return key, entry


def zip_ema(state_dict, ema_weights, key):
    """Pairs the EMA list with the state_dict's key order; checks length, shapes, integer buffers."""
    import torch
    if isinstance(ema_weights, dict):
        raise ExportError(f"ckpt['callbacks'][{key!r}]['ema_weights'] is a dict, expected a list in "
                          "state_dict order")
    ema = list(ema_weights)
    names = list(state_dict.keys())
    if len(ema) != len(names):
        raise ExportError(
            f"EMA weight list has {len(ema)} entries but the state_dict has {len(names)} tensors; "
            "they must be the same length (the list is in state_dict order). The checkpoint's EMA "
            "state is corrupt or belongs to another model; use --no-ema to export the raw weights")
    out = {}
    for i, (name, e) in enumerate(zip(names, ema)):
        raw = state_dict[name]
        if not torch.is_tensor(e):
            raise ExportError(f"EMA entry {i} (for {name}) is a {type(e).__name__}, not a tensor")
        if tuple(e.shape) != tuple(raw.shape):
            raise ExportError(
                f"EMA entry {i} has shape {list(e.shape)} but state_dict entry {i} `{name}` has shape "
                f"{list(raw.shape)}: the EMA list is not aligned with the state_dict")
        out[name] = e
    for name in names:
        raw, e = state_dict[name], out[name]
        if not raw.is_floating_point() and name.startswith(KEEP_PREFIXES):
            if e.dtype != raw.dtype or not torch.equal(e, raw):
                raise ExportError(f"EMA copy of the integer tensor `{name}` differs from the raw one "
                                  "(the EMA callback copies integer buffers verbatim): misaligned EMA list")
    return out


# --------------------------------------------------------------------------- config

def natural_key(name):
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name)]


def infer_from_weights(head):
    """What the tensors themselves say about the config (None where they cannot say)."""
    inf = {}
    if "cond_proj.weight" not in head:
        raise ExportError("no `cond_proj.weight` in the checkpoint: not a NinA (FLOWERVLANF) checkpoint?")
    w = head["cond_proj.weight"]
    if w.dim() != 2:
        raise ExportError(f"cond_proj.weight has shape {list(w.shape)}, expected 2-D")
    inf["cond_dim"], inf["vlm_dim"] = int(w.shape[0]), int(w.shape[1])
    idx = {}
    for k in head:
        m = re.match(r"nf\.layers\.(\d+)\.(.*)$", k)
        if m:
            idx.setdefault(int(m.group(1)), set()).add(m.group(2))
    if not idx:
        raise ExportError("no `nf.layers.*` tensors in the checkpoint: not a NinA (FLOWERVLANF) checkpoint?")
    n_mod = max(idx) + 1
    if sorted(idx) != list(range(n_mod)):
        raise ExportError(f"nf.layers indices are not contiguous: {sorted(idx)}")
    has_plu = any("P_inv" in s for s in idx.values())
    mps = 3 if has_plu else 2
    if n_mod % mps:
        raise ExportError(f"{n_mod} flow modules is not a multiple of {mps}")
    inf["use_plu"] = has_plu
    inf["n_layers"] = n_mod // mps
    c1 = idx[1]
    perm_len = int(head["nf.layers.0.perm"].shape[0])
    if any(s.startswith("scale_net.") for s in c1):
        inf["backbone"] = "mlp"
        inf["affine_dim"] = int(head["nf.layers.1.scale_net.net.0.weight"].shape[0])
        inf["_flat_dim"] = perm_len
    elif any(s.startswith("net.input_proj.") for s in c1):
        inf["backbone"] = "trans"
        pw = head["nf.layers.1.net.input_proj.weight"]
        inf["affine_dim"], inf["action_dim"] = int(pw.shape[0]), int(pw.shape[1])
        inf["act_window_size"] = perm_len
        subs = {int(m.group(1)) for s in c1 for m in [re.match(r"net\.subblocks\.(\d+)\.", s)] if m}
        inf["block_depth"] = len(subs)
    else:
        raise ExportError(f"unrecognised coupling layer nf.layers.1 (tensors: {sorted(c1)[:6]} ...)")
    return inf


def find_hparams(ckpt):
    hp = ckpt.get("hyper_parameters", ckpt.get("hparams"))
    if hp is None:
        return {}
    try:
        hp = dict(hp)
    except Exception:
        raise ExportError(f"ckpt['hyper_parameters'] is a {type(hp).__name__}, not a mapping") from None
    # some setups nest the model's arguments (e.g. {'model': {...}})
    if "n_layers" not in hp and isinstance(hp.get("model"), dict):
        hp = dict(hp["model"])
    return hp


def resolve_config(hp, inferred, overrides):
    cfg, origin = {}, {}
    for key in CONFIG_KEYS:
        if overrides.get(key) is not None:
            cfg[key], origin[key] = overrides[key], "override"
            continue
        for alias in HPARAM_ALIASES[key]:
            if hp.get(alias) is not None:
                cfg[key], origin[key] = hp[alias], f"hyper_parameters[{alias!r}]"
                break
        else:
            if key in inferred:
                cfg[key], origin[key] = inferred[key], "weights"
    # every value the weights imply is checked below (vlm_dim = dit_dim must be cond_proj's input width)
    backbone = cfg.get("backbone")
    if backbone is None:
        raise ExportError("backbone unknown")
    if backbone == "transformer":
        cfg["backbone"] = backbone = "trans"
    if backbone not in ("mlp", "trans"):
        raise ExportError(f"backbone {backbone!r} is not supported (expected 'mlp' or 'trans')")
    if backbone == "mlp":  # unused by the MLP coupling; keep what the run had, else 1
        cfg.setdefault("block_depth", 1)
        cfg.setdefault("n_heads", 1)
    missing = [k for k in CONFIG_KEYS if cfg.get(k) is None]
    if missing:
        flags = " ".join(f"--{k.replace('_', '-')} N" for k in missing)
        raise ExportError(f"hyperparameters not found in the checkpoint and not implied by the weights: "
                          f"{', '.join(missing)}; give them with {flags}")
    try:
        for k in CONFIG_KEYS:
            if k == "backbone":
                continue
            cfg[k] = bool(cfg[k]) if k == "use_plu" else int(cfg[k])
    except (TypeError, ValueError) as e:
        raise ExportError(f"bad hyperparameter value: {e}") from None
    cfg["backbone"] = str(cfg["backbone"])

    problems = []
    for k, v in inferred.items():
        if k.startswith("_"):
            continue
        if cfg[k] != v:
            problems.append(f"{k} = {cfg[k]!r} (from {origin[k]}) but the weights imply {v!r}")
    if "_flat_dim" in inferred and cfg["act_window_size"] * cfg["action_dim"] != inferred["_flat_dim"]:
        problems.append(f"act_window_size * action_dim = {cfg['act_window_size']} * {cfg['action_dim']} "
                        f"but the permutations have length {inferred['_flat_dim']}")
    if backbone == "trans" and cfg["affine_dim"] % cfg["n_heads"]:
        problems.append(f"affine_dim {cfg['affine_dim']} is not divisible by n_heads {cfg['n_heads']}")
    if problems:
        raise ExportError("the config does not match the weights:\n  " + "\n  ".join(problems))
    return {k: cfg[k] for k in CONFIG_KEYS}, origin


# --------------------------------------------------------------------------- main

def export(args):
    import torch
    from safetensors.torch import save_file

    ckpt = load_checkpoint(args.checkpoint, args.allow_pickle)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise ExportError("not a Lightning checkpoint: no `state_dict` entry "
                          f"(top-level keys: {sorted(ckpt)[:10] if isinstance(ckpt, dict) else type(ckpt).__name__})")
    state_dict = ckpt["state_dict"]
    if args.no_ema:
        weights, which = state_dict, "raw state_dict (--no-ema)"
    else:
        key, entry = find_ema_entry(ckpt, args.ema_key)
        weights = zip_ema(state_dict, entry["ema_weights"], key)
        which = f"EMA weights (callback state {key!r}, cur_step {entry.get('cur_step')})"

    names = sorted((k for k in weights if k.startswith(KEEP_PREFIXES)), key=natural_key)
    dropped = len(weights) - len(names)
    head = {}
    for k in names:
        t = weights[k].detach().to("cpu")
        if t.is_floating_point():
            t = t.to(torch.float32)
        elif t.dtype != torch.int64:
            raise ExportError(f"`{k}` has dtype {t.dtype}; only floats and int64 are expected")
        head[k] = t.clone().contiguous()

    inferred = infer_from_weights(head)
    overrides = {k: getattr(args, k) for k in CONFIG_KEYS}
    cfg, origin = resolve_config(find_hparams(ckpt), inferred, overrides)

    source = args.source or (
        f"exported by tools/export_lightning.py from {os.path.basename(args.checkpoint)}: {which}"
        + (f", epoch {ckpt['epoch']}" if "epoch" in ckpt else "")
        + (f", global_step {ckpt['global_step']}" if "global_step" in ckpt else ""))
    metadata = {"nina.format": FORMAT_VERSION, "nina.config": json.dumps(cfg), "nina.source": source}

    out = args.out or os.path.splitext(args.checkpoint)[0] + ".safetensors"
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    save_file(head, out, metadata=metadata)

    n_float = sum(t.numel() for t in head.values() if t.is_floating_point())
    print(f"checkpoint : {args.checkpoint}")
    print(f"weights    : {which}")
    print(f"kept       : {len(head)} tensors ({n_float:,} float values), dropped {dropped} (vlm.* and others)")
    print("config     : " + ", ".join(f"{k}={cfg[k]}" for k in CONFIG_KEYS))
    print("  from     : " + ", ".join(f"{k}: {origin.get(k, 'weights')}" for k in CONFIG_KEYS))
    print(f"wrote      : {out} ({os.path.getsize(out) / 1e6:.2f} MB)")
    return out


def build_parser():
    p = argparse.ArgumentParser(description="Export a NinA Lightning checkpoint into a nina/1 safetensors model.")
    p.add_argument("checkpoint", help="the Lightning .ckpt file")
    p.add_argument("--out", help="output .safetensors (default: the checkpoint's name with .safetensors)")
    p.add_argument("--no-ema", action="store_true", help="export the raw state_dict instead of the EMA weights")
    p.add_argument("--ema-key", help="the callback state key holding the EMA weights (default: found by name)")
    p.add_argument("--allow-pickle", action="store_true",
                   help="if weights_only loading fails, unpickle fully (trusted checkpoints only)")
    p.add_argument("--source", help="text for the nina.source metadata (default: checkpoint name and weights used)")
    g = p.add_argument_group("config overrides (default: ckpt['hyper_parameters'], then the weights)")
    g.add_argument("--backbone", choices=["mlp", "trans"])
    for k in ("n_layers", "affine_dim", "block_depth", "n_heads", "act_window_size", "action_dim",
              "vlm_dim", "cond_dim"):
        g.add_argument("--" + k.replace("_", "-"), dest=k, type=int)
    g.add_argument("--use-plu", dest="use_plu", action="store_true", default=None)
    g.add_argument("--no-plu", dest="use_plu", action="store_false")
    return p


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        export(args)
    except ExportError as e:
        print(f"export_lightning: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
