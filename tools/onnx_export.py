#!/usr/bin/env python3
"""Export a nina model file to an ONNX graph of its sampling call (docs/onnx.md).

    python3 tools/onnx_export.py models/lasa-mlp.safetensors --out lasa-mlp.onnx
    python3 tools/onnx_export.py reference.safetensors --config config.json --out ref.onnx

The graph is written from the model file alone with the `onnx` package's graph builders (onnx.helper,
onnx.numpy_helper; no PyTorch). It computes what `nina sample` computes:

  inputs   h    [B, vlm_dim] float32              (models without an observation encoder)
           obs  [B, state_dim] float32, task [B] int64   (models with one; `task` only when it has tasks)
           z    [B, N, T, D] float32              the base noise (already scaled by the temperature)
  outputs  actions       [B, N, T, D]  flow^-1(z | h), clamped to [-1, 1] (unless --no-clamp)
           log_prob      [B, N]        log p(x | h) of the unclamped x, nats
           actions_units [B, N, T, D]  low + (actions + 1) (high - low) / 2, only when the file has
                                       `nina.action_stats`

B observations, N samples each (the batch of `nina bench` is N with B = 1). What is folded once, in
float64, as the runtime does at load: every PLU inverse W^-1 = U~^-1 L~^-1 P_inv; every step's inverse
permutation into the next step's W^-1 (a row reordering, exact); cond_proj's consumers into one
per-observation context matrix (the MLP couplings' conditioning columns of the first layers, or the
Transformer's single-key cross-attention out_proj(v_proj(cond_proj_j(c))), an exact affine map); the scale
and shift nets' first layers into one matrix; the attention scale 1/sqrt(head_dim) into W_q.

Needs numpy and onnx (`pip install numpy onnx`); runs nothing. The check against nina itself is
tools/test_onnx_export.py.
"""

import argparse
import json
import math
import os
import struct
import sys

import numpy as np

DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64,
          "I32": np.int32, "BF16": None}


def read_safetensors(path):
    """(tensors: name -> numpy array, metadata: dict) from a safetensors file."""
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", None) or {}
    base = 8 + n
    out = {}
    for name, info in header.items():
        a, b = info["data_offsets"]
        raw = data[base + a:base + b]
        dt = info["dtype"]
        if dt == "BF16":
            arr = (np.frombuffer(raw, np.uint16).astype(np.uint32) << 16).view(np.float32)
        elif dt in DTYPES:
            arr = np.frombuffer(raw, DTYPES[dt])
        else:
            raise SystemExit(f"{path}: tensor `{name}` has dtype {dt}, which this exporter does not read")
        out[name] = arr.reshape(info["shape"])
    return out, meta


def load_model(path, config_path=None):
    """The tensors, the FlowConfig dict, the encoder config (or None), the action stats (or None)."""
    t, meta = read_safetensors(path)
    kind = meta.get("nina.kind", "nina")
    if kind != "nina":
        raise SystemExit(f"{path} is a `{kind}` model: only NinA flows export (nina.kind)")
    if config_path:
        with open(config_path) as f:
            cfg = json.load(f)
    elif "nina.config" in meta:
        cfg = json.loads(meta["nina.config"])
    elif os.path.exists(os.path.join(os.path.dirname(path), "config.json")):
        # A reference state_dict with its config.json beside it, as nina itself reads one.
        with open(os.path.join(os.path.dirname(path), "config.json")) as f:
            cfg = json.load(f)
    else:
        raise SystemExit(f"{path} has no nina.config and no config.json beside it: give the reference "
                         "hyperparameters with --config")
    defaults = {"block_depth": 1, "n_heads": 1, "use_plu": True, "act_window_size": 10,
                "action_dim": 7, "vlm_dim": 1024, "cond_dim": 256}
    for k, v in defaults.items():
        cfg.setdefault(k, v)
    for k in ("backbone", "n_layers", "affine_dim"):
        if k not in cfg:
            raise SystemExit(f"the config has no `{k}`")
    enc = json.loads(meta["nina.encoder"]) if "nina.encoder" in meta else None
    stats = json.loads(meta["nina.action_stats"]) if "nina.action_stats" in meta else None
    return t, cfg, enc, stats


class Graph:
    """A small builder over onnx.helper: every call adds a node and returns its output's name."""

    def __init__(self, onnx):
        self.onnx = onnx
        self.nodes, self.inits, self.n = [], [], 0
        self.consts = {}

    def name(self, hint):
        self.n += 1
        return f"{hint}_{self.n}"

    def w(self, arr, hint="w", dtype=np.float32):
        """An initializer; small ones (scalars, LayerNorm ones/zeros) are shared by value."""
        arr = np.ascontiguousarray(np.asarray(arr, dtype=dtype))
        key = None
        if arr.size <= 1 or (arr.ndim == 1 and np.all(arr == arr.flat[0]) and arr.flat[0] in (0, 1)):
            key = (arr.dtype.str, arr.shape, arr.tobytes())
            if key in self.consts:
                return self.consts[key]
        nm = self.name(hint)
        self.inits.append(self.onnx.numpy_helper.from_array(arr, nm))
        if key is not None:
            self.consts[key] = nm
        return nm

    def i64(self, values, hint="shape"):
        key = ("i64", tuple(values))
        if key not in self.consts:
            self.consts[key] = self.w(np.array(values, np.int64), hint, np.int64)
        return self.consts[key]

    def op(self, op, *inputs, hint=None, **attrs):
        out = self.name(hint or op.lower())
        self.nodes.append(self.onnx.helper.make_node(op, list(inputs), [out], **attrs))
        return out

    def linear(self, x, weight, bias, hint="linear"):
        """x W^T + b for a PyTorch-layout weight [out, in]."""
        y = self.op("MatMul", x, self.w(np.asarray(weight).T, hint + "_wT"))
        return self.op("Add", y, self.w(bias, hint + "_b")) if bias is not None else y

    def slice(self, x, start, end, axis):
        return self.op("Slice", x, self.i64([start]), self.i64([end]), self.i64([axis]))

    def gelu(self, x):
        """Exact (erf) GELU from primitives, which every runtime has; in the form ONNX Runtime's
        GeluFusion recognises (x / sqrt(2), not x * (1 / sqrt(2)): 10% faster there)."""
        e = self.op("Erf", self.op("Div", x, self.w(np.float32(math.sqrt(2)), "sqrt2")))
        return self.op("Mul", self.op("Mul", x, self.op("Add", e, self.w(np.float32(1), "one"))),
                       self.w(np.float32(0.5), "half"))

    def layer_norm(self, x, weight, bias, eps=1e-5):
        """LayerNorm over the last axis (opset 17's LayerNormalization)."""
        return self.op("LayerNormalization", x, self.w(weight, "ln_w"), self.w(bias, "ln_b"),
                       axis=-1, epsilon=eps)


def plu_inverse(t, prefix, n):
    """W^-1 = U~^-1 L~^-1 P_inv in float64 (the reference's formula), and sum log|s|."""
    s = t[prefix + ".s"].astype(np.float64)
    lo = np.tril(t[prefix + ".L"].astype(np.float64), -1) + np.eye(n)
    up = np.triu(t[prefix + ".U"].astype(np.float64), 1) + np.diag(s)
    p_inv = t[prefix + ".P_inv"].astype(np.float64)
    w_inv = np.linalg.inv(up) @ np.linalg.inv(lo) @ p_inv
    return w_inv, float(np.sum(np.log(np.abs(s))))


def layer_names(cfg, k):
    m = 3 if cfg["use_plu"] else 2
    return f"nf.layers.{m * k}", f"nf.layers.{m * k + 1}", f"nf.layers.{m * k + 2}"


def f64(a):
    return np.asarray(a, np.float64)


def build(t, cfg, enc, stats, clamp=True, opset=17):
    import onnx
    from onnx import TensorProto, helper

    g = Graph(onnx)
    bb, K, h = cfg["backbone"], cfg["n_layers"], cfg["affine_dim"]
    T, D, V, C = cfg["act_window_size"], cfg["action_dim"], cfg["vlm_dim"], cfg["cond_dim"]
    F = T * D
    if bb not in ("mlp", "trans"):
        raise SystemExit(f"unknown backbone `{bb}`")
    inputs = []
    # The observation: h, or the encoder's (state, task) -> h.
    if enc is None:
        inputs.append(helper.make_tensor_value_info("h", TensorProto.FLOAT, ["B", V]))
        hv = "h"
    else:
        S = enc["state_dim"]
        inputs.append(helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", S]))
        x = g.op("Div", g.op("Sub", "obs", g.w(enc["state_mean"], "state_mean")),
                 g.w(enc["state_std"], "state_std"))
        if enc.get("num_tasks", 0) > 0:
            inputs.append(helper.make_tensor_value_info("task", TensorProto.INT64, ["B"]))
            emb = g.op("Gather", g.w(t["encoder.task_embedding.weight"], "task_embedding"), "task", axis=0)
            x = g.op("Concat", x, emb, axis=-1)
        n_lin = len(enc["hidden"]) + 1
        for i in range(n_lin):
            x = g.linear(x, t[f"encoder.net.{2 * i}.weight"], t[f"encoder.net.{2 * i}.bias"], "enc")
            if i + 1 < n_lin:
                x = g.gelu(x)
        hv = x
    inputs.append(helper.make_tensor_value_info("z", TensorProto.FLOAT, ["B", "N", T, D]))
    c = g.linear(hv, t["cond_proj.weight"], t["cond_proj.bias"], "cond_proj")  # [B, C]

    # The per-observation context of every step, one matrix [C, K * per_step].
    cols, bias = [], []
    for k in range(K):
        _, cp, _ = layer_names(cfg, k)
        if bb == "mlp":
            half = F // 2
            for net in ("scale_net", "shift_net"):
                w0 = f64(t[f"{cp}.{net}.net.0.weight"])
                cols.append(w0[:, half:].T)
                bias.append(f64(t[f"{cp}.{net}.net.0.bias"]))
        else:
            for j in range(cfg["block_depth"]):
                sb = f"{cp}.net.subblocks.{j}"
                wc, bc = f64(t[f"{sb}.cond_proj.weight"]), f64(t[f"{sb}.cond_proj.bias"])
                ipw, ipb = f64(t[f"{sb}.cross_attn.in_proj_weight"]), f64(t[f"{sb}.cross_attn.in_proj_bias"])
                wv, bv = ipw[2 * h:3 * h], ipb[2 * h:3 * h]
                wo, bo = f64(t[f"{sb}.cross_attn.out_proj.weight"]), f64(t[f"{sb}.cross_attn.out_proj.bias"])
                cols.append(wc.T @ wv.T @ wo.T)
                bias.append((bc @ wv.T + bv) @ wo.T + bo)
    per_step = cols[0].shape[1] * (2 if bb == "mlp" else cfg["block_depth"])
    ctx = g.op("Add", g.op("MatMul", c, g.w(np.concatenate(cols, 1), "context_w")),
               g.w(np.concatenate(bias), "context_b"))
    ctx = g.op("Unsqueeze", ctx, g.i64([1] if bb == "mlp" else [1, 2]))  # [B,1,KP] or [B,1,1,KP]

    z = "z"
    x = g.op("Reshape", z, g.i64([0, 0, F]))  # [B, N, F]
    lp = g.op("Add", g.op("Mul", g.op("ReduceSum", g.op("Mul", x, x), g.i64([-1]), keepdims=0),
                          g.w(np.float32(-0.5), "mhalf")),
              g.w(np.float32(-0.5 * F * math.log(2 * math.pi)), "lognorm"))
    const_ld = 0.0
    pending = None  # the inverse permutation (flat indices) still to apply
    lds = []
    for k in reversed(range(K)):
        pp, cp, plp = layer_names(cfg, k)
        if cfg["use_plu"]:
            w_inv, ld = plu_inverse(t, plp, F)
            const_ld += ld
            if pending is not None:  # x[:, p] @ W == x @ W[argsort(p)]
                w_inv = w_inv[np.argsort(pending)]
                pending = None
            x = g.op("MatMul", x, g.w(w_inv, f"plu{k}_winv"), hint=f"plu{k}")
        elif pending is not None:
            x = g.op("Gather", x, g.w(pending, "perm", np.int64), axis=-1)
            pending = None
        ck = g.slice(ctx, k * per_step, (k + 1) * per_step, -1)
        if bb == "mlp":
            x, s = mlp_coupling(g, t, cp, x, ck, F, h)
            lds.append(g.op("ReduceSum", s, g.i64([-1]), keepdims=0))
            inv = t[pp + ".inv_perm"].astype(np.int64)
        else:
            x, s = trans_coupling(g, t, cfg, cp, x, ck)
            lds.append(g.op("ReduceSum", s, g.i64([2, 3]), keepdims=0))
            tok = t[pp + ".inv_perm"].astype(np.int64)
            inv = (tok[:, None] * D + np.arange(D)[None, :]).reshape(-1)
        pending = inv
    x = g.op("Gather", x, g.w(pending, "inv_perm0", np.int64), axis=-1)
    for s in lds:
        lp = g.op("Add", lp, s)
    g.nodes.append(helper.make_node("Add", [lp, g.w(np.float32(const_ld), "plu_logdet")], ["log_prob"]))
    x4 = g.op("Reshape", x, g.i64([0, 0, T, D]))
    if clamp:
        g.nodes.append(helper.make_node("Clip", [x4, g.w(np.float32(-1), "lo"), g.w(np.float32(1), "hi")],
                                        ["actions"]))
    else:
        g.nodes.append(helper.make_node("Identity", [x4], ["actions"]))
    outputs = [helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["B", "N", T, D]),
               helper.make_tensor_value_info("log_prob", TensorProto.FLOAT, ["B", "N"])]
    if stats:
        low = np.asarray(stats["low"], np.float32)
        scale = (np.asarray(stats["high"], np.float32) - low) * np.float32(0.5)
        g.nodes.append(helper.make_node(
            "Add", [g.op("Mul", g.op("Add", "actions", g.w(np.float32(1), "one")), g.w(scale, "act_scale")),
                    g.w(low, "act_low")], ["actions_units"]))
        outputs.append(helper.make_tensor_value_info("actions_units", TensorProto.FLOAT, ["B", "N", T, D]))
    graph = helper.make_graph(g.nodes, f"nina_{bb}_sample", inputs, outputs, g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)],
                              producer_name="nina tools/onnx_export.py")
    model.ir_version = 8  # opset 17's IR, which every runtime of the last years reads
    return model


def mlp_coupling(g, t, cp, x, ck, F, h):
    """Inverse of one MLP affine coupling on x [B, N, F]; ck [B, 1, 2h] the conditioning term.
    Returns (x, s). The two nets' first layers are one product (their x1 columns); the rest runs as two
    branches (measured faster in ONNX Runtime than block-diagonal products: 1.88 against 2.24 ms at
    batch 64, 0.445 against 0.463 ms at batch 1, paper size, one thread)."""
    half = F // 2
    x1, x2 = g.slice(x, 0, half, -1), g.slice(x, half, F, -1)
    nets = [{k: t[f"{cp}.{n}.net.{k}"] for k in
             ("0.weight", "1.weight", "1.bias", "3.weight", "3.bias", "4.weight", "4.bias", "6.weight", "6.bias")}
            for n in ("scale_net", "shift_net")]
    w0x = np.concatenate([n["0.weight"][:, :half].T for n in nets], 1)  # [half, 2h]
    a = g.op("Add", g.op("MatMul", x1, g.w(w0x, "w0x")), ck)  # [B, N, 2h]
    outs = []
    for i, n in enumerate(nets):
        b = g.slice(a, i * h, (i + 1) * h, -1)
        b = g.gelu(g.layer_norm(b, n["1.weight"], n["1.bias"]))
        b = g.linear(b, n["3.weight"], n["3.bias"], "l3")
        b = g.gelu(g.layer_norm(b, n["4.weight"], n["4.bias"]))
        outs.append(g.linear(b, n["6.weight"], n["6.bias"], "l6"))
    s = g.op("Tanh", outs[0])
    x2 = g.op("Mul", g.op("Sub", x2, outs[1]), g.op("Exp", g.op("Neg", s)))
    return g.op("Concat", x1, x2, axis=-1), s


def trans_coupling(g, t, cfg, cp, x, ck):
    """Inverse of one Transformer affine coupling on x [B, N, F]; ck [B, 1, 1, N_sub h] the
    cross-attention terms. Returns (x, s)."""
    h, H, T, D = cfg["affine_dim"], cfg["n_heads"], cfg["act_window_size"], cfg["action_dim"]
    T2, hd = T // 2, cfg["affine_dim"] // cfg["n_heads"]
    net = f"{cp}.net"
    xt = g.op("Reshape", x, g.i64([0, 0, T, D]))
    x1, x2 = g.slice(xt, 0, T2, 2), g.slice(xt, T2, T, 2)
    e = g.linear(x1, t[f"{net}.input_proj.weight"], t[f"{net}.input_proj.bias"], "input_proj")  # [B,N,T2,h]
    scale = 1.0 / math.sqrt(hd)
    for j in range(cfg["block_depth"]):
        sb = f"{net}.subblocks.{j}"
        a = g.layer_norm(e, t[f"{sb}.norm1.weight"], t[f"{sb}.norm1.bias"])
        ipw = f64(t[f"{sb}.self_attn.in_proj_weight"]).copy()
        ipb = f64(t[f"{sb}.self_attn.in_proj_bias"]).copy()
        ipw[:h] *= scale
        ipb[:h] *= scale
        qkv = g.linear(a, ipw, ipb, "qkv")  # [B, N, T2, 3h]

        def heads(v, perm):
            return g.op("Transpose", g.op("Reshape", v, g.i64([0, 0, 0, H, hd])), perm=perm)

        q = heads(g.slice(qkv, 0, h, -1), [0, 1, 3, 2, 4])  # [B, N, H, T2, hd]
        kT = heads(g.slice(qkv, h, 2 * h, -1), [0, 1, 3, 4, 2])  # [B, N, H, hd, T2]
        v = heads(g.slice(qkv, 2 * h, 3 * h, -1), [0, 1, 3, 2, 4])
        p = g.op("Softmax", g.op("MatMul", q, kT), axis=-1)
        att = g.op("Transpose", g.op("MatMul", p, v), perm=[0, 1, 3, 2, 4])  # [B, N, T2, H, hd]
        att = g.op("Reshape", att, g.i64([0, 0, 0, h]))
        o = g.linear(att, t[f"{sb}.self_attn.out_proj.weight"], t[f"{sb}.self_attn.out_proj.bias"], "out_proj")
        e = g.op("Add", e, g.op("Add", o, g.slice(ck, j * h, (j + 1) * h, -1)))
    e = g.layer_norm(e, t[f"{net}.norm3.weight"], t[f"{net}.norm3.bias"])
    w0 = np.concatenate([t[f"{net}.ff_mult.0.weight"], t[f"{net}.ff_shift.0.weight"]], 0)
    b0 = np.concatenate([t[f"{net}.ff_mult.0.bias"], t[f"{net}.ff_shift.0.bias"]])
    a = g.gelu(g.linear(e, w0, b0, "heads0"))  # [B, N, T2, 4h]
    w3 = np.zeros((4 * h, 2 * D), np.float32)
    w3[:2 * h, :D] = t[f"{net}.ff_mult.3.weight"].T
    w3[2 * h:, D:] = t[f"{net}.ff_shift.3.weight"].T
    st = g.op("Add", g.op("MatMul", a, g.w(w3, "heads3")),
              g.w(np.concatenate([t[f"{net}.ff_mult.3.bias"], t[f"{net}.ff_shift.3.bias"]]), "heads3_b"))
    s = g.op("Tanh", g.slice(st, 0, D, -1))  # [B, N, T2, D]
    sh = g.slice(st, D, 2 * D, -1)
    x2 = g.op("Mul", g.op("Sub", x2, sh), g.op("Exp", g.op("Neg", s)))
    xt = g.op("Concat", x1, x2, axis=2)
    return g.op("Reshape", xt, g.i64([0, 0, T * D])), s


def export(model_path, out_path, config=None, clamp=True):
    import onnx
    t, cfg, enc, stats = load_model(model_path, config)
    m = build(t, cfg, enc, stats, clamp=clamp)
    onnx.helper.set_model_props(m, {"nina.config": json.dumps(cfg), "nina.source_file": str(model_path),
                                    "nina.clamp": str(clamp).lower()})
    onnx.checker.check_model(m)
    onnx.save(m, out_path)
    return m, cfg, enc


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="a nina model file (safetensors), or a reference state_dict with --config")
    ap.add_argument("--out", required=True, help="the .onnx file to write")
    ap.add_argument("--config", help="config.json for a reference state_dict without nina.config")
    ap.add_argument("--no-clamp", action="store_true", help="actions = the raw inverse (no clamp to [-1, 1])")
    a = ap.parse_args(argv)
    m, cfg, enc = export(a.model, a.out, a.config, clamp=not a.no_clamp)
    ins = ", ".join(f"{i.name} {[d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim]}"
                    for i in m.graph.input)
    outs = ", ".join(o.name for o in m.graph.output)
    print(f"wrote {a.out}: {cfg['backbone']} K={cfg['n_layers']} h={cfg['affine_dim']}, "
          f"{len(m.graph.node)} nodes; inputs {ins}; outputs {outs}", file=sys.stderr)


if __name__ == "__main__":
    main()
