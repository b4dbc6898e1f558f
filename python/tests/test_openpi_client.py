"""`nina serve`'s openpi dialect driven by the real openpi client (`openpi-client` from PyPI): its
WebsocketClientPolicy gets the server's metadata, its replies equal `nina sample` on the same seeds bit for
bit, its ActionChunkBroker serves the chunk step by step, its error path gets nina's message for a bad
observation, and an API key is required when the server has a token. Skipped where openpi-client or a
`nina` binary is missing (CI installs both)."""
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import pytest

from conftest import MODELS, ROOT, nina_cli

MODEL = os.path.join(MODELS, "mt10-mlp.safetensors")
OBS = (np.arange(39, dtype=np.float32) * 0.01 - 0.2).astype(np.float32)


def serve(token=None):
    """A `nina serve` of MODEL on a free port (with NINA_TOKEN=token if given): (exe, process, port)."""
    pytest.importorskip("openpi_client", reason="openpi-client is not installed here (.ci/run installs it)")
    exe = nina_cli()
    if exe is None:
        pytest.skip("no nina binary built (target/debug/nina or $NINA) to serve the model")
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    from nina_client import spawn_server
    old = os.environ.get("NINA_TOKEN")
    if token is not None:
        os.environ["NINA_TOKEN"] = token
    try:
        proc, url = spawn_server(exe, MODEL, "cpu")
    finally:
        if old is None:
            os.environ.pop("NINA_TOKEN", None)
        else:
            os.environ["NINA_TOKEN"] = old
    return exe, proc, int(url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])


@pytest.fixture(scope="module")
def server():
    exe, proc, port = serve()
    from nina_client import stop_server
    yield exe, port
    stop_server(proc)


def nina_sample(exe, seed, n, task=2):
    """`nina sample`'s chunks and log p for OBS on `seed`: [n, T, D] and [n]."""
    out = os.path.join(tempfile.mkdtemp(), "s.json")
    obs = ",".join(repr(float(x)) for x in OBS)
    subprocess.run([exe, "sample", "--model", MODEL, "--obs", obs, "--task", str(task), "--n", str(n),
                    "--seed", str(seed), "--backend", "cpu", "--json", out], check=True, capture_output=True,
                   cwd=ROOT, timeout=120)
    with open(out) as f:
        d = json.load(f)
    return (np.asarray(d["expected"], np.float32).reshape(d["shape"]),
            np.asarray(d["expected_log_prob"], np.float32))


def test_replies_equal_nina_sample_bit_for_bit(server):
    from openpi_client import websocket_client_policy
    exe, port = server
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    meta = policy.get_server_metadata()
    T, D = meta["openpi"]["chunk_shape"]
    assert meta["model"]["name"] == "mt10-mlp.safetensors" and meta["backend"] == "cpu on the CPU", meta
    assert "observation/state" in meta["openpi"]["observation_keys"]["state"], meta
    r = policy.infer({"observation/state": OBS, "task": 2, "seed": 7, "image": np.zeros((8, 8, 3), np.uint8)})
    want, want_lp = nina_sample(exe, 7, 1)
    assert r["actions"].dtype == np.float32 and r["actions"].shape == (T, D)
    assert np.array_equal(r["actions"], want[0]), (r["actions"], want[0])
    assert np.float32(r["log_prob"]) == want_lp[0]
    assert r["server_timing"]["infer_ms"] >= 0 and r["backend"] == "cpu on the CPU"
    # Several samples: [n, T, D] and log p [n], the same as `nina sample --n 3`.
    r = policy.infer({"state": OBS, "task": np.int64(2), "seed": 11, "num_samples": 3})
    want, want_lp = nina_sample(exe, 11, 3)
    assert r["actions"].shape == (3, T, D) and np.array_equal(r["actions"], want)
    assert np.array_equal(r["log_prob"], want_lp)


def test_chunk_broker_serves_the_chunk_step_by_step(server):
    from openpi_client import action_chunk_broker, websocket_client_policy
    exe, port = server
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    T = policy.get_server_metadata()["openpi"]["action_horizon"]
    want, _ = nina_sample(exe, 5, 1)
    broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=T)
    steps = [broker.infer({"observation/state": OBS, "task": 2, "seed": 5})["actions"] for _ in range(T)]
    assert all(s.shape == want.shape[2:] for s in steps)
    assert np.array_equal(np.stack(steps), want[0])
    # The next call asks the server again (same seed: the same chunk's first step).
    assert np.array_equal(broker.infer({"observation/state": OBS, "task": 2, "seed": 5})["actions"], want[0, 0])


def test_errors_reach_the_client_with_nina_s_message(server):
    from openpi_client import websocket_client_policy
    _, port = server
    policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
    bad = OBS.copy()
    bad[3] = np.nan
    with pytest.raises(RuntimeError) as e:
        policy.infer({"observation/state": bad, "task": 2})
    assert "observation/state" in str(e.value) and "finite" in str(e.value), e.value
    with pytest.raises(RuntimeError) as e:
        policy.infer({"state": OBS[:5], "task": 2})
    assert "`state`" in str(e.value) and "39" in str(e.value), e.value
    with pytest.raises(RuntimeError) as e:
        policy.infer({"camera": OBS})
    assert "observation/state" in str(e.value), e.value
    # The connection survives its errors.
    assert policy.infer({"state": OBS, "task": 2})["actions"].shape[0] > 0


def test_an_api_key_is_required_when_the_server_has_a_token():
    _, proc, port = serve(token="robot-fleet-key")
    from nina_client import stop_server
    from openpi_client import websocket_client_policy
    try:
        with pytest.raises(Exception) as e:
            websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
        assert "401" in str(e.value), e.value
        with pytest.raises(Exception) as e:
            websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key="wrong")
        assert "401" in str(e.value), e.value
        policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port, api_key="robot-fleet-key")
        assert policy.infer({"state": OBS, "task": 2})["actions"].ndim == 2
    finally:
        stop_server(proc)
