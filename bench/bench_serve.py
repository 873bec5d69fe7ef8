"""Load test of ``evta serve`` on loopback: throughput and latency, with bad requests mixed in.

Bounded: a fixed number of requests per workload and a wall-clock cap. Two workloads:

* ``online`` — what an RL worker sends each step: the last ``(w-1)s+1`` frames of one environment and
  the one anchor at the newest frame (1 window per request); many workers at once.
* ``episode`` — a whole episode scored at every frame (relabelling over HTTP).

Alongside the good requests, a share of malformed (bad JSON, wrong shape) and unauthenticated requests
is sent; the run checks each was refused (400/401) and that every good answer equals the model's own
prediction. Prints a table and writes ``bench/out/bench_serve.json``.

    .venv/bin/python bench/bench_serve.py [--requests 300] [--concurrency 8] [--time-cap 90]
"""

from __future__ import annotations

import argparse
import http.client
import json
import platform
import threading
import time
from pathlib import Path

import numpy as np
import torch

from evta import Episode
from evta.client import RewardClient
from evta.models.reward_model import ModelConfig, RewardModel
from evta.serve import RewardServer, ServeConfig, encode_array

TOKEN = "bench-token-0123456789abcdef"


def build_model(size: int, text_encoder: str) -> RewardModel:
    torch.manual_seed(0)
    spec = {"main": {"kind": "image", "shape": [size, size, 3]}, "wrist": {"kind": "image", "shape": [size, size, 3]},
            "state": {"kind": "vector", "shape": [8]}}
    return RewardModel(ModelConfig(obs_spec=spec, window=5, stride=2, text_encoder=text_encoder)).eval()


def observations(n: int, size: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"main": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
            "state": rng.normal(size=(n, 8)).astype(np.float32)}


def bad_request(server: RewardServer, kind: int, size: int) -> int:
    conn = http.client.HTTPConnection(*server.httpd.server_address[:2], timeout=30)
    good = {"task": "t", "observations": {k: encode_array(v) for k, v in observations(9, size, 0).items()}}
    if kind == 0:
        body, headers = b"{broken", {"Authorization": f"Bearer {TOKEN}"}
    elif kind == 1:
        good["observations"]["main"]["shape"] = [9, size // 2, size, 3]
        body, headers = json.dumps(good).encode(), {"Authorization": f"Bearer {TOKEN}"}
    else:
        body, headers = json.dumps(good).encode(), {}
    conn.request("POST", "/score", body=body, headers={**headers, "Content-Length": str(len(body))})
    status = conn.getresponse().status
    conn.close()
    return status


def run_workload(server: RewardServer, model: RewardModel, name: str, frames: int, anchors: list[int] | None,
                 requests: int, concurrency: int, size: int, bad_every: int, time_cap: float) -> dict:
    inputs = [observations(frames, size, 1000 + i) for i in range(16)]
    tasks = [f"task {i}" for i in range(4)]
    latencies: list[float] = []
    errors: list[str] = []
    bad_status: list[int] = []
    checked = [0]
    lock = threading.Lock()
    counter = iter(range(requests))
    deadline = time.monotonic() + time_cap
    expected = {}
    for i in range(4):  # reference answers, computed directly by the model
        ep = Episode(task=tasks[i % 4], observations=inputs[i], success=False)
        expected[i] = model.predict(ep, anchors=None if anchors is None else np.asarray(anchors))

    def worker(seed: int) -> None:
        client = RewardClient(server.url, TOKEN, timeout=60)
        while time.monotonic() < deadline:
            with lock:
                i = next(counter, None)
            if i is None:
                return
            if bad_every and i % bad_every == bad_every - 1:
                status = bad_request(server, i % 3, size)
                with lock:
                    bad_status.append(status)
                continue
            started = time.perf_counter()
            try:
                p = client.score(tasks[i % 4], inputs[i % 16], anchors=anchors)
            except Exception as exc:  # recorded and reported, the run goes on
                with lock:
                    errors.append(f"{type(exc).__name__}: {exc}")
                continue
            latency = time.perf_counter() - started
            with lock:
                latencies.append(latency)
                if i % 16 < 4:
                    if not np.allclose(p, expected[i % 16], atol=1e-4):
                        errors.append(f"request {i}: answer differs from the model's prediction")
                    checked[0] += 1

    before = server.metrics.snapshot()
    started = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(s,)) for s in range(concurrency)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - started
    after = server.metrics.snapshot()
    calls = after["model_calls"] - before["model_calls"]
    windows = after["windows_scored"] - before["windows_scored"]
    lat = np.asarray(latencies) * 1000.0
    return {"workload": name, "frames_per_request": frames, "windows_per_request": len(anchors) if anchors else frames,
            "concurrency": concurrency, "good_requests": len(latencies), "wall_s": wall,
            "throughput_rps": len(latencies) / wall, "windows_per_s": windows / wall,
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "model_calls": calls, "mean_requests_per_call": (len(latencies) / calls) if calls else None,
            "bad_requests": len(bad_status), "bad_refused": sum(s in (400, 401) for s in bad_status),
            "answers_checked": checked[0], "errors": errors[:5], "error_count": len(errors),
            "hit_time_cap": time.monotonic() >= deadline}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--requests", type=int, default=300, help="requests per workload (fixed count)")
    parser.add_argument("--concurrency", type=int, default=8, help="client threads")
    parser.add_argument("--time-cap", type=float, default=90.0, help="seconds per workload at most")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--text-encoder", default="hash", choices=("hash", "minilm"))
    parser.add_argument("--max-batch", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--bad-every", type=int, default=10, help="every n-th request is malformed/unauthenticated")
    parser.add_argument("--out", default=str(Path(__file__).parent / "out" / "bench_serve.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = build_model(args.image_size, args.text_encoder)
    config = ServeConfig(max_batch=args.max_batch, batch_wait_ms=2.0)
    rows = []
    with RewardServer(model, "127.0.0.1", 0, token=TOKEN, config=config) as server:
        history = (model.window - 1) * model.stride + 1
        rows.append(run_workload(server, model, "online", history, [history - 1], args.requests, args.concurrency,
                                 args.image_size, args.bad_every, args.time_cap))
        rows.append(run_workload(server, model, "episode", 50, None, max(args.requests // 5, 10),
                                 min(args.concurrency, 4), args.image_size, args.bad_every, args.time_cap))
    header = f"{'workload':<9} {'conc':>4} {'req':>5} {'req/s':>8} {'win/s':>8} {'p50 ms':>8} {'p99 ms':>8} " \
             f"{'req/call':>8} {'bad refused':>11} {'errors':>6}"
    print(header)
    for r in rows:
        print(f"{r['workload']:<9} {r['concurrency']:>4} {r['good_requests']:>5} {r['throughput_rps']:>8.1f} "
              f"{r['windows_per_s']:>8.1f} {r['latency_ms_p50']:>8.1f} {r['latency_ms_p99']:>8.1f} "
              f"{r['mean_requests_per_call'] or 0:>8.2f} {r['bad_refused']:>5}/{r['bad_requests']:<5} "
              f"{r['error_count']:>6}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"image_size": args.image_size, "text_encoder": args.text_encoder, "torch_threads": args.threads,
            "max_batch": args.max_batch, "machine": platform.machine(), "python": platform.python_version(),
            "torch": torch.__version__, "cpus": __import__("os").cpu_count()}
    out.write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    ok = all(r["error_count"] == 0 and r["bad_refused"] == r["bad_requests"] for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
