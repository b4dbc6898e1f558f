#!/usr/bin/env python3
"""CI smoke test of the MetaWorld path end to end (issue "MetaWorld MT10 benchmark", item 4).

Starts a real `nina serve` on a free port with a small shipped MT10 model, then runs
tools/metaworld/eval_client.py against it for a few short episodes of one task, and checks that the
protocol worked: the report has every episode, every request got a [1, 1, T, 4] chunk (the client
raises otherwise), latencies were recorded, the server reported its timing, and a seeded `reset`
reproduces the same chunk bit for bit; then runs tools/metaworld/protocol.py (sweep, pick, held out) on
one 20-step episode per phase and checks its reports and summary. With openpi-client installed
(--openpi, the default when it imports), the same episodes run again through openpi's own client against
the server's openpi dialect (`/`), and the two reports must agree episode by episode (seed, success,
length, requests) and in their first chunk, bit for bit. It asserts no success rate: a few 60-step episodes say nothing
about a policy's quality.

    python3 tools/metaworld/smoke_test.py --nina target/debug/nina --model models/mt10-mlp.safetensors
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.append(os.path.dirname(HERE))
import mw_common  # noqa: E402
from nina_client import NinaClient, NinaError, spawn_server, stop_server  # noqa: E402


def run(cmd):
    """Runs a client, showing its output only when it fails."""
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.stdout.write(p.stdout)
        sys.stderr.write(p.stderr)
        raise SystemExit(f"{' '.join(cmd[:2])} failed with exit code {p.returncode}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nina", default="target/debug/nina")
    ap.add_argument("--model", default="models/mt10-mlp.safetensors")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--task", default="reach-v3")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--max-steps", type=int, default=60)
    ap.add_argument("--openpi", choices=["auto", "yes", "no"], default="auto",
                    help="also run the episodes through openpi-client (auto: where it imports)")
    args = ap.parse_args()
    if args.openpi == "auto":
        try:
            import openpi_client  # noqa: F401
            args.openpi = "yes"
        except ImportError:
            print("metaworld smoke test: openpi-client is not installed, its run is skipped")
            args.openpi = "no"

    server, url = spawn_server(args.nina, args.model, args.backend)
    try:
        with NinaClient(url) as c:
            meta = c.metadata()
            cfg, enc = meta["config"], meta["encoder"]
            assert cfg["action_dim"] == 4 and enc["state_dim"] == 39, meta
            assert meta.get("backend"), "metadata names no backend"
            env = mw_common.make_env(args.task, mw_common.EVAL_SEED_BASE)
            obs, _ = env.reset()
            env.close()
            tid = mw_common.mt10_task_ids([args.task])[0]
            chunks = []
            for _ in range(2):
                c.reset(123)
                chunks.append(c.infer(obs=np.asarray(obs, np.float32), task=tid))
            assert chunks[0].shape == (1, 1, cfg["act_window_size"], 4), chunks[0].shape
            assert np.array_equal(chunks[0], chunks[1]), "seeded reset did not reproduce the chunk"
            assert np.all(np.isfinite(chunks[0])) and np.all(np.abs(chunks[0]) <= 1.0)
            try:
                c.infer(obs=np.full(39, np.nan, np.float32), task=tid)
                raise AssertionError("a NaN observation was accepted")
            except NinaError as e:
                assert "obs" in str(e) or "finite" in str(e) or "NaN" in str(e), e
            # The connection survives the error reply.
            assert c.infer(obs=np.asarray(obs, np.float32), task=tid).shape == chunks[0].shape

        out = os.path.join(tempfile.mkdtemp(), "smoke.json")
        t0 = time.time()
        # The clients' own tables are kept out of the log: episodes this short cannot reach the goal, so
        # their 0% success is not a result (shown only if a step fails).
        run([sys.executable, os.path.join(HERE, "eval_client.py"), "--url", url, "--tasks", args.task,
             "--episodes", str(args.episodes), "--max-steps", str(args.max_steps), "--out", out])
        rep = json.load(open(out))
        r = rep["tasks"][args.task]
        assert r["episodes"] == args.episodes, r
        for e in r["per_episode"]:
            assert 0 < e["length"] <= args.max_steps and e["requests"] >= 1, e
        assert r["latency"]["n"] == sum(e["requests"] for e in r["per_episode"]), r["latency"]
        assert r["server_latency"]["n"] == r["latency"]["n"], "server timing missing from replies"
        if args.openpi == "yes":
            # The same episodes through openpi's client: the same report, episode by episode.
            from eval_client import OpenpiClient
            opurl = url.rsplit("/ws", 1)[0] + "/"
            c = OpenpiClient(opurl)
            c.reset(123)
            first = c.infer(obs=np.asarray(obs, np.float32), task=tid)
            assert np.array_equal(first, chunks[0]), "openpi-client's chunk differs from nina's client's"
            c.close()
            out2 = os.path.join(tempfile.mkdtemp(), "smoke-openpi.json")
            run([sys.executable, os.path.join(HERE, "eval_client.py"), "--openpi", opurl, "--tasks", args.task,
                 "--episodes", str(args.episodes), "--max-steps", str(args.max_steps), "--out", out2])
            r2 = json.load(open(out2))["tasks"][args.task]
            assert r2["per_episode"] == r["per_episode"], (r2["per_episode"], r["per_episode"])
            assert r2["server_latency"]["n"] == r2["latency"]["n"], "server timing missing from openpi replies"
        # The protocol driver (sweep on training seeds, pick, held out) on the same binary and model, tiny.
        pdir = tempfile.mkdtemp()
        run([sys.executable, os.path.join(HERE, "protocol.py"), "--nina", args.nina, "--model", args.model,
             "--backend", args.backend, "--name", "smoke", "--out-dir", pdir, "--tasks", args.task,
             "--temperatures", "1,0.5", "--sweep-episodes", "1", "--episodes", "1", "--max-steps", "20"])
        summ = json.load(open(os.path.join(pdir, "smoke-protocol.json")))
        assert summ["pick"] in (1.0, 0.5) and set(summ["sweep"]["mean_success"]) == {"1.0", "0.5"}, summ
        assert summ["sweep"]["seeds"] == "0..0" and summ["heldout"]["seeds"] == f"{mw_common.EVAL_SEED_BASE}..{mw_common.EVAL_SEED_BASE}", summ
        for name in ("smoke-trainseeds1-T1.0.json", "smoke-trainseeds1-T0.5.json", "smoke-T1.0-eval.json"):
            rep = json.load(open(os.path.join(pdir, name)))
            assert rep["tasks"][args.task]["episodes"] == 1 and rep["backend"], name
        assert f"smoke-T{summ['pick']}-eval.json" in os.listdir(pdir), os.listdir(pdir)
        assert all(os.path.isfile(os.path.join(pdir, f)) for f in summ["reports"].values()), summ["reports"]
        print(f"metaworld smoke test passed: {args.episodes} episodes of {args.task} ({args.max_steps} steps each, "
              f"too short to succeed: the plumbing is what is checked) through {url} "
              f"({r['latency']['n']} requests, rtt p50 {r['latency']['median_ms']:.2f} ms, "
              f"{time.time() - t0:.1f} s, backend {rep['backend']})"
              + ("; the same episodes through openpi-client gave the same report" if args.openpi == "yes" else ""))
    finally:
        stop_server(server)
    return 0


if __name__ == "__main__":
    sys.exit(main())
