"""RLER vs the fixed-reward baseline at matched data and budgets, on MetaWorld state observations.

    .venv/bin/python bench/rler_compare.py --task push-v3 --seeds 0 1 --rounds 2 --episodes-per-round 40
    .venv/bin/python bench/rler_compare.py ... --background      # nohup, log in bench/out/rler_compare.log

Each seed is one ``evta rler ... --baseline fixed --out bench/out/rler_compare/<task>/seed<S>`` run
(resumable: rerunning this command continues every unfinished run); the reward models read the simulator
state (``--obs privileged``). Prints a table and writes ``bench/out/rler_compare.json`` and
``bench/out/rler_compare.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "bench" / "out"


def rler_command(args: argparse.Namespace, seed: int) -> list[str]:
    return [sys.executable, "-m", "evta.cli", "rler", "--task", args.task, "--rounds", str(args.rounds),
            "--episodes-per-round", str(args.episodes_per_round), "--algo", args.algo,
            "--reward-data", args.reward_data, "--eval-episodes", str(args.eval_episodes),
            "--reward-epochs", str(args.reward_epochs), "--iql-steps", str(args.iql_steps),
            "--policy-episodes", str(args.policy_episodes), "--ood", args.ood, "--seed", str(seed),
            "--baseline", "fixed", "--obs", "privileged", "--threads", "1", "--out", str(run_dir(args, seed))]


def run_dir(args: argparse.Namespace, seed: int) -> Path:
    return OUT / "rler_compare" / f"{args.task}-{args.algo}-{args.reward_data}" / f"seed{seed}"


def _mean_std(values: list[float]) -> tuple[float, float]:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if not values:
        return math.nan, math.nan
    mean = sum(values) / len(values)
    return mean, (sum((v - mean) ** 2 for v in values) / len(values)) ** 0.5


def table(args: argparse.Namespace, results: dict[int, dict]) -> str:
    seeds = sorted(results)
    rows: list[tuple[str, str]] = [("BC start (π_0)", "start")]
    rows += [(f"RLER after round {k} (π_{k + 1})", f"r{k}") for k in range(args.rounds)]
    rows += [("fixed reward, matched (π_fixed)", "fixed")]

    def value(data: dict, where: str, split: str) -> float:
        if where == "start":
            return data["start"][f"success_{split}"]
        if where == "fixed":
            return data["fixed"][f"success_{split}"] if data.get("fixed") else math.nan
        row = data["rounds"][int(where[1:])]
        return row.get(f"success_{split}", math.nan)

    lines = [f"{args.task}, {args.rounds} rounds × {args.episodes_per_round} rollouts, policy {args.algo}, reward "
             f"adapted on {args.reward_data} data; success over {args.eval_episodes} fixed episodes per split "
             f"(OOD: {args.ood}); mean ± std over seeds {seeds}.", "",
             "| policy | success ID | success OOD | overall | per seed (ID / OOD) |", "|---|---|---|---|---|"]
    for label, where in rows:
        ids = [value(results[s], where, "id") for s in seeds]
        oods = [value(results[s], where, "ood") for s in seeds]
        overall = [(a + b) / 2 for a, b in zip(ids, oods)]
        cells = [f"{m:.2f} ± {sd:.2f}" for m, sd in (_mean_std(ids), _mean_std(oods), _mean_std(overall))]
        per_seed = ", ".join(f"{a:.2f} / {b:.2f}" for a, b in zip(ids, oods))
        lines.append(f"| {label} | {' | '.join(cells)} | {per_seed} |")
    lines += ["", "Reward model per round (on π_k's evaluation rollouts) and drift (M_{k−1} on the new rollouts D_k):",
              "", "| round | M_k MSE | M_k τ_a | M_k residual | drift residual | drift MSE |", "|---|---|---|---|---|---|"]
    for k in range(args.rounds):
        def stat(part: str, key: str, k: int = k) -> str:
            m, sd = _mean_std([((results[s]["rounds"][k].get(part) or {}).get(key, math.nan)) for s in seeds])
            return "n/a" if math.isnan(m) else f"{m:.3f} ± {sd:.3f}"
        lines.append(f"| {k} | {stat('quality', 'mse')} | {stat('quality', 'tau_a')} | {stat('quality', 'residual')} "
                     f"| {stat('drift', 'residual')} | {stat('drift', 'mse')} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--episodes-per-round", type=int, default=40)
    parser.add_argument("--algo", default="iql", choices=["iql", "ppo", "grpo"])
    parser.add_argument("--reward-data", default="new", choices=["new", "all"])
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--reward-epochs", type=int, default=5)
    parser.add_argument("--iql-steps", type=int, default=2000)
    parser.add_argument("--policy-episodes", type=int, default=64)
    parser.add_argument("--ood", default="shift-x:0.1")
    parser.add_argument("--parallel", type=int, default=1, help="seeds run at once (one process each)")
    parser.add_argument("--background", action="store_true", help="rerun this command under nohup and return")
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    if args.background:
        argv = [a for a in sys.argv[1:] if a != "--background"]
        with open(OUT / "rler_compare.log", "ab") as log:
            proc = subprocess.Popen(["nohup", sys.executable, "-W", "ignore", __file__, *argv], stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        print(f"running in the background (pid {proc.pid}); log: {OUT / 'rler_compare.log'}")
        return 0

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "src")}
    pending = list(args.seeds)
    running: dict[int, subprocess.Popen] = {}
    start = time.time()
    failed = []
    while pending or running:
        while pending and len(running) < args.parallel:
            seed = pending.pop(0)
            print(f"[{time.strftime('%H:%M:%S')}] seed {seed}: {' '.join(rler_command(args, seed))}", flush=True)
            running[seed] = subprocess.Popen(rler_command(args, seed), env=env, cwd=ROOT)
        time.sleep(2)
        for seed, proc in list(running.items()):
            if proc.poll() is not None:
                del running[seed]
                print(f"[{time.strftime('%H:%M:%S')}] seed {seed}: exit {proc.returncode} "
                      f"({time.time() - start:.0f} s since start)", flush=True)
                if proc.returncode:
                    failed.append(seed)
    results = {s: json.loads((run_dir(args, s) / "rounds.json").read_text()) for s in args.seeds if s not in failed}
    if not results:
        print("every run failed", file=sys.stderr)
        return 1
    text = table(args, results)
    print(text)
    (OUT / "rler_compare.md").write_text(text)
    (OUT / "rler_compare.json").write_text(json.dumps(
        {"args": vars(args), "commands": {s: rler_command(args, s) for s in args.seeds}, "results": results,
         "failed_seeds": failed, "seconds": time.time() - start}, indent=2, default=float) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
