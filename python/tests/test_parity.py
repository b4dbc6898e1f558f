"""Parity with every reference fixture in tests/fixtures/nina (made by the reference PyTorch flow), at the
project's tolerances: samples and latents |x - expected| <= 1e-4 max(1, |expected|), log-likelihoods 1e-3
(README, tests/fixtures/README.md). The CPU path always; the fused WGSL kernels where there is an adapter."""
import numpy as np
import pytest

import nina
from conftest import CASES, close, fixture, wgpu_policy

assert len(CASES) >= 8, CASES


def check(p, v):
    h, z, x = v["h"], v["z"], v["actions"]
    got = p.sample_with_noise(h, z, clamp=False)
    assert got.dtype == np.float32 and got.shape == z.shape
    e_sample = close(got, v["sample"], 1e-4)
    lp = p.log_prob(h, x)
    assert lp.dtype == np.float32 and lp.shape == (h.shape[0],)
    e_lp = close(lp, v["log_prob"], 1e-3)
    lat = p.latent(h, x)
    assert lat.dtype == np.float32 and lat.shape == x.shape
    e_lat = close(lat, v["latent"], 1e-4)
    # The same work through the 4-D form (n = 1 axis) gives the same numbers.
    got4 = p.sample_with_noise(h, z[:, None], clamp=False)
    assert got4.shape == (z.shape[0], 1) + z.shape[1:]
    np.testing.assert_array_equal(got4[:, 0], got)
    np.testing.assert_array_equal(p.log_prob(h, x[:, None])[:, 0], lp)
    return e_sample, e_lp, e_lat


@pytest.mark.parametrize("case", CASES)
def test_cpu(case):
    model, cfg, v = fixture(case)
    # A reference state_dict: the config.json beside it is found, or given.
    p = nina.load(model, backend="cpu")
    assert p.backend == "cpu on the CPU" and p.kind == "nina"
    print(case, "cpu worst errors (sample, log p, latent): %.1e %.1e %.1e" % check(p, v))
    q = nina.load(model, backend="cpu", config=cfg)
    np.testing.assert_array_equal(q.sample_with_noise(v["h"], v["z"], clamp=False),
                                  p.sample_with_noise(v["h"], v["z"], clamp=False))


@pytest.mark.parametrize("case", CASES)
def test_wgpu(case):
    model, cfg, v = fixture(case)
    p = wgpu_policy(model)
    assert p.backend.startswith("wgsl"), p.backend
    print(case, p.backend, "worst errors (sample, log p, latent): %.1e %.1e %.1e" % check(p, v))


@pytest.mark.parametrize("case", CASES)
def test_float64_inputs_match_float32(case):
    model, _, v = fixture(case)
    p = nina.load(model, backend="cpu")
    h, z = v["h"], v["z"]
    np.testing.assert_array_equal(p.sample_with_noise(h.astype(np.float64), z.astype(np.float64), clamp=False),
                                  p.sample_with_noise(h, z, clamp=False))
