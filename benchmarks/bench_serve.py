"""Latency and throughput of `collage serve` over loopback against the same call in-process.

    PYTHONPATH=src .venv/bin/python benchmarks/bench_serve.py [--calls 300] [--seconds 5]
        [--kinds lowdim camera] [--threads 1] [--json out.json]

A `cpu`-profile policy (embed 128, 3 layers, frame_stack 5, chunk 5; untrained weights:
speed does not depend on them) with Meta-World's low-dim keys (state 39, ee_pos 3,
gripper 1), and for kind "camera" also one 128x128 RGB camera read by the ResNet at 84².
The server runs in a process of its own (spawned, as `collage serve` would), the clients
in this one; both use `--threads` torch threads.

1. Per call, one client: p50/p99 of `PolicyClient.infer` (pack, send, validate, infer,
   reply, unpack) and of `policy(history, instruction)` in this process, the two
   alternating call by call on the same observations; their ratio; and the overhead of
   serving (a call's loopback time less the server's own inference time).
2. Calls per second with 1 and with 4 clients at once (each its own connection and
   history), for `--seconds` each; the server runs one inference at a time.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import threading
import time
from typing import Any

import numpy as np

INSTRUCTION = "open the drawer"
KEYS = {"state": 39, "ee_pos": 3, "gripper": 1}


def make_policy(kind: str) -> Any:
    import torch

    from collage.policy.config import model_profile
    from collage.policy.rollout import CheckpointPolicy
    from collage.policy.train import PolicySpec
    from collage.policy.windows import Normalizer

    camera = kind == "camera"
    cfg = model_profile(
        "cpu",
        obs_keys=tuple(KEYS),
        cameras=("front",) if camera else (),
        image_size=84 if camera else 0,
    )
    dim = sum(KEYS.values())
    norm = Normalizer(
        np.zeros(dim, np.float32),
        np.ones(dim, np.float32),
        -np.ones(4, np.float32),
        np.ones(4, np.float32),
    )
    rng = np.random.default_rng(0)
    spec = PolicySpec(cfg, dim, 4, norm, "", {INSTRUCTION: rng.normal(size=384).tolist()})
    torch.manual_seed(0)
    return CheckpointPolicy(spec, spec.build_model().state_dict())


def observations(kind: str, n: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(1)
    out = []
    for _ in range(n):
        obs = {k: rng.normal(size=w).astype(np.float32) for k, w in KEYS.items()}
        if kind == "camera":
            obs["image/front"] = rng.integers(0, 256, (128, 128, 3), dtype=np.uint8)
        out.append(obs)
    return out


def _serve(kind: str, threads: int, port_box: Any) -> None:
    import asyncio

    import torch

    from collage.serve.server import PolicyServer

    torch.set_num_threads(threads)
    server = PolicyServer(make_policy(kind), port=0)
    asyncio.run(server.run(on_ready=lambda r: port_box.put(r.port), handle_signals=True))


def _percentiles(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1000
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
    }


def bench(kind: str, calls: int, seconds: float, threads: int) -> dict[str, Any]:
    import torch

    from collage.serve.client import PolicyClient

    torch.set_num_threads(threads)
    obs = observations(kind, 64)
    policy = make_policy(kind)
    ctx = mp.get_context("spawn")
    box = ctx.Queue()
    proc = ctx.Process(target=_serve, args=(kind, threads, box), daemon=True)
    proc.start()
    try:
        port = box.get(timeout=120)
        local, remote, infer_ms = [], [], []
        with PolicyClient("127.0.0.1", port) as client:
            history: list[dict[str, np.ndarray]] = []
            for i in range(10 + calls):
                # Alternating the two, call by call, so the other load on a shared machine
                # weighs on both alike.
                o = obs[i % len(obs)]
                history = [*history, o][-5:]
                t0 = time.perf_counter()
                policy(history, INSTRUCTION)
                t1 = time.perf_counter()
                reply = client.infer({**o, "prompt": INSTRUCTION})
                t2 = time.perf_counter()
                if i >= 10:  # the first ten warm both up
                    local.append(t1 - t0)
                    remote.append(t2 - t1)
                    infer_ms.append(reply["server_timing"]["infer_ms"])

        def throughput(n_clients: int) -> float:
            counts = [0] * n_clients
            go = threading.Barrier(n_clients + 1)
            stop = threading.Event()

            def drive(j: int) -> None:
                with PolicyClient("127.0.0.1", port) as c:
                    c.infer({**obs[0], "prompt": INSTRUCTION})
                    go.wait()
                    i = 0
                    while not stop.is_set():
                        c.infer({**obs[(i + 7 * j) % len(obs)], "prompt": INSTRUCTION})
                        counts[j] += 1
                        i += 1

            ths = [threading.Thread(target=drive, args=(j,)) for j in range(n_clients)]
            for th in ths:
                th.start()
            go.wait()
            t0 = time.perf_counter()
            time.sleep(seconds)
            stop.set()
            for th in ths:
                th.join(60)
            return sum(counts) / (time.perf_counter() - t0)

        rates = {f"calls_per_s_{n}_clients": throughput(n) for n in (1, 4)}
    finally:
        proc.terminate()  # SIGTERM: the server finishes its calls and exits
        proc.join(30)
    loc, rem = _percentiles(local), _percentiles(remote)
    return {
        "kind": kind,
        "in_process": loc,
        "loopback": rem,
        "server_infer_p50_ms": float(np.percentile(infer_ms, 50)),
        # What serving adds to a call: its loopback time less the server's own inference.
        "overhead_p50_ms": float(np.percentile(np.asarray(remote) * 1000 - infer_ms, 50)),
        "ratio_p50": rem["p50_ms"] / loc["p50_ms"],
        "ratio_p99": rem["p99_ms"] / loc["p99_ms"],
        "in_process_calls_per_s": 1000 / loc["mean_ms"],
        **rates,
        "server_exit_code": proc.exitcode,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument(
        "--kinds", nargs="+", default=["lowdim", "camera"], choices=["lowdim", "camera"]
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    results = [bench(k, args.calls, args.seconds, args.threads) for k in args.kinds]
    for r in results:
        loc, rem = r["in_process"], r["loopback"]
        print(
            f"{r['kind']:>7}: in-process p50 {loc['p50_ms']:.2f} ms p99 {loc['p99_ms']:.2f} ms"
            f" | loopback p50 {rem['p50_ms']:.2f} ms p99 {rem['p99_ms']:.2f} ms (server "
            f"infer p50 {r['server_infer_p50_ms']:.2f} ms, overhead p50 "
            f"{r['overhead_p50_ms']:.2f} ms) | ratio p50 {r['ratio_p50']:.2f}x "
            f"p99 {r['ratio_p99']:.2f}x | calls/s in-process {r['in_process_calls_per_s']:.0f},"
            f" 1 client {r['calls_per_s_1_clients']:.0f}, 4 clients "
            f"{r['calls_per_s_4_clients']:.0f} | server exit {r['server_exit_code']}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
