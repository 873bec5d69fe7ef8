"""The paper's ablation of the window w and the target update interval K, on the `demo` preset.

Each cell is one `evta demo --methods td` run (resumable) on the same collected data: the data of an
existing `evta demo --out` directory is linked into each cell's directory, so nothing is collected twice.

    .venv/bin/python bench/window_k_ablation.py --data runs/demo --out runs/ablation [--seed 0]
    .venv/bin/python bench/window_k_ablation.py --data runs/demo --out runs/ablation --summary-only

The paper (its Table on w and K) reports w = 5 and K = 16 best. Cells: w ∈ {1, 3, 5, 8} at K = 16 and
K ∈ {4, 16, 64} at w = 5 (w = 5, K = 16 is shared). Prints a markdown table and writes
bench/out/window_k_ablation.json. Hours on 2 cores: run it in the background (nohup) from a worktree.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

WINDOWS = (1, 3, 5, 8)
INTERVALS = (4, 16, 64)
METRICS = ("voc", "vroc", "mse", "tau_a")


def cells() -> list[tuple[int, int]]:
    grid = [(w, 16) for w in WINDOWS] + [(5, k) for k in INTERVALS if k != 16]
    return sorted(set(grid), key=lambda c: (c[1] != 16, c))


def run_cell(data: Path, out: Path, window: int, interval: int, seed: int) -> Path:
    cell = out / f"w{window}_k{interval}"
    cell.mkdir(parents=True, exist_ok=True)
    link = cell / "data"
    if not link.exists():
        link.symlink_to((data / "data").resolve(), target_is_directory=True)
    cmd = [sys.executable, "-m", "evta.cli", "demo", "--preset", "demo", "--methods", "td", "--seeds", str(seed),
           "--window", str(window), "--ema-every", str(interval), "--out", str(cell), "--no-progress"]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
    return cell


def summary(out: Path) -> list[dict]:
    rows = []
    for window, interval in cells():
        path = out / f"w{window}_k{interval}" / "results.json"
        if not path.exists():
            rows.append({"window": window, "ema_every": interval, "done": False})
            continue
        avg = json.loads(path.read_text())["evta"]["average"]
        rows.append({"window": window, "ema_every": interval, "done": True, **{k: avg.get(k) for k in METRICS}})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="an `evta demo --out` directory whose data/ the cells share")
    ap.add_argument("--out", required=True, help="one subdirectory per cell")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--summary-only", action="store_true", help="only print the table of the finished cells")
    ap.add_argument("--json", default="bench/out/window_k_ablation.json")
    args = ap.parse_args()
    out = Path(args.out)
    if not (Path(args.data) / "data").is_dir():
        raise SystemExit(f"{args.data}: no data/ directory (run `evta demo --out {args.data}` first)")
    if not args.summary_only:
        for window, interval in cells():
            run_cell(Path(args.data), out, window, interval, args.seed)
    rows = summary(out)
    print("\n| w | K | VOC | VROC | terminal MSE | τ_a |\n|---|---|---|---|---|---|")
    for r in rows:
        vals = " | ".join(f"{r[k]:.3f}" if r.get("done") and r.get(k) is not None else "—" for k in METRICS)
        print(f"| {r['window']} | {r['ema_every']} | {vals} |")
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
