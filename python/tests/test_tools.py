"""The project's tools that use the package: tools/metaworld/eval_client.py --in-process gives the episodes and
the report that the server mode gives against a real `nina serve` on the same model (the policy's noise stream
plays the connection's). Skipped where MetaWorld, the client's packages or a `nina` binary are missing."""
import json
import os
import subprocess
import sys
import tempfile

import pytest

from conftest import MODELS, ROOT, nina_cli

EVAL = os.path.join(ROOT, "tools", "metaworld", "eval_client.py")


def test_eval_client_in_process_matches_the_server():
    for m in ("metaworld", "msgpack", "websockets"):
        pytest.importorskip(m, reason=f"{m} is not installed here (tools/requirements.txt)")
    exe = nina_cli()
    if exe is None:
        pytest.skip("no nina binary built (target/debug/nina or $NINA) to serve the model")
    sys.path.insert(0, os.path.join(ROOT, "tools"))
    from nina_client import spawn_server, stop_server
    model = os.path.join(MODELS, "mt10-mlp.safetensors")
    d = tempfile.mkdtemp()
    args = ["--tasks", "reach-v3", "--episodes", "2", "--max-steps", "30"]
    server, url = spawn_server(exe, model, "cpu")
    try:
        for name, mode in (("server", ["--url", url]), ("in-process", ["--in-process", model, "--backend", "cpu"])):
            subprocess.run([sys.executable, EVAL, *mode, *args, "--out", os.path.join(d, name + ".json")], check=True,
                           capture_output=True, text=True, timeout=600)
    finally:
        stop_server(server)
    with open(os.path.join(d, "server.json")) as f:
        srv = json.load(f)
    with open(os.path.join(d, "in-process.json")) as f:
        inp = json.load(f)
    assert sorted(srv) == sorted(inp)                    # the same report format
    assert inp["url"] == f"in-process:{model}" and inp["backend"] == srv["backend"] == "cpu on the CPU"
    assert inp["model"] == srv["model"] and inp["config"] == srv["config"]
    a, b = srv["tasks"]["reach-v3"], inp["tasks"]["reach-v3"]
    assert a["per_episode"] == b["per_episode"]          # the same chunks, so the same episodes
    assert b["latency"]["n"] == b["server_latency"]["n"] == sum(e["requests"] for e in b["per_episode"])
