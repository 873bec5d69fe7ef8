"""What two collection workers cost each other: each part of collecting, alone and two processes at once.

    .venv/bin/python bench/bench_contention.py [--task push-v3] [--seconds 4] [--repeats 2]

Two collection workers spend more CPU per stored observation than one (bench_collect.py), so the
two-worker speed-up stays below 2x. This finds which part pays for it: each kind of work runs in one
process alone, then in two processes at once (started together behind a barrier, after their set-up),
and the CPU time per operation of each is compared. Kinds: ``render`` (both cameras of one stored
observation, as collection renders them), ``physics`` (one env step with a random action, no rendering,
resets included), ``stored-step`` (two env steps and one rendered observation, what collection does per
stored observation with frame_skip 2, without the policy and the writer), and two probes of the machine
itself: ``python`` (pure-Python arithmetic: compute on one core) and ``memory`` (copying a 64 MB array:
memory bandwidth). A ratio near 1 means the two cores
work independently for that kind; above 1, the processes share something (caches, memory bandwidth).
Each process's set-up CPU (for the env kinds: building one env, its MT1 layouts and renderer, and one
operation) is reported too: every collection worker pays it once per task it meets.
Writes bench/out/bench_contention.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import os
import time

from _common import BenchOptions, out_option, parse_timing_config
from evta.config import opt, same_as
from evta.results import Column, machine, print_table, write_result

os.environ.setdefault("MUJOCO_GL", "egl")  # also in the spawned workers, which import this module

KINDS = ("python", "memory", "render", "physics", "stored-step")


def _setup(kind: str, task: str, size: int):
    """A callable doing one operation of ``kind`` (built before the clock starts) and one releasing it."""
    import numpy as np

    if kind == "python":
        def op() -> None:
            x = 0
            for i in range(20_000):
                x += i * i
        return op, lambda: None
    if kind == "memory":
        src = np.ones(8 * 1024 * 1024)  # 64 MB, far beyond the caches
        dst = np.empty_like(src)
        return (lambda: np.copyto(dst, src)), lambda: None
    from evta.envs.metaworld import MetaWorldEnv

    env = MetaWorldEnv(task, cameras=("corner", "gripperPOV"), size=size, seed=0,
                       render_every=2 if kind == "stored-step" else 10**9, max_steps=500)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    if kind == "render":
        data = env.sim.data
        renderer = env.renderer

        def op() -> None:
            for camera in env.cameras:
                renderer.render(data, camera)
        return op, env.close

    def step() -> None:
        for _ in range(2 if kind == "stored-step" else 1):
            _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 4))
            if terminated or truncated:
                env.reset()
    return step, env.close


def _worker(kind: str, task: str, size: int, seconds: float, barrier, queue) -> None:
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)  # as collection workers run
    setup0 = time.process_time()
    op, close = _setup(kind, task, size)
    op()  # warm
    setup_cpu = time.process_time() - setup0
    barrier.wait()
    cpu0, wall0, n = time.process_time(), time.perf_counter(), 0
    while time.perf_counter() - wall0 < seconds:
        op()
        n += 1
    queue.put({"ops": n, "cpu_ms_per_op": 1000 * (time.process_time() - cpu0) / n,
               "wall_ms_per_op": 1000 * (time.perf_counter() - wall0) / n, "setup_cpu_s": setup_cpu})
    close()


def run(kind: str, processes: int, args: argparse.Namespace) -> dict:
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(processes), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(kind, args.task, args.size, args.seconds, barrier, queue))
             for _ in range(processes)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
        if p.exitcode:
            raise SystemExit(f"bench_contention: a {kind} worker exited with status {p.exitcode}")
    mean = lambda key: sum(r[key] for r in results) / len(results)  # noqa: E731
    return {"kind": kind, "processes": processes, "ops": [r["ops"] for r in results],
            "cpu_ms_per_op": round(mean("cpu_ms_per_op"), 4), "wall_ms_per_op": round(mean("wall_ms_per_op"), 4),
            "setup_cpu_s": round(mean("setup_cpu_s"), 3)}


@dataclasses.dataclass
class ContentionConfig:
    """The options of ``bench_contention.py``."""

    task: str = opt("push-v3", "MetaWorld task")
    size: int = same_as(BenchOptions, "size")
    kinds: list[str] = opt(list(KINDS), "kinds of work to measure", nargs="+", choices=KINDS)
    seconds: float = opt(4.0, "timed seconds per process and measurement")
    repeats: int = opt(2, "alone / two-at-once alternations per kind")
    out: str = out_option("bench_contention")


def main() -> None:
    args, load = parse_timing_config(ContentionConfig, __doc__, "bench_contention")

    rows = []
    for kind in args.kinds:
        for _ in range(args.repeats):
            for processes in (1, 2):
                rows.append(run(kind, processes, args))
                print(rows[-1], flush=True)
    summary = {}
    for kind in args.kinds:
        cpu = {n: [r["cpu_ms_per_op"] for r in rows if r["kind"] == kind and r["processes"] == n] for n in (1, 2)}
        setup = [r["setup_cpu_s"] for r in rows if r["kind"] == kind]
        summary[kind] = {"alone_cpu_ms": round(min(cpu[1]), 4), "two_cpu_ms": round(min(cpu[2]), 4),
                         "ratio": round(min(cpu[2]) / min(cpu[1]), 3), "setup_cpu_s": round(min(setup), 3)}
    print(f"\nCPU time per operation, alone and two processes at once (best of {args.repeats}); {args.task}, "
          f"{args.size}x{args.size}, one BLAS thread per process")
    table = [{"kind": kind, **s} for kind, s in summary.items()]
    columns = [Column("kind"), Column("alone_cpu_ms", "alone ms", ".3f"), Column("two_cpu_ms", "two at once ms", ".3f"),
               Column("ratio", "ratio", ".2f", "x"), Column("setup_cpu_s", "set-up CPU s", ".2f")]
    print_table(table, columns)
    print("set-up: building what one operation needs (for the env kinds one MetaWorld env with its 50 MT1 layouts "
          "and renderer) and one operation, per process")
    write_result(args.out, "bench_contention", config=vars(args), rows=table, columns=columns,
                 summary={"runs": rows},
                 headline=", ".join(f"{k} {v['ratio']}x" for k, v in summary.items())
                 + " CPU per operation, two processes at once vs one", machine_info=machine(load))

if __name__ == "__main__":
    main()
