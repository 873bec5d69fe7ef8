"""Fit against generalisation of the terminal p̂: where a benchmark run's terminal MSE comes from, on the
rollouts a method was trained on and on the held-out ones.

For each run directory of ``evta demo`` (``RUN/data/seedS``, ``RUN/runs/seedS/METHOD/model``) and each
seed, the method's model is evaluated on its own training rollouts and on the held-out rollouts, and the
terminal MSE is split by :func:`evta.eval.metrics.terminal_mse_parts`: wrong-side calls (a success below 0.5,
a failure at or above it) against the shortfall of right-side calls from exactly 0 or 1.

A method that leaves failures on a plateau above 0 shows a large right-side part on its *training*
rollouts too (it has not fitted them); a method that fits them shows the held-out error as wrong-side
calls (it does not generalise to those rollouts).

    .venv/bin/python experiments/ablations/terminal_fit.py --runs /work/demo_runs/demo3 /work/demo_runs/demo4 --seeds 0 1 2

Prints a table and writes runs/experiments/terminal_fit.json.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from evta.config import opt, required, same_as
from evta.data.store import open_store
from evta.eval.evaluate import evaluate, load_model
from evta.results import Column, parse_config, print_table, write_result
from evta.training import TrainConfig


def split_parts(average: dict) -> dict:
    return {"mse": average["mse"], "wrong_side": average["mse_success_low"] + average["mse_failure_high"],
            "right_side_short": average["mse_success_high"] + average["mse_failure_low"],
            "failures_called_successes": average["n_failure_high"],
            "successes_called_failures": average["n_success_low"]}


@dataclasses.dataclass
class TerminalFitConfig:
    """The options of ``terminal_fit.py``."""

    runs: list[str] = required("evta demo --out directories", nargs="+")
    seeds: list[int] = opt([0], "seeds of each run", nargs="+")
    method: str = opt("td", "run subdirectory (td, mc, td_soft, progress)")
    threads: int = same_as(TrainConfig, "threads")
    out: str = opt("runs/experiments/terminal_fit.json", "JSON written here")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(TerminalFitConfig, __doc__, argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    rows = []
    for run in args.runs:
        info = json.loads((Path(run) / "benchmark.json").read_text())
        k = info["config"].get("ema_every", 16)
        for seed in args.seeds:
            model = load_model(Path(run) / "runs" / f"seed{seed}" / args.method / "model")
            data = Path(run) / "data" / f"seed{seed}"
            train_split = "train_rollouts_soft" if args.method == "td_soft" else "train_rollouts"
            for split in (train_split, "eval_rollouts"):
                res = evaluate(model, [], open_store(data / split))
                row = {"run": run, "K": k, "seed": seed, "split": split, **split_parts(res["average"])}
                fails = [r["p"] for rs in res["terminal"].values() for r in rs if not r["success"]]
                row["median_failure_p"] = float(np.median(fails)) if fails else None
                rows.append(row)
    columns = [Column("run"), Column("K"), Column("seed"), Column("split"), Column("mse", "MSE", ".3f"),
               Column("wrong_side", "wrong", ".3f"), Column("right_side_short", "short", ".3f"),
               Column("failures_called_successes", "F>=.5"), Column("successes_called_failures", "S<.5"),
               Column("median_failure_p", "med p fail", ".3f")]
    print_table(rows, columns)
    write_result(args.out, "terminal_fit", kind="experiment", config=args, rows=rows, columns=columns,
                 headline="; ".join(f"{r['split']} seed {r['seed']}: MSE {r['mse']:.3f} (wrong side {r['wrong_side']:.3f})"
                                    for r in rows))

if __name__ == "__main__":
    main()
