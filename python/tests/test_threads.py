"""The GIL is released while the model runs (two policies on two threads run in parallel), and one policy
shared by several threads is safe (its calls take turns on the policy's lock)."""
import os
import threading
import time

import numpy as np
import pytest

import nina

N = 256  # samples per call: enough work that thread start-up and Python overhead do not matter


def timed(fn):
    """(wall seconds, process CPU seconds) of one call of fn."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def test_gil_released_during_a_call(monkeypatch):
    # Direct evidence, whatever the machine's load: while one thread is inside a nina call, the main thread
    # runs Python code. (Were the GIL held, the main thread could not run until the call had returned.)
    monkeypatch.setenv("NINA_CPU_THREADS", "1")
    p = nina.load("nina-mlp", backend="cpu")
    h = np.zeros(p.config["vlm_dim"], np.float32)
    p.sample(h, n=N, seed=0)
    call, _ = timed(lambda: p.sample(h, n=4 * N, seed=0))
    done = threading.Event()

    def work():
        p.sample(h, n=4 * N, seed=0)
        done.set()

    t = threading.Thread(target=work)
    t.start()
    time.sleep(0.1 * call)
    spins, end = 0, time.perf_counter() + 0.2 * call
    while time.perf_counter() < end:
        spins += 1
    inside = not done.is_set()
    t.join()
    assert inside and spins > 0, f"the main thread ran only after the call ({call * 1e3:.0f} ms) returned"


def test_two_policies_run_in_parallel(monkeypatch):
    if (os.cpu_count() or 1) < 2:
        pytest.skip(f"needs 2 cores to show parallelism, this machine has {os.cpu_count()}")
    # One worker thread per policy, so that one call occupies one core (the CPU path would otherwise
    # spread a 256-sample call over every core by itself).
    monkeypatch.setenv("NINA_CPU_THREADS", "1")
    p1 = nina.load("nina-mlp", backend="cpu", seed=1)
    p2 = nina.load("nina-mlp", backend="cpu", seed=2)
    h = np.random.default_rng(0).standard_normal(p1.config["vlm_dim"]).astype(np.float32)
    for p in (p1, p2):
        p.sample(h, n=N, seed=0)                         # warm up

    def both():
        ts = [threading.Thread(target=p.sample, args=(h,), kwargs={"n": N, "seed": 0}) for p in (p1, p2)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()

    ones, twos = [], []
    for _ in range(3):                                   # interleaved, so a burst of load hits both
        ones.append(timed(lambda: p1.sample(h, n=N, seed=0)))
        twos.append(timed(both))
    one, one_cpu = min(ones)
    two, _ = min(twos)
    share = one_cpu / one
    if share < 0.85:
        pytest.skip(f"the machine is busy: a lone call got {share:.0%} of a core, so two cannot show parallelism")
    ratio = two / one
    print(f"one call {one * 1e3:.1f} ms, two policies on two threads {two * 1e3:.1f} ms: {ratio:.2f}x")
    assert ratio < 1.6, (f"two calls on two threads took {ratio:.2f}x one call ({two * 1e3:.1f} ms vs "
                         f"{one * 1e3:.1f} ms): the GIL is not released")


def test_one_policy_shared_by_threads():
    p = nina.load(os.path.join(os.path.dirname(__file__), "..", "..", "models", "lasa-mlp.safetensors"),
                  backend="cpu")
    obs = np.array([0.5, -0.3], np.float32)
    want = {s: p.sample(obs=obs, task=13, n=8, seed=s) for s in range(8)}
    got, errors = {}, []

    def work(s):
        try:
            for _ in range(5):
                got.setdefault(s, []).append(p.sample(obs=obs, task=13, n=8, seed=s))
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    ts = [threading.Thread(target=work, args=(s,)) for s in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors, errors
    for s, results in got.items():
        for a, lp in results:
            np.testing.assert_array_equal(a, want[s][0])
            np.testing.assert_array_equal(lp, want[s][1])


def test_stream_draws_are_not_lost_under_threads():
    # Unseeded calls from several threads draw from the one stream in turn: together they draw exactly the
    # chunks that the same number of calls on one thread would (in some order).
    p = nina.load("nina-mlp", backend="cpu")
    h = np.zeros(p.config["vlm_dim"], np.float32)
    p.reset(3)
    serial = [p.sample(h, n=2)[0] for _ in range(8)]
    p.reset(3)
    out = []
    ts = [threading.Thread(target=lambda: out.append(p.sample(h, n=2)[0])) for _ in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    key = lambda a: a.tobytes()  # noqa: E731
    assert sorted(map(key, out)) == sorted(map(key, serial))
