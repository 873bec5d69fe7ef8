"""Fit against generalisation of the terminal p̂: where a benchmark run's terminal MSE comes from, on the
rollouts a method was trained on and on the held-out ones.

For each run directory of ``evta demo`` (``RUN/data/seedS``, ``RUN/runs/seedS/METHOD/model``) and each
seed, the method's model is evaluated on its own training rollouts and on the held-out rollouts, and the
terminal MSE is split by :func:`evta.eval.metrics.terminal_mse_parts`: wrong-side calls (a success below 0.5,
a failure at or above it) against the shortfall of right-side calls from exactly 0 or 1.

A method that leaves failures on a plateau above 0 shows a large right-side part on its *training*
rollouts too (it has not fitted them); a method that fits them shows the held-out error as wrong-side
calls (it does not generalise to those rollouts).

    .venv/bin/python bench/terminal_fit.py --runs /work/demo_runs/demo3 /work/demo_runs/demo4 --seeds 0 1 2

Prints a table and writes bench/out/terminal_fit.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from evta.data.store import open_store
from evta.eval.evaluate import evaluate, load_model


def split_parts(average: dict) -> dict:
    return {"mse": average["mse"], "wrong_side": average["mse_success_low"] + average["mse_failure_high"],
            "right_side_short": average["mse_success_high"] + average["mse_failure_low"],
            "failures_called_successes": average["n_failure_high"],
            "successes_called_failures": average["n_success_low"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", required=True, help="evta demo --out directories")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--method", default="td", help="run subdirectory (td, mc, td_soft, progress)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--out", default="bench/out/terminal_fit.json", help="JSON written here")
    args = ap.parse_args()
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
    print(f"{'run':28s} {'K':>3s} {'seed':>4s} {'split':14s} {'MSE':>6s} {'wrong':>6s} {'short':>6s} "
          f"{'F>=.5':>5s} {'S<.5':>5s} {'med p fail':>10s}")
    for r in rows:
        print(f"{r['run'][-28:]:28s} {r['K']:3d} {r['seed']:4d} {r['split'][:14]:14s} {r['mse']:6.3f} "
              f"{r['wrong_side']:6.3f} {r['right_side_short']:6.3f} {r['failures_called_successes']:5d} "
              f"{r['successes_called_failures']:5d} {r['median_failure_p']:10.3f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"method": args.method, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
