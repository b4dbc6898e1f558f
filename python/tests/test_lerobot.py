"""nina.lerobot.NinaPolicy: LeRobot's action-queue semantics (one action per select_action from the current
chunk, a new chunk when the queue is empty, reset empties it), predict_action_chunk, the batch keys, the
action map, and array types in and out (numpy, `__array__` objects, torch when installed)."""
import os

import numpy as np
import pytest

import nina
from conftest import FIXTURES, MODELS
from nina.lerobot import NinaPolicy

LASA = os.path.join(MODELS, "lasa-mlp.safetensors")   # encoder: state_dim 2, 30 tasks; T = 10, D = 2
MT10 = os.path.join(MODELS, "mt10-mlp.safetensors")   # encoder: state_dim 39; action_stats


class Counting:
    """Wraps a nina.Policy and counts sample calls (what a new chunk costs)."""

    def __init__(self, p):
        self.p, self.calls = p, 0

    def sample(self, *a, **k):
        self.calls += 1
        return self.p.sample(*a, **k)

    def __getattr__(self, name):
        return getattr(self.p, name)


def batch(obs, task=13):
    return {"observation.state": np.asarray(obs, np.float32), "task_index": np.asarray(task)}


def test_queue_semantics():
    raw = nina.load(LASA, backend="cpu")
    p = Counting(raw)
    pol = NinaPolicy(p, n_action_steps=4)
    assert pol.config.chunk_size == 10 and pol.config.n_action_steps == 4
    b = batch([[0.5, -0.3]], [13])
    raw.reset(5)
    chunks = [raw.sample(obs=b["observation.state"], task=[13], n=1)[0][:, 0] for _ in range(3)]  # [1, T, D] each
    raw.reset(5)
    pol.reset()
    got = [pol.select_action(b) for _ in range(10)]
    assert p.calls == 3                                  # ceil(10 / 4) chunks
    for i, a in enumerate(got):
        assert a.shape == (1, 2) and a.dtype == np.float32
        np.testing.assert_array_equal(a, chunks[i // 4][:, i % 4])   # steps 0..3 of each chunk, in order
    # reset() empties the queue: the next call predicts a new chunk even mid-chunk.
    pol.reset()
    pol.select_action(b)
    assert p.calls == 4
    # predict_action_chunk leaves the queue alone.
    c = pol.predict_action_chunk(b)
    assert c.shape == (1, 10, 2) and p.calls == 5
    pol.select_action(b)
    assert p.calls == 5


def test_full_chunk_by_default_and_reset_seed():
    pol = NinaPolicy.from_pretrained(LASA, backend="cpu", seed=3)
    assert pol.n_action_steps == 10
    b = batch([0.5, -0.3])                               # one unbatched observation
    first = [pol.select_action(b) for _ in range(10)]
    assert all(a.shape == (2,) for a in first)
    pol.reset(seed=3)                                    # the same stream again: the same episode
    again = [pol.select_action(b) for _ in range(10)]
    np.testing.assert_array_equal(np.stack(first), np.stack(again))
    assert pol.predict_action_chunk(b).shape == (10, 2)


def test_batched_observations_and_tasks():
    pol = NinaPolicy.from_pretrained(LASA, backend="cpu", n_action_steps=2)
    obs = np.array([[0.5, -0.3], [0.1, 0.2], [-0.4, 0.0]], np.float32)
    a = pol.select_action({"observation.state": obs, "task_index": np.array([13, 2, 7])})
    assert a.shape == (3, 2)
    # No task key: the task given at construction, for every observation.
    pol2 = NinaPolicy.from_pretrained(LASA, backend="cpu", task=5, seed=0)
    pol3 = NinaPolicy.from_pretrained(LASA, backend="cpu", seed=0)
    np.testing.assert_array_equal(pol2.predict_action_chunk({"observation.state": obs}),
                                  pol3.predict_action_chunk({"observation.state": obs, "task_index": [5, 5, 5]}))
    # A batch of another size while actions are queued: refused until reset().
    with pytest.raises(ValueError, match="call reset"):
        pol.select_action({"observation.state": obs[:2], "task_index": np.array([13, 2])})
    pol.reset()
    assert pol.select_action({"observation.state": obs[:2], "task_index": np.array([13, 2])}).shape == (2, 2)


def test_keys_and_errors():
    pol = NinaPolicy.from_pretrained(LASA, backend="cpu", observation_key="state", task_key="task")
    assert pol.select_action({"state": [0.5, -0.3], "task": 13}).shape == (2,)
    with pytest.raises(KeyError, match="observation_key"):
        pol.select_action({"observation.state": [0.5, -0.3]})
    with pytest.raises(ValueError, match="n_action_steps"):
        NinaPolicy.from_pretrained(LASA, backend="cpu", n_action_steps=11)
    pol.reset()                                          # (queued actions are served without a model call)
    with pytest.raises(nina.InputError, match="out of range"):
        pol.select_action({"state": [0.5, -0.3], "task": 99})
    with pytest.raises(FileNotFoundError):
        NinaPolicy.from_pretrained(os.path.join(MODELS, "nope.safetensors"))


def test_embedding_models_and_folders(tmp_path):
    # A model without an encoder takes h under the observation key; a folder with model.safetensors loads.
    d = tmp_path / "pretrained"
    d.mkdir()
    src = os.path.join(FIXTURES, "mlp-small")
    for f in ("model.safetensors", "config.json"):
        (d / f).write_bytes(open(os.path.join(src, f), "rb").read())
    pol = NinaPolicy.from_pretrained(d, backend="cpu", n_action_steps=3)
    a = pol.select_action({"observation.state": np.zeros((2, 1024), np.float32)})
    assert a.shape == (2, 7)


def with_action_stats(tmp_path, low, high):
    """lasa-mlp with `nina.action_stats` in its metadata (as nina-train writes for tasks not in [-1, 1])."""
    import json
    import struct
    raw = open(LASA, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    header["__metadata__"]["nina.action_stats"] = json.dumps({"low": low, "high": high})
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    path = tmp_path / "stats.safetensors"
    path.write_bytes(struct.pack("<Q", len(h)) + h + raw[8 + n:])
    return str(path)


def test_action_stats_map(tmp_path):
    path = with_action_stats(tmp_path, [-2.0, 0.0], [2.0, 10.0])
    pol = NinaPolicy.from_pretrained(path, backend="cpu", seed=1)
    raw = NinaPolicy.from_pretrained(path, backend="cpu", seed=1, unnormalize=False)
    assert pol.policy.action_stats == {"low": [-2.0, 0.0], "high": [2.0, 10.0]}
    b = {"observation.state": np.array([[0.5, -0.3]], np.float32), "task_index": np.array([13])}
    a, r = pol.predict_action_chunk(b), raw.predict_action_chunk(b)
    assert a.dtype == np.float32
    np.testing.assert_allclose(a, np.array([-2.0, 0.0]) + (r + 1) * 0.5 * np.array([4.0, 10.0]), rtol=1e-6,
                               atol=1e-5)
    # log_prob takes actions in the same (task) units and maps them back.
    np.testing.assert_allclose(pol.log_prob({**b, "action": a}), raw.log_prob({**b, "action": r}), rtol=1e-4,
                               atol=1e-3)
    assert pol.log_prob({**b, "action": a}).shape == (1,)
    # Without stats (the shipped MT10 model acts in [-1, 1] already) actions are the flow's own.
    assert NinaPolicy.from_pretrained(MT10, backend="cpu").policy.action_stats is None


def test_units_map_is_the_runtime_s_and_exact(tmp_path):
    # Policy.to_task_units / to_flow_units: the runtime's one implementation (ActionStats), the same bits
    # as the f32 formula written out, any shape whose last axis is D, and errors that name the problem.
    p = nina.load(with_action_stats(tmp_path, [-2.0, 0.0], [2.0, 10.0]), backend="cpu")
    a = np.random.default_rng(0).uniform(-1, 1, (3, 8, 2)).astype(np.float32)
    low, scale = np.float32([-2.0, 0.0]), (np.float32([2.0, 10.0]) - np.float32([-2.0, 0.0])) * np.float32(0.5)
    task = p.to_task_units(a)
    assert task.dtype == np.float32 and task.shape == a.shape
    np.testing.assert_array_equal(task, low + (a + np.float32(1.0)) * scale)
    np.testing.assert_array_equal(p.to_flow_units(task), (task - low) / scale - np.float32(1.0))
    np.testing.assert_allclose(p.to_flow_units(task), a, atol=1e-6)
    with pytest.raises(ValueError, match="non-finite value nan at index 1|non-finite value NaN at index 1"):
        p.to_task_units(np.array([[0.0, np.nan]], np.float32))
    with pytest.raises(ValueError, match="leaves the f32 range"):
        p.to_task_units(np.array([[3e38, 0.0]], np.float32))
    with pytest.raises(ValueError, match="last axis of 2"):
        p.to_task_units(np.zeros((4, 3), np.float32))
    with pytest.raises(ValueError, match="has none"):
        nina.load(LASA, backend="cpu").to_task_units(a)
    bad = nina.load(with_action_stats(tmp_path, [0.0, 1.0], [1.0, 1.0]), backend="cpu")
    with pytest.raises(ValueError, match="dimension 1: high 1 is not above low 1"):
        bad.to_task_units(a)
    # The same map without a policy (a server client holds the stats from the metadata): the same bits.
    stats = p.action_stats
    np.testing.assert_array_equal(nina.to_task_units(stats, a), task)
    np.testing.assert_array_equal(nina.to_flow_units(stats, task), p.to_flow_units(task))
    with pytest.raises(ValueError, match="dimension 1: high 1 is not above low 1"):
        nina.to_task_units({"low": [0.0, 1.0], "high": [1.0, 1.0]}, a)
    with pytest.raises(ValueError, match="action_stats.high"):
        nina.to_task_units({"low": [0.0, 1.0]}, a)


def test_array_like_inputs():
    class Tensorish:
        def __init__(self, a):
            self.a = np.asarray(a)

        @property
        def shape(self):
            return self.a.shape

        def __array__(self, dtype=None, copy=None):
            return self.a if dtype is None else self.a.astype(dtype)

    pol = NinaPolicy.from_pretrained(LASA, backend="cpu", n_action_steps=2, seed=0)
    ref = NinaPolicy.from_pretrained(LASA, backend="cpu", n_action_steps=2, seed=0)
    for _ in range(3):
        np.testing.assert_array_equal(
            pol.select_action({"observation.state": Tensorish([[0.5, -0.3]]), "task_index": Tensorish([13])}),
            ref.select_action(batch([[0.5, -0.3]], [13])))


def test_torch_in_torch_out():
    torch = pytest.importorskip("torch")
    pol = NinaPolicy.from_pretrained(LASA, backend="cpu", seed=0)
    a = pol.select_action({"observation.state": torch.tensor([[0.5, -0.3]]), "task_index": torch.tensor([13])})
    assert isinstance(a, torch.Tensor) and a.shape == (1, 2) and a.dtype == torch.float32
    c = pol.predict_action_chunk({"observation.state": torch.tensor([[0.5, -0.3]]), "task_index": torch.tensor([13])})
    assert isinstance(c, torch.Tensor) and tuple(c.shape) == (1, 10, 2)
