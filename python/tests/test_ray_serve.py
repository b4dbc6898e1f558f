"""nina.ray_serve on a local Ray instance: seeded requests from several clients at once (over HTTP and
through a DeploymentHandle) get the chunks `nina sample` gives on the same seeds, merged batches included,
and a malformed request gets its own error without failing the others. Skipped where Ray Serve is not
installed, except in CI (.ci/run installs it)."""
import concurrent.futures as cf
import json
import os
import socket
import subprocess
import tempfile
import urllib.error
import urllib.request

import numpy as np
import pytest

from conftest import MODELS, ROOT, nina, nina_cli

if os.environ.get("CI"):
    import ray  # noqa: F401  (CI installs ray[serve]: a missing one is a failure, not a skip)
else:
    pytest.importorskip("ray.serve", reason="Ray Serve is not installed here (.ci/run installs ray[serve])")

MODEL = os.path.join(MODELS, "mt10-mlp.safetensors")
TOL = 1e-6  # a merged call may sum in another order than a call alone (the CPU path's GEMM panels)


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture(scope="module")
def served():
    import ray
    from ray import serve

    from nina.ray_serve import NinaDeployment

    # On a busy 2-core machine the HTTP proxy takes longer than Serve's default 5 s to import and start.
    os.environ.setdefault("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", "60")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report from a test (CI has no network)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"NINA_CPU_THREADS": "1"}})
    port = free_port()
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    app = NinaDeployment.options(num_replicas=2, ray_actor_options={"num_cpus": 0.5}).bind(
        MODEL, backend="cpu", max_batch_size=8, batch_wait_timeout_s=0.05, max_samples=8)
    handle = serve.run(app, name="nina-test", route_prefix="/nina")
    yield handle, f"http://127.0.0.1:{port}/nina"
    serve.shutdown()
    ray.shutdown()


def post(url, body):
    data = json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def requests_for(count, seed0):
    rng = np.random.default_rng(seed0)
    out = []
    for k in range(count):
        obs = rng.normal(0.0, 0.3, 39).astype(np.float32)
        out.append({"obs": obs.tolist(), "task": int(k % 10), "n": int(1 + k % 3), "seed": seed0 * 1000 + k,
                    "temperature": [1.0, 0.5][k % 2]})
    return out


def check_against(policy, body, answer):
    want, want_lp = policy.sample(obs=np.asarray(body["obs"], np.float32), task=body["task"], n=body["n"],
                                  seed=body["seed"], temperature=body["temperature"])
    got = np.asarray(answer["actions"], np.float32)
    assert got.shape == want.shape, (got.shape, want.shape)
    assert np.max(np.abs(got - want)) <= TOL, np.max(np.abs(got - want))
    assert np.max(np.abs(np.asarray(answer["log_prob"]) - want_lp) / np.maximum(1, np.abs(want_lp))) <= 1e-5


def test_clients_at_once_get_the_chunks_nina_sample_gives_on_their_seeds(served):
    handle, url = served
    p = nina.load(MODEL, backend="cpu")
    status, meta = urllib.request.urlopen(url, timeout=60).status, None
    with urllib.request.urlopen(url, timeout=60) as r:
        meta = json.loads(r.read())
    assert status == 200 and meta["config"]["act_window_size"] == 10 and meta["backend"].startswith("cpu"), meta
    bodies = [b for c in range(4) for b in requests_for(6, 10 + c)]
    bad = [{"obs": [float("nan")] * 39, "task": 0}, {"obs": [0.0] * 38, "task": 0}, {"obs": [0.0] * 39, "task": 10},
           {"obs": [0.0] * 39, "task": 1, "n": 9}, {"h": [0.0] * 64, "obs": [0.0] * 39}, "not an object",
           {"obs": [10**400] + [0.0] * 38, "task": 0}]
    with cf.ThreadPoolExecutor(max_workers=4 + len(bad)) as ex:
        good = [ex.submit(post, url, b) for b in bodies]
        refused = [ex.submit(post, url, b) for b in bad]
        answers = [f.result() for f in good]
        errors = [f.result() for f in refused]
    for body, (status, ans) in zip(bodies, answers):
        assert status == 200, ans
        assert ans["seed"] == body["seed"] and ans["backend"] == meta["backend"]
        check_against(p, body, ans)
    want = ["NaN", "39 numbers, got 38", "`task` must be in 0..9", "`n` must be in 1..8", "exactly one of", "JSON object",
            "too large for float32"]
    for (status, ans), w in zip(errors, want):
        assert status == 400 and w in ans["error"], ans

    # The same answers as the CLI, for three of them.
    exe = nina_cli()
    if exe is None:
        pytest.skip("no nina binary built to compare with")
    for body, (_, ans) in list(zip(bodies, answers))[:3]:
        out = os.path.join(tempfile.mkdtemp(), "s.json")
        subprocess.run([exe, "sample", "--model", MODEL, "--obs", ",".join(repr(v) for v in body["obs"]),
                        "--task", str(body["task"]), "--n", str(body["n"]), "--seed", str(body["seed"]),
                        "--temperature", str(body["temperature"]), "--backend", "cpu", "--json", out],
                       check=True, capture_output=True, cwd=ROOT, timeout=120)
        cli = json.load(open(out))
        want = np.asarray(cli["expected"], np.float32).reshape(np.asarray(ans["actions"]).shape)
        assert np.max(np.abs(np.asarray(ans["actions"], np.float32) - want)) <= TOL


def test_a_burst_through_the_handle_is_merged_and_each_answer_is_its_own(served):
    handle, _ = served
    p = nina.load(MODEL, backend="cpu")
    bodies = requests_for(16, 77)
    responses = [handle.infer.remote(b) for b in bodies]
    answers = [r.result(timeout_s=60) for r in responses]
    assert max(a["batch"] for a in answers) > 1, [a["batch"] for a in answers]
    for body, ans in zip(bodies, answers):
        check_against(p, body, ans)
    # A refused request in a burst fails alone.
    mixed = bodies[:3] + [{"obs": [1e39] * 39, "task": 0}] + bodies[3:6]
    got = [r.result(timeout_s=60) for r in [handle.infer.remote(b) for b in mixed]]
    assert "finite" in got[3]["error"], got[3]
    for body, ans in zip(bodies[:3] + bodies[3:6], got[:3] + got[4:]):
        check_against(p, body, ans)
