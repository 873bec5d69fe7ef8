"""Run every benchmark, one after the other, and print one summary table.

    .venv/bin/python bench/run_all.py [--quick] [--only scoring training ...] [--skip collect]

Each benchmark is its own process (so one's memory and threads do not leak into the next) and writes its
own bench/out/<name>.json in the one result schema (:mod:`evta.results`); this script reads each one's goal,
headline and whether the goal was met from there, and writes bench/out/run_all.json (the same schema) with
them, each one's exit status and wall time. ``--quick`` passes smaller sizes (a smoke run, minutes; the ratios are
noisier). Benchmarks by other engineers (bench_collect.py, bench_wrapper.py) run when present.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

from _common import parse_timing_config
from evta.config import opt
from evta.results import Column, machine, print_table, read_result, write_result

HERE = Path(__file__).resolve().parent
OUT = HERE / "out"

# name -> (script, full args, quick args)
BENCHES: dict[str, tuple[str, list[str], list[str]]] = {
    "scoring": ("bench_scoring.py", [], ["--windows", "5", "--repeats", "3"]),
    "training": ("bench_training.py", [], ["--steps", "3", "--repeats", "1", "--chunks", "8"]),
    "td_vs_mc": ("bench_td_vs_mc.py", [], ["--steps", "3", "--repeats", "2"]),
    "memory": ("bench_memory.py", [], ["--episodes", "10", "100", "--steps", "6"]),
    "flops": ("bench_flops.py", [], ["--steps", "3"]),
    # the `demo` preset's six tasks at 8 episodes each, twice: closer to a main-job split than the default
    "collect": ("bench_collect.py", ["--tasks", "demo", "--episodes", "8", "--repeats", "2"], ["--episodes", "3"]),
    "contention": ("bench_contention.py", [], ["--seconds", "1", "--repeats", "1"]),
    "wrapper": ("bench_wrapper.py", [], ["--steps", "20"]),
    "render": ("bench_render.py", [], ["--renders", "20"]),
    "encoder": ("bench_encoder.py", [], ["--images", "64", "--repeats", "2"]),
    "conv_width": ("bench_conv_width.py", [], ["--steps", "2", "--repeats", "1"]),
}


def headline(result: dict) -> tuple[str, str, str]:
    """(goal, measured, met) of any result in the one schema (:mod:`evta.results`)."""
    goal_met = result["goal_met"]
    return result["goal"] or "report", result["headline"], "-" if goal_met is None else str(goal_met)


@dataclasses.dataclass
class RunAllConfig:
    """The options of ``run_all.py``."""

    quick: bool = opt(False, "smaller sizes: a smoke run")
    only: list[str] | None = opt(None, "run only these benchmarks", nargs="+", choices=list(BENCHES))
    skip: list[str] = opt([], "leave these benchmarks out", nargs="+", choices=list(BENCHES))


def main() -> None:
    args, load_at_start = parse_timing_config(RunAllConfig, __doc__, "run_all")

    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    env.setdefault("MUJOCO_GL", "egl")
    results = []
    for name, (script, full, quick) in BENCHES.items():
        if (args.only and name not in args.only) or name in args.skip:
            continue
        path = HERE / script
        if not path.exists():
            results.append({"name": name, "status": "absent"})
            print(f"== {name}: {script} not present, skipped", flush=True)
            continue
        out = OUT / f"{path.stem}.json"
        print(f"== {name}: {script} {' '.join(quick if args.quick else full)}", flush=True)
        start = time.perf_counter()
        before = out.stat().st_mtime if out.exists() else 0.0
        # this run checked the load once; the benchmarks run one after the other and each records its own
        # start (the previous one is still in the 1-minute average, so it would refuse on its own)
        rc = subprocess.call([sys.executable, str(path), *(quick if args.quick else full), "--busy-ok"], env=env,
                             cwd=HERE.parent)
        wall = time.perf_counter() - start
        row = {"name": name, "script": script, "rc": rc, "wall_s": round(wall, 1)}
        if rc == 0 and out.exists() and out.stat().st_mtime > before:
            try:
                row["goal"], row["measured"], row["met"] = headline(read_result(out))
            except ValueError as exc:
                row["goal"], row["measured"], row["met"] = "?", f"unreadable JSON ({exc})", "?"
        else:
            row["status"] = "failed" if rc else "no fresh JSON"
        results.append(row)

    columns = [Column("name", "benchmark"), Column("rc"), Column("wall_s", "wall s", ".1f"), Column("met", "goal met"),
               Column("measured"), Column("goal")]
    print_table([{**r, "met": r.get("met", r.get("status", "?"))} for r in results], columns, title="")
    write_result(OUT / "run_all.json", "run_all", config=vars(args), rows=results, columns=columns,
                 headline=f"{sum(r.get('rc') == 0 for r in results)} of {len(results)} benchmarks ran",
                 machine_info=machine(load_at_start))
    sys.exit(1 if any(r.get("rc") for r in results) else 0)


if __name__ == "__main__":
    main()
