"""The GIL is released while the model runs (two policies on two threads run in parallel), and one policy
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
    # The control: what two threads can gain on this machine right now, with work known to release the GIL
    # (hashlib hashes large buffers without it), sized like one nina call.
    data = bytes(1 << 20)
    per = timed(lambda: hashlib.sha256(data).digest())[0]
    one_nina = timed(lambda: p1.sample(h, n=N, seed=0))[0]
    reps = max(1, int(one_nina / max(per, 1e-6)))
    digest = lambda: [hashlib.sha256(data).digest() for _ in range(reps)]  # noqa: E731
    # Best of up to 20 interleaved rounds, so that a burst of other load does not decide the result: calls
    # that serialize (the GIL held) take at least twice the fastest single call in every round, so the
    # best round cannot pass for them.
    ones, twos, c_ones, c_twos = [], [], [], []
    for _ in range(20):
        c_ones.append(timed(digest)[0])
        c_twos.append(timed(lambda: in_two_threads(digest, digest))[0])
        ones.append(timed(lambda: p1.sample(h, n=N, seed=0))[0])
        twos.append(timed(lambda: in_two_threads(lambda: p1.sample(h, n=N, seed=0),
                                                 lambda: p2.sample(h, n=N, seed=0)))[0])
        if len(ones) >= 3 and min(twos) / min(ones) < 1.6:
            break
    control = min(c_twos) / min(c_ones)
    ratio = min(twos) / min(ones)
    print(f"one call {min(ones) * 1e3:.1f} ms, two policies on two threads {min(twos) * 1e3:.1f} ms: {ratio:.2f}x "
          f"(best of {len(ones)} rounds; GIL-free control {control:.2f}x)")
    if ratio >= 1.6 and control >= 1.5:
        pytest.skip(f"the machine is busy: two threads of GIL-free hashing took {control:.2f}x one (nina: "
                    f"{ratio:.2f}x), so no parallelism can show")
    assert ratio < 1.6, (f"two calls on two threads took {ratio:.2f}x one call ({min(twos) * 1e3:.1f} ms vs "
                         f"{min(ones) * 1e3:.1f} ms) while GIL-free work took {control:.2f}x: the GIL is not "
                         f"released")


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
