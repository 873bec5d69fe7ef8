"""``evta demo``: the MetaWorld reward-quality benchmark, one command.

collect (calibrated noisy experts, expert demos, held-out splits with disjoint seeds) → augment (soft
failure targets) → train each method with the same backbone and budget (early stopping on a validation
split of its training data) → evaluate all on the same held-out data → ``DIR/results.json``,
``DIR/REPORT.md``, ``DIR/plots/*.png``. Rerunning the same command resumes: finished collection,
training and evaluation are reused. See :mod:`evta.pipelines.benchmark` for the presets and the protocol.

    evta demo --preset demo --out runs/demo                 # the main job (one seed)
    evta demo --preset demo --seeds 0 1 2 --out runs/demo   # mean ± std over 3 seeds
    evta demo --preset smoke --out /tmp/smoke               # a minute or two
"""

from __future__ import annotations

import argparse
import shlex
import sys

from evta.config import add_dataclass_arguments, explicit_fields
from evta.pipelines.benchmark import PRESETS, BenchmarkConfig, preset_config, run_benchmark


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=list(PRESETS), default="demo",
                        help="sizes and tasks: smoke (minutes, tests), demo (main job), full (hours); a flag given "
                             "on the command line always wins over the preset")
    parser.add_argument("--out", required=True, help="output directory (created or resumed)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (for logs)")
    add_dataclass_arguments(parser, BenchmarkConfig, skip=("preset", "progress_bar"), presets=PRESETS)


def run(args: argparse.Namespace) -> int:
    overrides = explicit_fields(BenchmarkConfig, args, skip=("preset", "progress_bar"))
    cfg = preset_config(args.preset, progress_bar=not args.no_progress, **overrides)
    command = "evta " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["demo"] else ""
    results = run_benchmark(cfg, args.out, command=command)
    for name, res in results.items():
        avg = res["average"]
        cells = " ".join(f"{k}={avg.get(k):.3f}" if avg.get(k) is not None else f"{k}=n/a"
                         for k in ("voc", "vroc", "mse", "tau_a", "brier", "ece"))
        print(f"{name:10s} {cells}")
    print(f"wrote {args.out}/results.json, {args.out}/REPORT.md and {args.out}/plots/")
    return 0
