"""Shapes and dtypes of every call, the noise rules (seed, stream, reset), the clamp, zero-copy inputs and
results, the properties, and agreement with the `nina` CLI on the same request."""
import json
import os
import subprocess
import tempfile

import numpy as np
import pytest

import nina
from conftest import MODELS, ROOT, fixture, nina_cli

T, D, V = 10, 7, 1024  # mlp-small


def test_sample_shapes(small):
    p, v = small
    h = v["h"]                                           # [4, 1024]
    a, lp = p.sample(h, n=3, seed=1)
    assert a.shape == (4, 3, T, D) and lp.shape == (4, 3)
    assert a.dtype == np.float32 and lp.dtype == np.float32
    a1, lp1 = p.sample(h[0], n=3, seed=1)                # 1-D: no batch axis
    assert a1.shape == (3, T, D) and lp1.shape == (3,)
    a2, lp2 = p.sample(h[0], seed=1)                     # n = 1 keeps its axis
    assert a2.shape == (1, T, D) and lp2.shape == (1,)
    assert a.flags.c_contiguous and a.flags.writeable


def test_sample_with_noise_shapes(small):
    p, v = small
    h, z = v["h"], v["z"]                                # z: [4, T, D]
    assert p.sample_with_noise(h, z).shape == (4, T, D)
    z4 = np.stack([z, -z], axis=1)                       # [4, 2, T, D]
    x4 = p.sample_with_noise(h, z4, clamp=False)
    assert x4.shape == (4, 2, T, D) and x4.dtype == np.float32
    x1 = p.sample_with_noise(h[0], z4[0], clamp=False)   # one observation: [n, T, D]
    assert x1.shape == (2, T, D)
    np.testing.assert_array_equal(x1, x4[0])
    x0 = p.sample_with_noise(h[0], z[0], clamp=False)    # one observation, n = 1: [T, D]
    assert x0.shape == (T, D)
    np.testing.assert_array_equal(x0, x4[0, 0])
    x, lp = p.sample_with_noise(h, z4, clamp=False, return_log_prob=True)
    assert lp.shape == (4, 2) and lp.dtype == np.float32
    np.testing.assert_allclose(p.log_prob(h, x), lp, rtol=1e-4, atol=1e-3)


def test_log_prob_and_latent_shapes(small):
    p, v = small
    h, x = v["h"], v["actions"]
    assert p.log_prob(h, x).shape == (4,)
    x4 = np.stack([x, x * 0.5], axis=1)
    assert p.log_prob(h, x4).shape == (4, 2)
    assert p.log_prob(h[1], x4[1]).shape == (2,)
    assert p.log_prob(h[1], x[1]).shape == ()
    assert p.latent(h, x).shape == (4, T, D)
    assert p.latent(h, x4).shape == (4, 2, T, D)
    assert p.latent(h[2], x[2]).shape == (T, D)
    np.testing.assert_array_equal(p.latent(h[2], x[2]), p.latent(h, x)[2])
    for r in (p.log_prob(h, x), p.latent(h, x)):
        assert r.dtype == np.float32
    # latent inverts the sample: z -> x -> z.
    z = v["z"]
    np.testing.assert_allclose(p.latent(h, p.sample_with_noise(h, z, clamp=False)), z, atol=2e-4)


def test_encoder_model(lasa):
    a, lp = lasa.sample(obs=[0.5, -0.3], task=13, n=4, seed=7)
    assert a.shape == (4, 10, 2) and lp.shape == (4,)
    b, lpb = lasa.sample(obs=np.array([[0.5, -0.3], [0.1, 0.2]]), task=[13, 3], n=4, seed=7)
    assert b.shape == (2, 4, 10, 2) and lpb.shape == (2, 4)
    np.testing.assert_array_equal(b[0], a)               # seeded noise: observation 0 draws the same z
    c, _ = lasa.sample(obs=np.array([[0.5, -0.3], [0.5, -0.3]], np.float32), task=13, n=4, seed=7)
    np.testing.assert_array_equal(c[0], a)               # one int task for every observation
    x = lasa.sample_with_noise(obs=[0.5, -0.3], task=13, z=np.zeros((10, 2), np.float32))
    assert x.shape == (10, 2)
    assert lasa.log_prob(actions=a, obs=[0.5, -0.3], task=13).shape == (4,)
    np.testing.assert_allclose(lasa.log_prob(actions=a, obs=[0.5, -0.3], task=13), lp, rtol=1e-4, atol=1e-3)
    assert lasa.latent(actions=a, obs=[0.5, -0.3], task=13).shape == (4, 10, 2)


def test_seed_stream_and_reset(small):
    p, v = small
    h = v["h"][0]
    assert np.array_equal(p.sample(h, n=2, seed=5)[0], p.sample(h, n=2, seed=5)[0])
    assert not np.array_equal(p.sample(h, n=2, seed=5)[0], p.sample(h, n=2, seed=6)[0])
    p.reset(11)
    s1 = p.sample(h, n=2)[0]
    s2 = p.sample(h, n=2)[0]
    assert not np.array_equal(s1, s2)                    # the stream moves on
    p.reset(11)
    assert np.array_equal(p.sample(h, n=2)[0], s1)       # reset restarts it
    p.reset(11)
    p.sample(h, n=2, seed=99)                            # a seeded call leaves the stream alone
    assert np.array_equal(p.sample(h, n=2)[0], s1)
    p.reset(11)
    try:
        p.sample(h, n=2, temperature=-1.0)               # a refused call leaves it alone too
    except ValueError:
        pass
    assert np.array_equal(p.sample(h, n=2)[0], s1)


def test_noise_is_the_draw_a_seeded_sample_makes(small):
    p, v = small
    h = v["h"][:3]
    for t in (1.0, 0.5):
        z = p.noise(7, n=2, rows=3, temperature=t)
        assert z.shape == (3, 2, 10, 7) and z.dtype == np.float32
        a, lp = p.sample(h, n=2, seed=7, temperature=t)
        b, lp2 = p.sample_with_noise(h, z, return_log_prob=True)
        assert np.array_equal(a, b) and np.array_equal(lp, lp2)     # the same bytes, log p included
    assert p.noise(7, n=2).shape == (2, 10, 7)                       # rows=None: one 1-D observation
    assert np.array_equal(p.noise(7, n=2), p.noise(7, n=2, rows=1)[0])
    # Three seeded requests merged into one call on their own noise: each gets its chunks alone.
    merged = p.sample_with_noise(h, np.stack([p.noise(s, n=2) for s in (1, 2, 3)]))
    for i, s in enumerate((1, 2, 3)):
        np.testing.assert_allclose(merged[i], p.sample(h[i], n=2, seed=s)[0], rtol=0, atol=1e-6)
    with pytest.raises(nina.InputError, match="temperature"):
        p.noise(7, temperature=-1.0)
    with pytest.raises(nina.InputError, match="at least 1"):
        p.noise(7, n=0)
    with pytest.raises(nina.InputError, match="limit"):
        p.noise(7, n=4096, rows=4096)                                 # past the rows limit, before allocating


def test_temperature_and_clamp(small):
    p, v = small
    h, z = v["h"], v["z"]
    a, _ = p.sample(h, n=8, seed=3)
    assert np.abs(a).max() <= 1.0
    raw, _ = p.sample(h, n=8, seed=3, clamp=False)
    assert np.abs(raw).max() > 1.0                       # random flows leave [-1, 1]
    np.testing.assert_array_equal(np.clip(raw, -1, 1), a)
    np.testing.assert_array_equal(p.sample_with_noise(h, z), np.clip(p.sample_with_noise(h, z, clamp=False), -1, 1))
    # temperature 0: the mode of the base distribution, the flow's image of z = 0.
    t0, _ = p.sample(h, n=2, seed=1, temperature=0.0, clamp=False)
    np.testing.assert_array_equal(t0[:, 0], p.sample_with_noise(h, np.zeros_like(z), clamp=False))


def test_inputs_borrowed_or_converted(small):
    p, v = small
    h = np.ascontiguousarray(v["h"], np.float32)
    assert nina.Policy._borrows(h)
    assert not nina.Policy._borrows(h.astype(np.float64))
    assert not nina.Policy._borrows(np.asfortranarray(h))
    assert not nina.Policy._borrows(np.repeat(h, 2, axis=1)[:, ::2])
    assert not nina.Policy._borrows(h.tolist())
    z = v["z"]
    want = p.sample_with_noise(h, z, clamp=False)
    for hh, zz in [(np.asfortranarray(h), z), (h.astype(np.float64), z.astype(np.float64)),
                   (np.repeat(h, 2, axis=1)[:, ::2], z), (h.tolist(), z.tolist()), (h, z.astype(">f4")),
                   (h, np.asfortranarray(z))]:
        np.testing.assert_array_equal(p.sample_with_noise(hh, zz, clamp=False), want)

    class Tensorish:  # what torch tensors offer numpy
        def __init__(self, a):
            self.a = a

        def __array__(self, dtype=None, copy=None):
            return self.a if dtype is None else self.a.astype(dtype)

    np.testing.assert_array_equal(p.sample_with_noise(Tensorish(h), Tensorish(z), clamp=False), want)
    with pytest.raises(TypeError, match="input `h`"):
        p.sample(np.ones(V, bool))
    with pytest.raises(TypeError, match="input `z`"):
        p.sample_with_noise(h, z.astype(np.complex64))
    # The caller's arrays are not written to.
    h0 = h.copy()
    p.sample(h, n=2, seed=0)
    np.testing.assert_array_equal(h, h0)


def test_results_own_their_buffer(small):
    p, v = small
    a, lp = p.sample(v["h"], n=2, seed=0)
    # The runtime's Vec became the array's buffer (rust-numpy's container), not a copy into a numpy-owned one.
    for r in (a, lp, p.latent(v["h"], v["actions"])):
        assert type(r.base).__name__ == "PySliceContainer", type(r.base)
        assert r.flags.c_contiguous


def test_properties(lasa, small):
    p, _ = small
    assert p.kind == "nina"
    assert p.backend == "cpu on the CPU" and p.adapter is None
    cfg = p.config
    assert cfg["act_window_size"] == T and cfg["action_dim"] == D and cfg["vlm_dim"] == V and cfg["n_layers"] == 4
    assert p.encoder is None and p.card is None
    assert p.info["format"] == "reference state_dict + config.json", p.info
    enc = lasa.encoder
    assert enc["state_dim"] == 2 and enc["num_tasks"] == 30
    assert lasa.card["name"] == "lasa-mlp", lasa.card
    assert lasa.info["params"] > 0 and lasa.info["format"] == "nina/1"
    assert "lasa-mlp" in repr(lasa)
    assert nina.__version__ and nina.BUILD["burn"] in (True, False)


def test_preset_and_auto():
    p = nina.load("nina-mlp", backend="auto")
    assert p.backend.startswith(("cpu", "wgsl")), p.backend
    if p.backend.startswith("cpu"):
        assert "fallback" in p.backend, p.backend       # auto says why it did not take a GPU
    assert p.config["n_layers"] == 28 and p.config["affine_dim"] == 64
    assert "preset nina-mlp" in p.info["source"]
    q = nina.load("nina-mlp", backend="cpu", seed=1)
    h = np.ones(p.config["vlm_dim"], np.float32)
    assert not np.array_equal(nina.load("nina-mlp", backend="cpu").sample(h, seed=0)[0], q.sample(h, seed=0)[0])
    t = nina.load("nina-transformer", backend="cpu")
    assert t.config["backbone"] == "trans"
    assert t.sample(np.zeros(t.config["vlm_dim"]), seed=0)[0].shape == (1, 10, 7)


def test_pathlike():
    import pathlib
    p = nina.load(pathlib.Path(MODELS) / "lasa-mlp.safetensors", backend="cpu")
    assert p.encoder is not None


def test_same_chunks_as_the_cli():
    exe = nina_cli()
    if exe is None:
        pytest.skip("no nina binary built (target/debug/nina or $NINA)")
    out = os.path.join(tempfile.mkdtemp(), "s.json")
    model = os.path.join(MODELS, "lasa-mlp.safetensors")
    subprocess.run([exe, "sample", "--model", model, "--obs", "0.5,-0.3", "--task", "13", "--n", "3", "--seed", "7",
                    "--backend", "cpu", "--json", out], check=True, capture_output=True, cwd=ROOT, timeout=120)
    with open(out) as f:
        ref = json.load(f)
    p = nina.load(model, backend="cpu")
    a, lp = p.sample(obs=[0.5, -0.3], task=13, n=3, seed=7)
    assert ref["backend"] == p.backend
    np.testing.assert_allclose(a.reshape(-1), np.asarray(ref["expected"], np.float32), rtol=0, atol=1e-6)
    np.testing.assert_allclose(lp, np.asarray(ref["expected_log_prob"], np.float32), rtol=1e-6, atol=1e-5)
    # The JSON's noise, given back, gives the same chunks.
    z = np.asarray(ref["z"], np.float32).reshape(3, 10, 2)
    np.testing.assert_allclose(p.sample_with_noise(obs=[0.5, -0.3], task=13, z=z), a, atol=1e-6)
