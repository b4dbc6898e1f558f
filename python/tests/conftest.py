"""Shared helpers for the nina package's tests: the checkout's paths, a safetensors reader (standard
library + numpy), the `nina` CLI when one is built (for comparing messages), and the wgpu path when an
adapter exists."""
import json
import os
import shutil
import struct
import subprocess

import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# The installed package, not the source folder python/nina (no extension built there) when pytest runs
# with python/ as the working directory.
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != os.path.join(ROOT, "python")]
import nina  # noqa: E402

FIXTURES = os.path.join(ROOT, "tests", "fixtures", "nina")
MODELS = os.path.join(ROOT, "models")
CASES = sorted(d for d in os.listdir(FIXTURES) if os.path.isfile(os.path.join(FIXTURES, d, "vectors.safetensors")))

_DTYPES = {"F32": "<f4", "F64": "<f8", "I64": "<i8", "I32": "<i4", "F16": "<f2", "U8": "u1"}


def read_safetensors(path):
    """{name: numpy array} of a safetensors file (8-byte little-endian header length, JSON header, data)."""
    with open(path, "rb") as f:
        raw = f.read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    base = 8 + n
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(raw[base + a:base + b], dtype=_DTYPES[t["dtype"]]).reshape(t["shape"])
    return out


def fixture(case):
    """(model path, config path, vectors) of one reference fixture."""
    d = os.path.join(FIXTURES, case)
    return (os.path.join(d, "model.safetensors"), os.path.join(d, "config.json"),
            read_safetensors(os.path.join(d, "vectors.safetensors")))


def nina_cli():
    """The `nina` binary: $NINA, else target/release/nina, else target/debug/nina; None if none is built."""
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    for c in (os.environ.get("NINA"), os.path.join(target, "release", "nina"), os.path.join(target, "debug", "nina"),
              shutil.which("nina")):
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    return None


def cli_error(*args):
    """The message of a failing `nina` command: its stderr line after `error: `."""
    exe = nina_cli()
    if exe is None:
        pytest.skip("no nina binary built (target/debug/nina or $NINA) to compare messages with")
    p = subprocess.run([exe, *args], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode != 0, f"nina {' '.join(args)} should have failed:\n{p.stdout}\n{p.stderr}"
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error: ")]
    assert lines, p.stderr
    return lines[-1][len("error: "):]


_WGPU = {}


def wgpu_policy(model, config=None):
    """The model on the fused WGSL kernels, or a skip when there is no adapter (a failure when
    NINA_REQUIRE_ADAPTER=1, as in tests/run.sh with lavapipe installed)."""
    if "error" in _WGPU:
        _skip_wgpu(_WGPU["error"])
    try:
        return nina.load(model, backend="wgpu", config=config)
    except nina.BackendError as e:
        _WGPU["error"] = str(e)
        _skip_wgpu(str(e))


def _skip_wgpu(msg):
    if os.environ.get("NINA_REQUIRE_ADAPTER") == "1":
        pytest.fail(f"NINA_REQUIRE_ADAPTER=1 but the wgpu path failed: {msg}")
    pytest.skip(f"no wgpu adapter: {msg}")


def close(got, want, tol):
    """max |got - want| / max(1, |want|) <= tol; returns the worst error."""
    want = np.asarray(want, np.float64)
    err = np.abs(np.asarray(got, np.float64) - want) / np.maximum(1.0, np.abs(want))
    worst = float(err.max()) if err.size else 0.0
    assert worst <= tol, f"worst relative error {worst:.3e} > {tol:.0e}"
    return worst


@pytest.fixture(scope="session")
def lasa():
    return nina.load(os.path.join(MODELS, "lasa-mlp.safetensors"), backend="cpu")


@pytest.fixture(scope="session")
def small():
    """mlp-small (no encoder; T=10, D=7, vlm_dim 1024) on the CPU path, with its vectors."""
    model, cfg, v = fixture("mlp-small")
    return nina.load(model, backend="cpu"), v


def write_safetensors(path, tensors, metadata=None):
    """Writes {name: numpy array} (f32, f64, i64) as a safetensors file."""
    names = {np.dtype("<f4"): "F32", np.dtype("<f8"): "F64", np.dtype("<i8"): "I64"}
    header, blobs, off = {}, [], 0
    for k, a in tensors.items():
        a = np.ascontiguousarray(a)
        a = a.astype(a.dtype.newbyteorder("<"))
        b = a.tobytes()
        header[k] = {"dtype": names[a.dtype], "shape": list(a.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)) + h + b"".join(blobs))
