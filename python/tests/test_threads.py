"""The GIL is released while the model runs (two policies on two threads compute at the same time), and one policy
shared by several threads is safe (its calls take turns on the policy's lock)."""
import hashlib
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


def in_two_threads(fn_a, fn_b):
    ts = [threading.Thread(target=fn_a), threading.Thread(target=fn_b)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()


def test_two_policies_compute_at_the_same_time(monkeypatch):
    if (os.cpu_count() or 1) < 2:
        pytest.skip(f"needs 2 cores to show two threads computing at once, this machine has {os.cpu_count()}")
    # What is asserted is concurrency, not speed: while two policies run on two threads, the process uses
    # more than one core's CPU time per second of wall time. (Were the GIL held, or a lock shared between
    # policies, one thread would wait, sleeping, and the process would use at most about one core.) Speed is
    # not asserted: two vCPUs that are hyperthreads of one core share its FMA units, so two calls can take
    # nearly twice one call's time while running fully in parallel (CI saw 1.79x on such a machine).
    monkeypatch.setenv("NINA_CPU_THREADS", "1")  # one worker thread per policy: one call occupies one core
    p1 = nina.load("nina-mlp", backend="cpu", seed=1)
    p2 = nina.load("nina-mlp", backend="cpu", seed=2)
    h = np.random.default_rng(0).standard_normal(p1.config["vlm_dim"]).astype(np.float32)
    for p in (p1, p2):
        p.sample(h, n=N, seed=0)                         # warm up

    def both():
        in_two_threads(lambda: [p1.sample(h, n=N, seed=0) for _ in range(4)],
                       lambda: [p2.sample(h, n=N, seed=0) for _ in range(4)])

    # The control: the same measure for work known to release the GIL (hashlib hashes large buffers without
    # it), so that a machine whose second core is taken by something else skips instead of failing.
    data = bytes(1 << 22)
    digest = lambda: [hashlib.sha256(data).digest() for _ in range(8)]  # noqa: E731
    cores, control = 0.0, 0.0
    for _ in range(10):                                  # best of up to 10 rounds: a burst of load decides none
        wall, cpu = timed(both)
        cores = max(cores, cpu / wall)
        wall, cpu = timed(lambda: in_two_threads(digest, digest))
        control = max(control, cpu / wall)
        if cores > 1.4:
            break
    print(f"two policies on two threads used {cores:.2f} cores (GIL-free control {control:.2f})")
    if cores <= 1.4 and control <= 1.4:
        pytest.skip(f"the machine is busy: two threads of GIL-free hashing used only {control:.2f} cores")
    assert cores > 1.4, (f"two policies on two threads used {cores:.2f} cores while GIL-free work used "
                         f"{control:.2f}: the calls took turns (the GIL or a shared lock is held)")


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
