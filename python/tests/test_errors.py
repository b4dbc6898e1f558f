"""Errors: the runtime's messages raised as nina.NinaError subclasses that are also the builtins (ValueError
for a refused request, OSError / FileNotFoundError for a file that cannot be read, RuntimeError for a
backend). Where the `nina` CLI can make the same mistake, the message is the CLI's (its `error:` line,
after the CLI's own context, with the CLI's flag names in place of the Python argument names)."""
import os
import shutil
import tempfile

import numpy as np
import pytest

import nina
from conftest import FIXTURES, MODELS, cli_error, fixture, write_safetensors

LASA = os.path.join(MODELS, "lasa-mlp.safetensors")
SMALL = os.path.join(FIXTURES, "mlp-small", "model.safetensors")
CLI_NAMES = {"--obs": "obs", "--task": "task", "--n": "n", "--temperature": "temperature",
             "z (in --input)": "z", "actions (in --input)": "actions", "h (in --input)": "h"}


def as_api(cli_message):
    for flag, arg in CLI_NAMES.items():
        cli_message = cli_message.replace(f"`{flag}`", f"`{arg}`")
    return cli_message


def raises(cls, fn, *args, **kw):
    with pytest.raises(cls) as e:
        fn(*args, **kw)
    return str(e.value)


def tmpdir():
    d = tempfile.mkdtemp(prefix="nina-py-test-")
    return d


def test_hierarchy():
    for cls in (nina.InputError, nina.NonFiniteError, nina.ModelError, nina.ConfigError):
        assert issubclass(cls, nina.NinaError) and issubclass(cls, ValueError)
    assert issubclass(nina.FileError, OSError) and issubclass(nina.MissingFileError, FileNotFoundError)
    assert issubclass(nina.MissingFileError, nina.FileError)
    assert issubclass(nina.BackendError, RuntimeError) and issubclass(nina.BackendError, nina.NinaError)
    assert nina.InputError.__module__ == "nina"
    assert issubclass(nina.OutOfMemoryError, MemoryError) and issubclass(nina.OutOfMemoryError, nina.NinaError)


# ---- requests -------------------------------------------------------------------------------------

def test_nan_observation_as_the_cli(lasa):
    msg = raises(nina.InputError, lasa.sample, obs=[np.nan, -0.3], task=13)
    assert msg == as_api(cli_error("sample", "--model", LASA, "--obs", "NaN,-0.3", "--task", "13", "--backend", "cpu"))
    assert msg == "input `obs`: non-finite value NaN at index [0, 0]"


def test_task_out_of_range_as_the_cli(lasa):
    msg = raises(nina.InputError, lasa.sample, obs=[0.1, 0.2], task=30)
    assert msg == as_api(cli_error("sample", "--model", LASA, "--obs", "0.1,0.2", "--task", "30", "--backend", "cpu"))
    assert "out of range (the model knows 30 tasks: 0..29)" in msg
    assert "non-negative" in raises(nina.InputError, lasa.sample, obs=[0.1, 0.2], task=-1)
    assert "2 task ids for 3 observations" in raises(nina.InputError, lasa.sample, obs=np.zeros((3, 2)), task=[1, 2])


def test_too_many_samples_as_the_cli(lasa):
    # The same limit (the runtime's max_samples, 4096); the CLI refuses it while parsing its flags
    # (native/src/flags.rs), the package in the policy layer, each naming its own input.
    msg = raises(nina.InputError, lasa.sample, obs=[0.1, 0.2], n=5000)
    assert msg.startswith("input `n`: ") and "limit of 4096" in msg, msg
    cli = cli_error("sample", "--model", LASA, "--obs", "0.1,0.2", "--n", "5000", "--backend", "cpu")
    assert "--n" in cli and "4096" in cli, cli
    assert raises(nina.InputError, lasa.sample, obs=[0.1, 0.2], n=0) == "input `n`: must be at least 1"


def test_temperature_as_the_cli(lasa):
    msg = raises(nina.InputError, lasa.sample, obs=[0.1, 0.2], temperature=-1.0)
    assert msg.startswith("input `temperature`: ") and "non-negative" in msg, msg
    cli = cli_error("sample", "--model", LASA, "--obs", "0.1,0.2", "--temperature", "-1", "--backend", "cpu")
    assert "--temperature" in cli and "[0, 1000]" in cli, cli
    assert "got NaN" in raises(nina.InputError, lasa.sample, obs=[0.1, 0.2], temperature=float("nan"))


def infer_error(case, **tensors):
    """The CLI's message for `nina infer` on these vectors."""
    d = tmpdir()
    write_safetensors(os.path.join(d, "in.safetensors"), tensors)
    return cli_error("infer", "--model", os.path.join(FIXTURES, case, "model.safetensors"), "--input",
                     os.path.join(d, "in.safetensors"), "--output", os.path.join(d, "out.safetensors"), "--backend",
                     "cpu")


def test_nan_in_noise_and_actions(small):
    # (`nina infer` refuses a non-finite tensor when it reads its file, before any request: these are the
    # policy layer's messages, as `nina serve` sends them with its own field names.)
    p, v = small
    h, z, x = v["h"], v["z"].copy(), v["actions"].copy()
    z[1, 2, 3] = np.nan
    msg = raises(nina.InputError, p.sample_with_noise, h, z)
    assert msg == "input `z`: non-finite value NaN at index [1, 0, 2, 3]"
    x[0, 0, 0] = np.inf
    msg = raises(nina.InputError, p.log_prob, h, x)
    assert msg == "input `actions`: non-finite value inf at index [0, 0, 0, 0]"
    assert raises(nina.InputError, p.latent, h, x) == msg
    hh = h.copy()
    hh[3, 1000] = -np.inf
    assert raises(nina.InputError, p.sample, hh) == "input `h`: non-finite value -inf at index [3, 1000]"


def test_overflowing_noise_as_the_cli(small):
    p, v = small
    z = np.full_like(v["z"], 3e38)
    msg = raises(nina.NonFiniteError, p.sample_with_noise, v["h"], z)
    assert msg.startswith("non-finite result: ") and "the given noise `z` is so large" in msg, msg
    assert as_api(infer_error("mlp-small", h=v["h"], z=z)).endswith(msg)
    # float64 values beyond f32 become infinity on the way in, and are refused as such.
    msg = raises(nina.InputError, p.sample_with_noise, v["h"], v["z"].astype(np.float64) * 1e300)
    assert msg.startswith("input `z`: non-finite value ") and "inf at index [0, 0, 0, 0]" in msg, msg


def test_bad_shapes(small, lasa):
    p, v = small
    h, z = v["h"], v["z"]
    # Lengths: the runtime's own message.
    assert raises(nina.InputError, p.sample, np.zeros(1000)) == \
        "input `h`: expected 1 x 1024 = 1024 values (observations x vlm_dim), got 1000"
    assert raises(nina.InputError, p.sample, np.zeros((2, 1000))) == \
        "input `h`: expected 2 x 1024 = 2048 values (observations x vlm_dim), got 2000"
    assert raises(nina.InputError, p.sample, np.zeros((0, 1024))) == "input `batch`: must be at least 1"
    # Ranks and the chunk's axes: only Python has them to check.
    assert "got shape [2, 2, 1024]" in raises(nina.InputError, p.sample, np.zeros((2, 2, 1024)))
    assert "got shape []" in raises(nina.InputError, p.sample, np.float32(1.0))
    msg = raises(nina.InputError, p.sample_with_noise, h, z.transpose(0, 2, 1))
    assert msg == "input `z`: expected [B, n, 10, 7] or [B, 10, 7] with B = 4 (the observations), got shape [4, 7, 10]"
    assert "with B = 4" in raises(nina.InputError, p.sample_with_noise, h, z[:2])
    assert "got shape [70]" in raises(nina.InputError, p.sample_with_noise, h, z.reshape(4, 70)[0])
    assert raises(nina.InputError, p.sample_with_noise, h[0], z[None]) == \
        "input `z`: expected [n, 10, 7] or [10, 7] (one observation), got shape [1, 4, 10, 7]"
    assert "input `actions`" in raises(nina.InputError, p.log_prob, h, z[:, :, :5])
    assert "input `actions`" in raises(nina.InputError, p.latent, h, z[None])
    # h and obs: exactly one; obs only for models with an encoder.
    assert "not both" in raises(nina.InputError, lasa.sample, h=np.zeros(64), obs=[0.1, 0.2])
    assert "missing" in raises(nina.InputError, lasa.sample)
    assert "missing" in raises(nina.InputError, p.sample_with_noise, h)
    assert raises(nina.InputError, p.sample, obs=np.zeros(3)) == \
        "input `obs`: this model has no observation encoder; send the embedding `h` (1024 values per observation) instead"
    assert raises(nina.InputError, lasa.sample, obs=np.zeros(3), task=1) == \
        "input `obs`: expected 1 x 2 = 2 values (observations x state_dim), got 3"


def test_limits():
    p = nina.load(SMALL, backend="cpu", limits={"max_samples": 2})
    h = np.zeros(1024, np.float32)
    assert p.sample(h, n=2, seed=0)[0].shape == (2, 10, 7)
    assert raises(nina.InputError, p.sample, h, n=3) == "input `n`: 3 samples per observation exceed the limit of 2"
    q = nina.load(SMALL, backend="cpu")
    msg = raises(nina.InputError, q.sample, np.zeros((64, 1024)), n=4096)
    assert msg == ("input `n`: 64 observations x 4096 samples exceed the limit of 65536 chunks per request (max rows); "
                   "nina.load(..., limits={...}) changes it")
    assert "unknown limit `max_bytes`" in raises(nina.ConfigError, nina.load, SMALL, limits={"max_bytes": 1})


# ---- files and options ----------------------------------------------------------------------------

def test_missing_file_as_the_cli():
    path = os.path.join(tmpdir(), "nope.safetensors")
    with pytest.raises(FileNotFoundError) as e:
        nina.load(path, backend="cpu")
    assert isinstance(e.value, nina.MissingFileError) and e.value.errno == 2
    msg = str(e.value)
    assert msg == f"cannot read {path}: No such file or directory (os error 2)"
    assert cli_error("sample", "--model", path, "--obs", "1") == f"loading model {path}: {msg}"


def test_directory_as_the_cli():
    d = tmpdir()
    with pytest.raises(OSError) as e:
        nina.load(d, backend="cpu")
    assert isinstance(e.value, nina.FileError) and not isinstance(e.value, FileNotFoundError)
    assert cli_error("sample", "--model", d, "--obs", "1") == f"loading model {d}: {e.value}"


def test_not_safetensors_as_the_cli():
    d = tmpdir()
    for name, data in [("garbage.safetensors", b"hello\n"), ("trunc.safetensors", open(SMALL, "rb").read()[:100])]:
        path = os.path.join(d, name)
        with open(path, "wb") as f:
            f.write(data)
        msg = raises(nina.ModelError, nina.load, path, backend="cpu")
        assert msg.startswith(f"{path}: not a valid safetensors file: "), msg
        assert cli_error("sample", "--model", path, "--obs", "1") == f"loading model {path}: {msg}"


def test_state_dict_without_config_as_the_cli():
    d = tmpdir()
    path = os.path.join(d, "model.safetensors")
    shutil.copy(SMALL, path)
    msg = raises(nina.ModelError, nina.load, path, backend="cpu")
    assert "no `nina.config` metadata and there is no config.json beside it" in msg
    assert cli_error("sample", "--model", path, "--obs", "1") == f"loading model {path}: {msg}"
    # A config that contradicts the tensors: the tensor named, in the CLI's words.
    bad = os.path.join(d, "bad.json")
    with open(os.path.join(FIXTURES, "mlp-small", "config.json")) as f:
        cfg = f.read().replace('"affine_dim": 16', '"affine_dim": 32')
    with open(bad, "w") as f:
        f.write(cfg)
    msg = raises(nina.ModelError, nina.load, path, backend="cpu", config=bad)
    assert "has shape" in msg, msg
    assert cli_error("sample", "--model", path, "--config", bad, "--obs", "1") == f"loading model {path}: {msg}"
    assert isinstance(pytest.raises(FileNotFoundError, nina.load, path, config=os.path.join(d, "none.json")).value,
                      nina.MissingFileError)


def test_corrupt_weights():
    d = tmpdir()
    _, cfg, _ = fixture("mlp-small")
    from conftest import read_safetensors
    t = {k: np.array(a) for k, a in read_safetensors(SMALL).items()}
    t["cond_proj.weight"][3, 5] = np.nan
    path = os.path.join(d, "model.safetensors")
    write_safetensors(path, t)
    shutil.copy(cfg, os.path.join(d, "config.json"))
    msg = raises(nina.ModelError, nina.load, path, backend="cpu")
    assert "cond_proj.weight" in msg and "non-finite" in msg, msg
    assert cli_error("sample", "--model", path, "--obs", "1") == f"loading model {path}: {msg}"


def test_unknown_backend_as_the_cli():
    msg = raises(nina.ConfigError, nina.load, LASA, backend="gpu")
    assert msg == cli_error("sample", "--model", LASA, "--obs", "0.1,0.2", "--backend", "gpu")


def test_paths_this_build_lacks():
    if nina.BUILD["burn"]:
        pytest.skip("this build has burn")
    msg = raises(nina.BackendError, nina.load, LASA, backend="burn-ndarray")
    assert msg == "backend burn-ndarray: not compiled into this build"
    # nina-train's baselines run through burn: refused with the runtime's reason and how to get them.
    msg = raises(nina.ModelError, nina.load, os.path.join(MODELS, "mt10-flower.safetensors"), backend="cpu")
    assert "a `flower` policy runs through burn" in msg and "--features burn" in msg, msg


# ---- memory ---------------------------------------------------------------------------------------

_NO_LIMITS = """
import sys, nina
p = nina.load(sys.argv[1], backend="cpu", limits={k: 2**64 - 1 for k in
              ("max_obs", "max_samples", "max_rows", "max_result_bytes")})
for n in map(int, sys.argv[2:]):
    try:
        p.sample(obs=[0.1] * p.encoder["state_dim"], task=0, n=n)
        print("computed", n)
    except (MemoryError, nina.InputError) as e:
        print(type(e).__name__ + ":", e)
"""


def _available_bytes():
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def test_no_limits_cannot_abort_the_interpreter():
    """Issue 28: with every limit raised to 2^64-1, `n=10**8` aborted the interpreter (SIGABRT from a
    failed allocation). A request this machine cannot hold is a MemoryError (nina.OutOfMemoryError)
    naming `n`, before anything is allocated; run in a child interpreter so an abort shows as one."""
    import subprocess
    import sys
    mt10 = os.path.join(MODELS, "mt10-mlp.safetensors")   # T = 10, D = 4: 40 floats a chunk
    ns = [10**13, 2**62]   # 1.6 PB: more than any machine can map; past 2^64 bytes
    avail = _available_bytes()
    # n = 10**8 needs about 32 GB here: asked for where that is more than the machine has available
    # (on a bigger machine it would be computed, minutes of work).
    if avail is not None and avail < 10**8 * 81 * 4:
        ns.insert(0, 10**8)
    r = subprocess.run([sys.executable, "-c", _NO_LIMITS, mt10, *map(str, ns)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, (r.returncode, r.stderr)
    lines = r.stdout.splitlines()
    assert len(lines) == len(ns), r.stdout
    for n, line in zip(ns[:-1], lines):
        assert line.startswith(f"OutOfMemoryError: input `n`: {n} chunks of 40 floats need "), line
        assert "more than this machine" in line, line
    # Past 2^64 bytes the limits' own arithmetic refuses it (the limit error).
    assert lines[-1].startswith(f"InputError: input `n`: {2**62} chunks of 40 floats"), lines[-1]
    assert "more than 2^64" in lines[-1], lines[-1]
