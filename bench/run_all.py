"""Run every benchmark, one after the other, and print one summary table.

    .venv/bin/python bench/run_all.py [--quick] [--only scoring training ...] [--skip collect]

Each benchmark is its own process (so one's memory and threads do not leak into the next) and writes its
own bench/out/<name>.json; this script then writes bench/out/run_all.json with each one's goal, headline
number, exit status and wall time. ``--quick`` passes smaller sizes (a smoke run, minutes; the ratios are
noisier). Benchmarks by other engineers (bench_collect.py, bench_wrapper.py) run when present.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from _common import machine, parse_timing_args

HERE = Path(__file__).resolve().parent
OUT = HERE / "out"

# name -> (script, full args, quick args, how to read the headline from its JSON)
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


def headline(name: str, data: dict) -> tuple[str, str, str]:
    """(goal, measured, met) from a benchmark's JSON, whatever its author called the fields."""
    goal = str(data.get("goal", ""))
    if name == "scoring":
        s = data["summary"]
        return goal, f"{s['speedup_w5']}x (FLOP ceiling {s['flop_ceiling_w5']}x)", str(data.get("goal_met"))
    if name == "training":
        s, f = data["summary"]["speedup_chunk8"], data["summary"].get("flop_speedup_chunk8", {})
        return goal, ", ".join(f"{k} {v}x (FLOPs {f.get(k, '?')}x)" for k, v in s.items()), \
            str(data.get("goal_met_at_default_chunk"))
    if name == "td_vs_mc":
        s = data["summary"]
        return goal, f"{s['td_over_mc']}x (FLOPs {s['flop_td_over_mc']}x)", str(data.get("goal_met"))
    if name == "memory":
        s = data["summary"]
        return goal, f"x{s['train_peak_growth']} RSS for x{s['data_growth']} data", str(data.get("goal_met"))
    if name == "flops":
        peak = data["matmul_peak_gflops"]
        return "report", ", ".join(f"{r['method']} {r['achieved_gflops']} GFLOP/s ({100 * r['fraction_of_peak']:.0f}% "
                                   f"of {peak})" for r in data["rows"]), "-"
    if name == "collect":
        s = data.get("speedup", {})
        return goal, f"wall {s.get('obs_per_s_wall')}x, steady {s.get('obs_per_s_steady')}x", str(data.get("goal_met"))
    if name == "contention":
        return "report", ", ".join(f"{k} {v['ratio']}x" for k, v in data["summary"].items()) + \
            " CPU per operation, two processes at once vs one", "-"
    if name == "wrapper":
        return str(data.get("goal", "")), f"{round(data.get('wrapper_over_encode', float('nan')), 2)}x", \
            str(data.get("goal_met"))
    if name == "render":
        return "report", f"{data['ms_render_per_observation']} ms rendering per stored observation", "-"
    if name == "encoder":
        r = data["rows"][0]
        return "report", f"fwd+bwd {r['fwd_bwd_s']} s / {data['images']} images", "-"
    if name == "conv_width":
        return "report", ", ".join(f"{'-'.join(map(str, r['channels']))}: TD step {r['td_step_speedup']}x "
                                   f"(FLOPs {r['td_step_flop_ceiling']}x)" for r in data["rows"][1:]), "-"
    return goal, "?", "?"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes: a smoke run")
    parser.add_argument("--only", nargs="+", choices=list(BENCHES), default=None)
    parser.add_argument("--skip", nargs="+", choices=list(BENCHES), default=[])
    args, load_at_start = parse_timing_args(parser, "run_all")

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
                row["goal"], row["measured"], row["met"] = headline(name, json.loads(out.read_text()))
            except (KeyError, TypeError, ValueError) as exc:
                row["goal"], row["measured"], row["met"] = "?", f"unreadable JSON ({exc})", "?"
        else:
            row["status"] = "failed" if rc else "no fresh JSON"
        results.append(row)

    print(f"\n{'benchmark':>10s} {'rc':>3s} {'wall s':>7s}  {'goal met':>8s}  measured  [goal]")
    for r in results:
        if "rc" not in r:
            print(f"{r['name']:>10s}   -       -  {'absent':>8s}")
            continue
        print(f"{r['name']:>10s} {r['rc']:>3d} {r['wall_s']:>7.1f}  {r.get('met', r.get('status', '?')):>8s}  "
              f"{r.get('measured', '')}  [{r.get('goal', '')}]")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "run_all.json").write_text(json.dumps({"quick": args.quick, "results": results, "load_at_start": load_at_start,
                                                  "machine": machine(),
                                                  "load_avg_at_end": list(os.getloadavg())}, indent=1) + "\n")
    print(f"wrote {OUT / 'run_all.json'}")
    sys.exit(1 if any(r.get("rc") for r in results) else 0)


if __name__ == "__main__":
    main()
