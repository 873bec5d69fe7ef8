"""The paper's ablation of the window w and the target update interval K, on the `demo` preset.

Each cell is one `evta demo --methods td` run (resumable) on the same collected data: the data of an
existing `evta demo --out` directory is linked into each cell's directory, so nothing is collected twice.

    .venv/bin/python experiments/ablations/window_k_ablation.py --data runs/demo --out runs/ablation [--seed 0]
    .venv/bin/python experiments/ablations/window_k_ablation.py --data runs/demo --out runs/ablation --summary-only

The paper (its Table on w and K) reports w = 5 and K = 16 best. Cells: w ∈ {1, 3, 5, 8} at K = 16 and
K ∈ {4, 16, 64} at w = 5 (w = 5, K = 16 is shared). `--cells w5_k4 w5_k64` runs only those, so two
processes (`--threads 1` each) can share the cores. Prints a markdown table with each cell's held-out
metrics beside its model selection (epochs run, best epoch, validation Brier on the training rollouts'
split: the score a setting may be chosen on) and writes runs/experiments/window_k_ablation.json. Hours on 2
cores: run it in the background (nohup) from a worktree.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

from evta.config import opt, required, same_as
from evta.results import Column, parse_config, print_table, write_result
from evta.training import TrainConfig

WINDOWS = (1, 3, 5, 8)
INTERVALS = (4, 16, 64)
METRICS = ("voc", "vroc", "mse", "tau_a")


def cells() -> list[tuple[int, int]]:
    grid = [(w, 16) for w in WINDOWS] + [(5, k) for k in INTERVALS if k != 16]
    return sorted(set(grid), key=lambda c: (c[1] != 16, c))


def cell_name(window: int, interval: int) -> str:
    return f"w{window}_k{interval}"


def run_cell(data: Path, out: Path, window: int, interval: int, seed: int, threads: int) -> Path:
    cell = out / cell_name(window, interval)
    cell.mkdir(parents=True, exist_ok=True)
    link = cell / "data"
    if not link.exists():
        link.symlink_to((data / "data").resolve(), target_is_directory=True)
    cmd = [sys.executable, "-m", "evta.cli", "demo", "--preset", "demo", "--methods", "td", "--seeds", str(seed),
           "--window", str(window), "--ema-every", str(interval), "--out", str(cell), "--no-progress",
           "--jobs", "1"] + (["--threads", str(threads)] if threads else [])
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    return cell


def selection(cell: Path, seed: int) -> dict:
    """Epochs run, best epoch (from 1) and best validation score of the cell's TD run, from its train log."""
    path = cell / "runs" / f"seed{seed}" / "td" / "train_log.json"
    if not path.exists():
        return {}
    log = json.loads(path.read_text())
    best = log.get("best_epoch")
    return {"epochs_run": log.get("epoch"), "best_epoch": None if best is None else best + 1,
            "steps": log.get("step"), "val_brier": log.get("best_score"),
            "epoch_cap": (log.get("config") or {}).get("epochs")}


def summary(out: Path, seed: int = 0) -> list[dict]:
    rows = []
    for window, interval in cells():
        cell = out / cell_name(window, interval)
        path = cell / "results.json"
        if not path.exists():
            rows.append({"window": window, "ema_every": interval, "done": False})
            continue
        avg = json.loads(path.read_text())["evta"]["average"]
        rows.append({"window": window, "ema_every": interval, "done": True, **{k: avg.get(k) for k in METRICS},
                     **selection(cell, seed)})
    return rows


@dataclasses.dataclass
class WindowKAblationConfig:
    """The options of ``window_k_ablation.py``."""

    data: str = required("an `evta demo --out` directory whose data/ the cells share")
    out: str = required("one subdirectory per cell")
    seed: int = same_as(TrainConfig, "seed")
    cells: list[str] | None = opt(None, "run only these cells (default: all of them)", metavar="wW_kK", nargs="+")
    threads: int = same_as(TrainConfig, "threads", help="torch threads per cell (0: evta demo's default)")
    summary_only: bool = opt(False, "only print the table of the finished cells")
    json: str = opt("runs/experiments/window_k_ablation.json", "the table's JSON")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(WindowKAblationConfig, __doc__, argv)
    out = Path(args.out)
    if not (Path(args.data) / "data").is_dir():
        raise SystemExit(f"{args.data}: no data/ directory (run `evta demo --out {args.data}` first)")
    known = {cell_name(w, k): (w, k) for w, k in cells()}
    unknown = sorted(set(args.cells or ()) - set(known))
    if unknown:
        raise SystemExit(f"--cells: unknown {unknown}; the cells are {sorted(known)}")
    if not args.summary_only:
        for name, (window, interval) in known.items():
            if args.cells is None or name in args.cells:
                run_cell(Path(args.data), out, window, interval, args.seed, args.threads)
    rows = summary(out, args.seed)
    columns = [Column("window", "w"), Column("ema_every", "K"), Column("voc", "VOC", ".3f"), Column("vroc", "VROC", ".3f"),
               Column("mse", "terminal MSE", ".3f"), Column("tau_a", "τ_a", ".3f"), Column("epochs_run", "epochs run"),
               Column("best_epoch", "best epoch"), Column("val_brier", "val Brier", ".4f")]
    print_table(rows, columns, title="", markdown=True)
    done = [r for r in rows if r["done"]]
    write_result(args.json, "window_k_ablation", kind="experiment", config=args, rows=rows, columns=columns,
                 headline=f"{len(done)} of {len(rows)} cells done" + "".join(
                     f"; w{r['window']} K{r['ema_every']} VOC {r.get('voc')}" for r in done))

if __name__ == "__main__":
    main()
