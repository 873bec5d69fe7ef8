"""Collection throughput, 1 vs N worker processes, measured side by side in one run.

    .venv/bin/python bench/bench_collect.py [--tasks push-v3 drawer-close-v3] [--episodes 6] [--repeats 1]

Observations/s counts stored observations (two cameras at 64x64 + state, every ``--frame-skip``-th step stored
and rendered, 2 as in the main job). Two rates:
``wall`` is everything the user waits for (worker start-up, env construction, compression, writing);
``steady`` is the rate between the first and the last episode landing in the store (file mtimes), i.e.
without process start-up. CPU time per observation (parent + workers) is reported too: it does not
depend on how busy the machine is, and the parent's share (the single writer compresses every
episode) bounds the speed-up: with N workers on N cores it is at most total / max(parent, total / N). ``1st ep s``
is the time to the first stored episode (worker start-up, env construction, one episode). Runs alternate
1, N, 1, N, ... The benchmark refuses to time on a busy machine (``--busy-ok`` overrides).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import tempfile
import time
from pathlib import Path

from _common import BenchOptions, out_option, parse_timing_config
from evta.config import opt, same_as
from evta.results import Column, machine, print_table, write_result

os.environ.setdefault("MUJOCO_GL", "egl")
GOAL_SPEEDUP = 1.8
GOAL = f"2 workers / 1 worker >= {GOAL_SPEEDUP}x (wall time)"

from evta.data.collect import collect  # noqa: E402
from evta.envs.tasks import resolve_tasks  # noqa: E402


def _cpu() -> tuple[float, float]:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def one_run(root: Path, workers: int, args: argparse.Namespace) -> dict:
    path = root / f"w{workers}-{time.time_ns()}"
    cpu_parent0, cpu_children0 = _cpu()
    start, wall_start = time.perf_counter(), time.time()
    store = collect(path, args.tasks, policy="noisy", episodes_per_task=args.episodes, seed=args.seed,
                    workers=workers, frame_skip=args.frame_skip, cameras=("corner", "gripperPOV"), size=args.size,
                    max_steps=args.max_steps, progress=False)
    wall = time.perf_counter() - start
    cpu_parent1, cpu_children1 = _cpu()  # pool workers are joined (reaped) when collect returns
    parent_cpu, worker_cpu = cpu_parent1 - cpu_parent0, cpu_children1 - cpu_children0
    frames = [r["num_frames"] for r in store.records]
    mtimes = [(path / "episodes" / r["file"]).stat().st_mtime for r in store.records]
    span = max(mtimes) - min(mtimes)
    first = min(mtimes) - wall_start  # worker start-up, env construction and the first episode
    steady = sum(frames[1:]) / span if span > 0 else float("nan")
    return {"workers": workers, "episodes": len(frames), "observations": sum(frames), "wall_s": round(wall, 2),
            "first_episode_s": round(first, 2), "obs_per_s_wall": round(sum(frames) / wall, 1), "obs_per_s_steady": round(steady, 1),
            "parent_cpu_s": round(parent_cpu, 2), "worker_cpu_s": round(worker_cpu, 2),
            "cpu_ms_per_obs": round(1000 * (parent_cpu + worker_cpu) / sum(frames), 2),
            "parent_cpu_ms_per_obs": round(1000 * parent_cpu / sum(frames), 2)}


@dataclasses.dataclass
class CollectConfig:
    """The options of ``bench_collect.py``."""

    tasks: list[str] = opt(["push-v3", "drawer-close-v3"], "MetaWorld env names or presets (demo, full ...)", nargs="+")
    episodes: int = opt(6, "episodes per task per run")
    workers: int = opt(2, "the parallel setting compared with 1")
    size: int = same_as(BenchOptions, "size")
    frame_skip: int = same_as(BenchOptions, "frame_skip")
    seed: int = same_as(BenchOptions, "seed")
    repeats: int = same_as(BenchOptions, "repeats", default=1)
    max_steps: int | None = opt(None, "episode cap (default: the noise schedule's per task; a small cap is a smoke run)")
    out: str = out_option("bench_collect")


def main() -> None:
    args, load_at_start = parse_timing_config(CollectConfig, __doc__, "bench_collect")
    args.tasks = resolve_tasks(args.tasks)  # as collect() expands them, so the JSON names the tasks run

    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            for workers in (1, args.workers):
                runs.append(one_run(Path(tmp), workers, args))
                print(runs[-1], flush=True)

    def mean(workers: int, key: str) -> float:
        vals = [r[key] for r in runs if r["workers"] == workers]
        return sum(vals) / len(vals)

    summary = {k: round(mean(args.workers, k) / mean(1, k), 2) for k in ("obs_per_s_wall", "obs_per_s_steady")}
    # What the measured CPU costs allow on an idle machine with one core per worker.
    total_n, parent_n = mean(args.workers, "cpu_ms_per_obs"), mean(args.workers, "parent_cpu_ms_per_obs")
    summary["projected_idle_cores"] = round(mean(1, "cpu_ms_per_obs") / max(parent_n, total_n / args.workers), 2)
    columns = [Column("workers"), Column("episodes"), Column("observations", "obs"), Column("wall_s", "wall s", ".1f"),
               Column("first_episode_s", "1st ep s", ".1f"), Column("obs_per_s_wall", "obs/s wall", ".1f"),
               Column("obs_per_s_steady", "obs/s steady", ".1f"), Column("cpu_ms_per_obs", "cpu ms/obs", ".2f"),
               Column("parent_cpu_ms_per_obs", "parent ms/obs", ".2f")]
    print_table(runs, columns, title="")
    print(f"speed-up {args.workers} vs 1 worker: wall {summary['obs_per_s_wall']}x, "
          f"steady {summary['obs_per_s_steady']}x; from CPU time on {args.workers} idle cores "
          f"{summary['projected_idle_cores']}x ({GOAL})")
    write_result(args.out, "bench_collect", config={**vars(args), "cameras": ["corner", "gripperPOV"]}, rows=runs,
                 columns=columns, summary=summary, goal=GOAL, goal_met=summary["obs_per_s_wall"] >= GOAL_SPEEDUP,
                 headline=f"wall {summary['obs_per_s_wall']}x, steady {summary['obs_per_s_steady']}x",
                 machine_info=machine(load_at_start))

if __name__ == "__main__":
    main()
