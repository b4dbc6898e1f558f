"""tools/onnx_export.py against nina itself and the reference fixtures (docs/onnx.md).

    .venv/bin/python -m pytest -q tools/test_onnx_export.py      # NINA=path/to/nina picks the binary

Each exported graph runs in ONNX Runtime (and tract, when its Python package is installed) on the exact
base noise `nina sample --json` wrote, and must give nina's chunks to 1e-4 and its log p to 1e-3
(relative to max(1, |log p|)); the reference fixtures' `sample` (PyTorch, float64) to 1e-4 relative to
max(1, |x|). Skips when onnx / onnxruntime or the nina binary are missing, unless CI is set (then it
fails, as tests/run.sh does for every prerequisite).
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)


def _need(what):
    if os.environ.get("CI"):
        pytest.fail(f"{what} (CI is set, so this is a failure, not a skip)", pytrace=False)
    pytest.skip(what, allow_module_level=True)


try:
    import onnx  # noqa: F401
    import onnxruntime as ort
except ImportError as e:  # pragma: no cover
    _need(f"onnx / onnxruntime not installed ({e}); pip install -r tools/requirements-onnx.txt")

import onnx_export as ox  # noqa: E402

try:
    import tract
except ImportError:  # tract is optional here
    tract = None

CASES = ["mlp-small", "mlp-noplu", "mlp-paper", "trans-small", "trans-mid", "trans-noplu", "mlp-t6d4",
         "trans-t4d3"]


def nina_bin():
    cands = [os.environ.get("NINA")]
    t = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    cands += [os.path.join(t, "release", "nina"), os.path.join(t, "debug", "nina")]
    for c in cands:
        if c and os.access(c, os.X_OK):
            return c
    _need("no nina binary (set NINA, or cargo build --release -p nina-cli)")


def session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def feeds(enc, obs, task, z):
    if enc is None:
        return {"h": np.asarray(obs, np.float32).reshape(1, -1), "z": z}
    f = {"obs": np.asarray(obs, np.float32).reshape(1, -1), "z": z}
    if enc.get("num_tasks", 0) > 0:
        f["task"] = np.array([task], np.int64)
    return f


@pytest.mark.parametrize("case", CASES)
def test_reference_fixture(case, tmp_path):
    """The reference's own inverse(z) (float64 PyTorch), unclamped, each row its own observation."""
    d = os.path.join(ROOT, "tests", "fixtures", "nina", case)
    out = str(tmp_path / f"{case}.onnx")
    ox.export(os.path.join(d, "model.safetensors"), out, os.path.join(d, "config.json"), clamp=False)
    v, _ = ox.read_safetensors(os.path.join(d, "vectors.safetensors"))
    actions, log_prob = session(out).run(
        None, {"h": v["h"].astype(np.float32), "z": v["z"].astype(np.float32)[:, None]})
    rel = np.abs(actions[:, 0] - v["sample"]) / np.maximum(1.0, np.abs(v["sample"]))
    assert rel.max() <= 1e-4, f"{case}: max relative diff {rel.max():.2e}"
    assert log_prob.shape == (v["h"].shape[0], 1)


def sample_json(nina, model, obs, task, n, seed, tmp_path, temperature=1.0):
    p = tmp_path / "sample.json"
    cmd = [nina, "sample", "--model", model, "--obs", ",".join(f"{x:.9g}" for x in obs), "--task",
           str(task), "--n", str(n), "--seed", str(seed), "--temperature", str(temperature),
           "--backend", "cpu", "--json", str(p)]
    subprocess.run(cmd, check=True, capture_output=True, cwd=ROOT)
    return json.loads(p.read_text())


def check_against_nina(graph, enc, j, runner="onnxruntime"):
    n, T, D = j["shape"]
    z = np.asarray(j["z"], np.float32).reshape(1, n, T, D)
    f = feeds(enc, j["obs"], j["task"], z)
    if runner == "onnxruntime":
        actions, log_prob = session(graph).run(["actions", "log_prob"], f)[:2]
    else:
        m = tract.onnx().load(graph)
        names = [m.input_name(i) for i in range(m.input_count())]
        for i, nm in enumerate(names):
            a = f[nm]
            m.set_input_fact(i, ",".join(map(str, a.shape)) + ("," if a.shape else "") +
                             ("i64" if a.dtype == np.int64 else "f32"))
        outs = m.into_model().into_runnable().run([f[nm] for nm in names])
        actions, log_prob = outs[0].to_numpy(), outs[1].to_numpy()
    da = np.abs(actions.reshape(-1) - np.asarray(j["expected"], np.float32)).max()
    lp = np.asarray(j["expected_log_prob"], np.float64)
    dl = (np.abs(log_prob.reshape(-1) - lp) / np.maximum(1.0, np.abs(lp))).max()
    return float(da), float(dl)


# (model, observation, task, samples, temperature): the shipped models and the paper-size presets.
SHIPPED = [
    ("models/lasa-mlp.safetensors", [0.5, -0.3], 13, 8, 1.0),
    ("models/mt10-mlp.safetensors", None, 3, 8, 0.5),
    ("tests/fixtures/nina/mlp-paper/model.safetensors", None, 0, 8, 1.0),
    ("models/lasa-transformer.safetensors", [0.5, -0.3], 13, 8, 1.0),
    ("models/mt10-transformer.safetensors", None, 7, 8, 0.75),
    ("nina-mlp", None, 0, 16, 1.0),
    ("nina-transformer", None, 0, 4, 1.0),
]


@pytest.mark.parametrize("model,obs,task,n,temp", SHIPPED, ids=[os.path.basename(s[0].replace("/model.safetensors", "")) for s in SHIPPED])
def test_against_nina(model, obs, task, n, temp, tmp_path):
    nina = nina_bin()
    path = model
    if not model.endswith(".safetensors"):  # a preset: nina writes it (seed 0, as nina bench)
        path = str(tmp_path / f"{model}.safetensors")
        subprocess.run([nina, "convert", "--model", model, "--output", path], check=True,
                       capture_output=True, cwd=ROOT)
    else:
        path = os.path.join(ROOT, model)
    graph = str(tmp_path / "g.onnx")
    _, cfg, enc = ox.export(path, graph)
    if obs is None:
        dim = enc["state_dim"] if enc else cfg["vlm_dim"]
        obs = np.random.default_rng(task).standard_normal(dim).astype(np.float32).tolist()
    j = sample_json(nina, path, obs, task, n, 11, tmp_path, temp)
    da, dl = check_against_nina(graph, enc, j)
    print(f"{model}: onnxruntime max |actions - nina| {da:.2e}, log p rel {dl:.2e}")
    assert da <= 1e-4 and dl <= 1e-3, f"{model}: actions {da:.2e}, log p {dl:.2e}"
    if tract is not None:
        da, dl = check_against_nina(graph, enc, j, runner="tract")
        print(f"{model}: tract max |actions - nina| {da:.2e}, log p rel {dl:.2e}")
        assert da <= 1e-4 and dl <= 1e-3, f"{model} (tract): actions {da:.2e}, log p {dl:.2e}"


def test_batch_of_observations(tmp_path):
    """B observations x N samples in one call equal B separate calls (the context broadcast)."""
    graph = str(tmp_path / "mt10.onnx")
    _, cfg, enc = ox.export(os.path.join(ROOT, "models/mt10-mlp.safetensors"), graph)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((3, enc["state_dim"])).astype(np.float32)
    task = np.array([0, 4, 9], np.int64)
    z = rng.standard_normal((3, 5, cfg["act_window_size"], cfg["action_dim"])).astype(np.float32)
    s = session(graph)
    a, lp = s.run(["actions", "log_prob"], {"obs": obs, "task": task, "z": z})
    for b in range(3):
        a1, lp1 = s.run(["actions", "log_prob"], {"obs": obs[b:b + 1], "task": task[b:b + 1], "z": z[b:b + 1]})
        assert np.abs(a[b] - a1[0]).max() <= 1e-6 and np.abs(lp[b] - lp1[0]).max() <= 1e-4


def test_action_stats(tmp_path):
    """`actions_units` = low + (actions + 1) (high - low) / 2 when the file has nina.action_stats."""
    t, cfg, enc, _ = ox.load_model(os.path.join(ROOT, "models/lasa-mlp.safetensors"))
    stats = {"low": [-2.0, 0.0], "high": [2.0, 10.0]}
    m = ox.build(t, cfg, enc, stats)
    graph = str(tmp_path / "stats.onnx")
    onnx.save(m, graph)
    z = np.random.default_rng(1).standard_normal((1, 4, 10, 2)).astype(np.float32)
    a, u = session(graph).run(["actions", "actions_units"],
                              {"obs": np.array([[0.5, -0.3]], np.float32), "task": np.array([13]), "z": z})
    want = np.array(stats["low"]) + (a + 1) * (np.array(stats["high"]) - np.array(stats["low"])) / 2
    assert np.abs(u - want).max() <= 1e-5
