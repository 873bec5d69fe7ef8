"""Load test of ``evta serve`` on loopback: good clients' throughput, latency and answers, with hostile clients mixed in.

Bounded: a fixed number of requests per workload, a fixed number of hostile clients of each kind, and
wall-clock caps (``--time-cap`` for the good load, ``--hostile-cap`` for each hostile client). Two
workloads of good clients:

* ``online`` — what an RL worker sends each step: the last ``(w-1)s+1`` frames of one environment and
  the one anchor at the newest frame (1 window per request); many workers at once.
* ``episode`` — a whole episode scored at every frame (relabelling over HTTP).

Alongside the good requests, every ``--bad-every``-th request is malformed (bad JSON, wrong shape) or
unauthenticated and must be refused (400/401); and during each workload ``--hostile`` clients of each
hostile kind run:

* ``slow_headers`` — sends a request's headers one byte every ``--trickle-s`` seconds;
* ``slow_body`` — complete headers with the token, then the body one byte at a time;
* ``unauth_large`` — no token, ``Content-Length`` of ``--large-mib`` MiB, the body as fast as the server takes it;
* ``nested_json`` — a body of 100,000 nested ``[``;
* ``huge_task`` — a valid request whose ``task`` string is 7 MiB.

Reported: per hostile kind how each was refused (``HTTP <status>``, ``closed``, ``reset``, or ``open at
cap``) and how fast; the server's resident memory (``VmRSS``; peak ``VmHWM``) before and after; the good
requests' throughput, p50/p99 latency, wrong answers and errors. Prints tables and writes
``bench/out/bench_serve.json``.

Which server:

* default: this tree's server, in this process (its memory then includes the load generator's);
* ``--server-src DIR``: ``evta serve`` run from ``DIR`` (a ``src`` folder) in its own process, on the
  bench's model, so the same load can be aimed at another version of the server, e.g. the previous
  commit's from a git worktree::

      git worktree add /tmp/evta-prev HEAD~1
      .venv/bin/python bench/bench_serve.py --server-src /tmp/evta-prev/src --out bench/out/bench_serve_prev.json
      .venv/bin/python bench/bench_serve.py --server-src src --server-args="--header-timeout 5 --body-timeout 10"

* ``--url URL``: a server already running, started on the model that ``--write-model DIR`` writes (with
  ``DIR/token`` as its ``--token-file``); ``--server-pid`` lets the bench read its memory.

    .venv/bin/python bench/bench_serve.py [--requests 300] [--concurrency 8] [--time-cap 90] [--hostile 2]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import http.client
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import torch

from _common import BUSY_OK_HELP, BenchOptions, out_option, require_idle
from evta import Episode
from evta.config import opt, same_as
from evta.models.reward_model import ModelConfig, RewardModel
from evta.results import Column, fmt, machine, parse_config, print_table, write_result
from evta.serve.client import RewardClient
from evta.serve.server import encode_array

TOKEN = "bench-token-0123456789abcdef"
HOSTILE_KINDS = ("slow_headers", "slow_body", "unauth_large", "nested_json", "huge_task")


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


def memory_mb(pid: int | str = "self") -> dict[str, float | None]:
    """Resident memory (``VmRSS``) and its peak (``VmHWM``) in MB, from ``/proc/<pid>/status``."""
    out: dict[str, float | None] = {"rss_mb": None, "peak_mb": None}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out["rss_mb" if key == "VmRSS" else "peak_mb"] = int(value.split()[0]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return out


# ---------------------------------------------------------------------------------------------- servers
class Target:
    """Where the load goes: ``url``, the server's ``pid`` (for its memory, when known), and ``close()``."""

    def __init__(self, url: str, pid: int | str | None, close=lambda: None, log: Path | None = None):
        parts = urlsplit(url)
        self.url, self.pid, self.close, self.log = url, pid, close, log
        self.address = (parts.hostname, parts.port)

    def memory(self) -> dict[str, float | None]:
        return memory_mb(self.pid) if self.pid is not None else {"rss_mb": None, "peak_mb": None}


def in_process_server(model: RewardModel, args: argparse.Namespace) -> Target:
    from evta.serve.server import RewardServer, ServeConfig

    config = ServeConfig(max_batch=args.max_batch, batch_wait_ms=2.0, header_timeout_s=args.header_timeout,
                         body_timeout_s=args.body_timeout)
    server = RewardServer(model, "127.0.0.1", 0, token=TOKEN, config=config).start()
    return Target(server.url, "self", server.stop)


def write_model(model: RewardModel, directory: Path) -> Path:
    """The bench's model as a checkpoint, and ``directory/token`` for the server's ``--token-file``."""
    model.save_pretrained(directory)
    (directory / "token").write_text(TOKEN + "\n")
    return directory


def subprocess_server(model: RewardModel, args: argparse.Namespace, workdir: Path) -> Target:
    """``evta serve`` from ``args.server_src`` in its own process; its log goes to a file (a server that
    logs a traceback per dropped client must not block on a full pipe)."""
    directory = write_model(model, workdir / "model")
    log = workdir / "server.log"
    src = str(Path(args.server_src).resolve())
    command = [sys.executable, "-c", "import sys; from evta.cli import main; sys.exit(main())", "serve",
               "--model", str(directory), "--port", "0", "--token-file", str(directory / "token"),
               "--max-batch", str(args.max_batch), "--batch-wait-ms", "2", *args.server_args.split()]
    env = {**os.environ, "PYTHONPATH": src}
    with open(log, "w") as handle:
        proc = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + 120
    url = None
    while url is None and time.monotonic() < deadline and proc.poll() is None:
        for line in log.read_text().splitlines():
            if line.startswith("evta serve:") and " on " in line:
                url = line.split(" on ")[1].split(" ")[0]
        time.sleep(0.2)
    if url is None:
        proc.kill()
        raise SystemExit(f"bench_serve: the server from {src} did not start:\n{log.read_text()[-2000:]}")

    def close() -> None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()

    return Target(url, proc.pid, close, log)


# ---------------------------------------------------------------------------------------------- clients
def post(target: Target, body: bytes, token: str | None = TOKEN, timeout: float = 30) -> int:
    conn = http.client.HTTPConnection(*target.address, timeout=timeout)
    headers = {"Content-Type": "application/json", "Content-Length": str(len(body))}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    try:
        conn.request("POST", "/score", body=body, headers=headers)
        return conn.getresponse().status
    finally:
        conn.close()


def bad_request(target: Target, kind: int, size: int) -> int:
    good = {"task": "t", "observations": {k: encode_array(v) for k, v in observations(9, size, 0).items()}}
    if kind == 0:
        return post(target, b"{broken")
    if kind == 1:
        good["observations"]["main"]["shape"] = [9, size // 2, size, 3]
        return post(target, json.dumps(good).encode())
    return post(target, json.dumps(good).encode(), token=None)


def request_head(length: int | None, token: str | None) -> bytes:
    lines = ["POST /score HTTP/1.1", "Host: bench", "Content-Type: application/json"]
    if length is not None:
        lines.append(f"Content-Length: {length}")
    if token:
        lines.append(f"Authorization: Bearer {token}")
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def watch(sock: socket.socket, started: float, cap: float, trickle: bytes = b"",
          every: float = 0.5) -> tuple[str, float]:
    """Read until the server answers or closes (sending ``trickle`` every ``every`` s meanwhile):
    ``(outcome, seconds since started)``; the outcome is ``HTTP <status>``, ``closed``, ``reset`` or
    ``open at cap``."""
    received = b""
    try:
        while time.monotonic() - started < cap:
            if trickle:
                sock.sendall(trickle)
            if select.select([sock], [], [], every if trickle else min(every, 0.1))[0]:
                data = sock.recv(65536)
                if not data:
                    break
                received += data
                if b"\r\n" in received:
                    break
        else:
            return "open at cap", time.monotonic() - started
    except OSError:
        if not received:
            return "reset", time.monotonic() - started
    elapsed = time.monotonic() - started
    if received.startswith(b"HTTP/"):
        return f"HTTP {received.split()[1].decode(errors='replace')}", elapsed
    return "closed", elapsed


def hostile_client(target: Target, kind: str, args: argparse.Namespace, huge_body: bytes) -> dict:
    started = time.monotonic()
    cap = args.hostile_cap
    extra: dict = {}
    try:
        sock = socket.create_connection(target.address, timeout=cap)
    except OSError as exc:
        return {"outcome": f"connect failed ({type(exc).__name__})", "seconds": time.monotonic() - started}
    try:
        if kind == "slow_headers":
            sock.sendall(b"POST /score HTTP/1.1\r\nHost: bench\r\n")
            outcome, seconds = watch(sock, started, cap, trickle=b"X", every=args.trickle_s)
        elif kind == "slow_body":
            sock.sendall(request_head(100_000, TOKEN) + b"{")
            outcome, seconds = watch(sock, started, cap, trickle=b" ", every=args.trickle_s)
        elif kind == "unauth_large":
            total = args.large_mib * 1024 * 1024
            sent = [0]

            def send_body() -> None:  # as fast as the server takes it
                chunk = b" " * (1024 * 1024)
                try:
                    while sent[0] < total and time.monotonic() - started < cap:
                        sock.sendall(chunk)
                        sent[0] += len(chunk)
                except OSError:
                    pass

            sock.sendall(request_head(total, None))
            sender = threading.Thread(target=send_body, daemon=True)
            sender.start()
            outcome, seconds = watch(sock, started, cap)
            with contextlib.suppress(OSError):  # stops the sender
                sock.shutdown(socket.SHUT_RDWR)
            sender.join(timeout=cap)
            extra["body_mib_sent"] = round(sent[0] / 2**20, 1)
        elif kind == "nested_json":
            body = b"[" * 100_000
            sock.sendall(request_head(len(body), TOKEN) + body)
            outcome, seconds = watch(sock, started, cap)
        elif kind == "huge_task":
            sock.sendall(request_head(len(huge_body), TOKEN) + huge_body)
            outcome, seconds = watch(sock, started, cap)
        else:
            raise ValueError(kind)
    except OSError as exc:
        outcome, seconds = f"reset ({type(exc).__name__})", time.monotonic() - started
    finally:
        sock.close()
    return {"outcome": outcome, "seconds": seconds, **extra}


REFUSED = {"slow_headers": ("closed", "reset", "HTTP 408"), "slow_body": ("closed", "reset", "HTTP 408"),
           "unauth_large": ("HTTP 401", "HTTP 413", "closed", "reset"),
           "nested_json": ("HTTP 400", "HTTP 413"), "huge_task": ("HTTP 400", "HTTP 413")}


def summarise_hostile(kind: str, runs: list[dict]) -> dict:
    outcomes: dict[str, int] = {}
    for run in runs:
        outcomes[run["outcome"]] = outcomes.get(run["outcome"], 0) + 1
    seconds = np.asarray([run["seconds"] for run in runs])
    refused = sum(any(run["outcome"].startswith(r) for r in REFUSED[kind]) for run in runs)
    row = {"kind": kind, "count": len(runs), "refused": refused, "outcomes": outcomes,
           "seconds_p50": float(np.median(seconds)) if seconds.size else None,
           "seconds_max": float(seconds.max()) if seconds.size else None}
    sent = [run["body_mib_sent"] for run in runs if "body_mib_sent" in run]
    if sent:
        row["body_mib_sent_max"] = max(sent)
    return row


def run_workload(target: Target, model: RewardModel, name: str, frames: int, anchors: list[int] | None,
                 requests: int, concurrency: int, args: argparse.Namespace) -> dict:
    size = args.image_size
    inputs = [observations(frames, size, 1000 + i) for i in range(16)]
    tasks = [f"task {i}" for i in range(4)]
    latencies: list[float] = []
    errors: list[str] = []
    wrong: list[str] = []
    bad_status: list[int] = []
    checked = [0]
    lock = threading.Lock()
    counter = iter(range(requests))
    deadline = time.monotonic() + args.time_cap
    expected = {}
    for i in range(4):  # reference answers, computed directly by the model
        ep = Episode(task=tasks[i % 4], observations=inputs[i], success=False)
        expected[i] = model.predict(ep, anchors=None if anchors is None else np.asarray(anchors))

    def worker() -> None:
        client = RewardClient(target.url, TOKEN, timeout=60)
        while time.monotonic() < deadline:
            with lock:
                i = next(counter, None)
            if i is None:
                return
            if args.bad_every and i % args.bad_every == args.bad_every - 1:
                try:
                    status = bad_request(target, i % 3, size)
                except OSError:
                    status = -1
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
                        wrong.append(f"request {i}: answer differs from the model's prediction")
                    checked[0] += 1

    huge = {"task": "x" * (7 * 1024 * 1024),
            "observations": {k: encode_array(v) for k, v in observations(9, size, 1).items()}}
    huge_body = json.dumps(huge).encode()
    hostile_runs: dict[str, list[dict]] = {kind: [] for kind in HOSTILE_KINDS}

    def hostile(kind: str, delay: float) -> None:
        time.sleep(delay)
        result = hostile_client(target, kind, args, huge_body)
        with lock:
            hostile_runs[kind].append(result)

    client = RewardClient(target.url, TOKEN, timeout=60)
    for i in range(args.warmup):  # the first answers grow the model's and the allocator's buffers: not counted
        client.score(tasks[i % 4], inputs[i % 16], anchors=anchors)
    before = client.metrics()
    memory_before = target.memory()
    started = time.perf_counter()
    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    hostiles = [threading.Thread(target=hostile, args=(kind, 0.2 * j), daemon=True)
                for j in range(args.hostile) for kind in args.hostile_kinds]
    for t in threads + hostiles:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - started
    for t in hostiles:
        t.join(timeout=args.hostile_cap + 30)
    memory_after = target.memory()
    after = client.metrics()
    calls = after["model_calls"] - before["model_calls"]
    windows = after["windows_scored"] - before["windows_scored"]
    lat = np.asarray(latencies) * 1000.0
    return {"workload": name, "frames_per_request": frames, "windows_per_request": len(anchors) if anchors else frames,
            "concurrency": concurrency, "good_requests": len(latencies), "wall_s": wall,
            "throughput_rps": len(latencies) / wall, "windows_per_s": windows / wall,
            "latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
            "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
            "model_calls": calls, "mean_requests_per_call": (len(latencies) / calls) if calls else None,
            # the server's own timing of its model calls: percentiles over its recent calls (this workload's
            # and those before it, the warm-up included)
            "model_call_ms_p50": after.get("model_call_ms", {}).get("p50"),
            "score_stages_ms": after.get("score_stages_ms"),  # the same window; absent from older servers
            "bad_requests": len(bad_status), "bad_refused": sum(s in (400, 401) for s in bad_status),
            "answers_checked": checked[0], "wrong_answers": len(wrong), "errors": errors[:5],
            "error_count": len(errors), "hit_time_cap": time.monotonic() >= deadline,
            "memory_before": memory_before, "memory_after": memory_after,
            "hostile": [summarise_hostile(kind, hostile_runs[kind]) for kind in HOSTILE_KINDS]}


@dataclasses.dataclass
class ServeConfig:
    """The options of ``bench_serve.py``."""

    requests: int = opt(300, "requests per workload (fixed count)")
    concurrency: int = opt(8, "client threads")
    time_cap: float = opt(90.0, "seconds per workload at most")
    image_size: int = same_as(BenchOptions, "size")
    text_encoder: str = opt("hash", "task-text encoder of the bench's model", choices=("hash", "minilm"))
    max_batch: int = opt(64, "windows per model call at most (the server's batcher)")
    threads: int = same_as(BenchOptions, "threads")
    bad_every: int = opt(10, "every n-th request is malformed/unauthenticated")
    hostile: int = opt(2, "hostile clients of each kind per workload")
    hostile_kinds: list[str] = opt(list(HOSTILE_KINDS), "which hostile kinds run (e.g. only unauth_large, to read the memory they cost)", nargs="+", choices=HOSTILE_KINDS)
    warmup: int = opt(16, "good requests sent one by one before the workload (and its memory reading) starts")
    hostile_cap: float = opt(20.0, "seconds a hostile client waits at most")
    trickle_s: float = opt(0.5, "seconds between a slow client's bytes")
    large_mib: int = opt(60, "declared body size of unauth_large")
    header_timeout: float = opt(5.0, "in-process server's header timeout")
    body_timeout: float = opt(10.0, "in-process server's body timeout")
    server_src: str | None = opt(None, "run `evta serve` from this src folder in its own process (e.g. an earlier commit's)")
    server_args: str = opt("", "extra `evta serve` flags for --server-src")
    url: str | None = opt(None, "aim at a server already running (see --write-model)")
    server_pid: int | None = opt(None, "with --url: the server's pid, for its memory")
    write_model: str | None = opt(None, "write the bench's model and token to this folder for a server started by hand, and exit")
    out: str = out_option("bench_serve")
    busy_ok: bool = opt(False, BUSY_OK_HELP)


def main() -> int:
    args = parse_config(ServeConfig, __doc__)
    torch.set_num_threads(args.threads)
    model = build_model(args.image_size, args.text_encoder)
    if args.write_model:
        directory = write_model(model, Path(args.write_model))
        print(f"wrote {directory}: evta serve --model {directory} --token-file {directory / 'token'}")
        return 0
    load_at_start = require_idle(args, 'bench_serve')
    with tempfile.TemporaryDirectory(prefix="bench-serve-") as workdir:
        if args.url:
            target, server = Target(args.url, args.server_pid), f"url {args.url}"
        elif args.server_src:
            target, server = subprocess_server(model, args, Path(workdir)), f"subprocess from {args.server_src}"
        else:
            target, server = in_process_server(model, args), "in-process"
        rows = []
        try:
            history = (model.window - 1) * model.stride + 1
            rows.append(run_workload(target, model, "online", history, [history - 1], args.requests,
                                     args.concurrency, args))
            rows.append(run_workload(target, model, "episode", 50, None, max(args.requests // 5, 10),
                                     min(args.concurrency, 4), args))
            log_lines = tracebacks = None
            if target.log is not None:
                text = target.log.read_text(errors="replace")
                log_lines, tracebacks = text.count("\n"), text.count("Traceback")
        finally:
            target.close()
    print(f"server: {server}")
    for r in rows:
        r["rss_mb_before"], r["rss_mb_after"] = r["memory_before"]["rss_mb"], r["memory_after"]["rss_mb"]
    columns = [Column("workload"), Column("concurrency", "conc"), Column("good_requests", "req"),
               Column("throughput_rps", "req/s", ".1f"), Column("windows_per_s", "win/s", ".1f"),
               Column("latency_ms_p50", "p50 ms"), Column("latency_ms_p99", "p99 ms"),
               Column("mean_requests_per_call", "req/call", ".2f"), Column("model_call_ms_p50", "call ms"),
               Column("bad_refused", "bad refused"), Column("bad_requests", "of bad"), Column("wrong_answers", "wrong"),
               Column("error_count", "errors"), Column("rss_mb_before", "RSS MB before", ".0f"),
               Column("rss_mb_after", "after", ".0f")]
    print_table(rows, columns)
    hostile = [{"workload": r["workload"], **h, "outcomes": ", ".join(f"{k} x{v}" for k, v in sorted(h["outcomes"].items()))}
               for r in rows for h in r["hostile"]]
    print_table(hostile, [Column("workload"), Column("kind", "hostile kind"), Column("refused"), Column("count", "of"),
                          Column("seconds_p50", "p50 s", ".2f"), Column("seconds_max", "max s", ".2f"),
                          Column("body_mib_sent_max", "body MiB sent"), Column("outcomes")], title="")
    if log_lines is not None:
        print(f"\nserver log: {log_lines} lines, {tracebacks} tracebacks")
    config = {**vars(args), "server": server, "in_process_timeouts_s": None if (args.url or args.server_src) else
              {"header": args.header_timeout, "body": args.body_timeout}}
    online = next(r for r in rows if r["workload"] == "online")
    write_result(args.out, "bench_serve", config=config, rows=rows, columns=columns,
                 summary={"server_log_lines": log_lines, "server_log_tracebacks": tracebacks},
                 headline=f"online {online['throughput_rps']:.1f} req/s, p50 {fmt(online['latency_ms_p50'])} ms",
                 machine_info=machine(load_at_start, args.threads))
    ok = all(r["error_count"] == 0 and r["wrong_answers"] == 0 and r["bad_refused"] == r["bad_requests"]
             for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
