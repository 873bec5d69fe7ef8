"""``evta demo``: the MetaWorld reward-quality benchmark, one command.

collect (calibrated noisy experts, expert demos, held-out splits with disjoint seeds) → augment (soft
failure targets) → train each method with the same backbone and budget (early stopping on a validation
split of its training data) → evaluate all on the same held-out data → ``DIR/results.json``,
``DIR/REPORT.md``, ``DIR/plots/*.png``. Rerunning the same command resumes: finished collection,
training and evaluation are reused. See :mod:`evta.benchmark` for the presets and the protocol.

    evta demo --preset demo --out runs/demo                 # the main job (one seed)
    evta demo --preset demo --seeds 0 1 2 --out runs/demo   # mean ± std over 3 seeds
    evta demo --preset smoke --out /tmp/smoke               # a minute or two
"""

from __future__ import annotations

import argparse
import shlex
import sys

from .benchmark import METHODS, PRESETS, preset_config, run_benchmark
from .observations import DEFAULT_OBS_SET, OBS_SETS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=list(PRESETS), default="demo",
                        help="sizes and tasks: smoke (minutes, tests), demo (main job), full (hours)")
    parser.add_argument("--out", required=True, help="output directory (created or resumed)")
    parser.add_argument("--tasks", nargs="+", default=None,
                        help="MetaWorld env names, presets (smoke, demo, full) or levels (easy, medium, hard, very_hard)")
    parser.add_argument("--seeds", "--seed", nargs="+", type=int, default=None, dest="seeds",
                        help="benchmark seeds (each gets its own data, training and evaluation)")
    parser.add_argument("--episodes", type=int, default=None, help="noisy-expert training rollouts per task")
    parser.add_argument("--train-demos", type=int, default=None,
                        help="expert training demos per task for the progress baseline (default: --episodes)")
    parser.add_argument("--demos", type=int, default=None, help="held-out expert demos per task (VOC/VROC)")
    parser.add_argument("--eval-rollouts", type=int, default=None,
                        help="held-out noisy-expert rollouts per task (MSE, tau_a, Brier, ECE)")
    parser.add_argument("--epochs", type=int, default=None, help="training epochs for every method")
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=None,
                        help="td (eVTA), td_soft (eVTA + soft targets), mc (MC regression), progress (from demos)")
    parser.add_argument("--workers", type=int, default=None, help="collection worker processes (default 2)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 2)")
    parser.add_argument("--jobs", type=int, default=None,
                        help="methods trained at once in separate processes, sharing --threads (default 2)")
    parser.add_argument("--size", type=int, default=None, help="image height and width (default 64)")
    parser.add_argument("--cameras", nargs="*", default=None, help="cameras (default corner gripperPOV)")
    parser.add_argument("--frame-skip", type=int, default=None,
                        help="store every k-th env step (default 2; the stride must be a multiple)")
    parser.add_argument("--window", type=int, default=None, help="frames per window w (5)")
    parser.add_argument("--every", type=int, default=None,
                        help="evaluation anchor spacing in stored frames (default 3 = 6 env steps)")
    parser.add_argument("--val-fraction", type=float, default=None,
                        help="share of each method's training episodes held out for early stopping (0.15)")
    parser.add_argument("--lr", type=float, default=None, help="learning rate (3e-4)")
    parser.add_argument("--ema-every", type=int, default=None,
                        help="TD target update interval K in optimizer steps (16, as in the paper)")
    parser.add_argument("--batch-size", type=int, default=None, help="windows per step (32)")
    parser.add_argument("--chunk", type=int, default=None, help="consecutive anchors per chunk (8)")
    parser.add_argument("--anchor-every", type=int, default=None,
                        help="training anchors every k env steps plus the terminal frame (0: every stored frame)")
    parser.add_argument("--terminal-weight", type=float, default=None, help="loss weight of terminal tuples")
    parser.add_argument("--context", choices=["window", "all"], default=None,
                        help="frames the temporal core reads: window (newest w of x_t+) or all (x_t+ whole)")
    parser.add_argument("--long-windows", type=float, default=None,
                        help="share of chunks trained on w+1-frame windows (with --context all)")
    parser.add_argument("--patience", type=int, default=None,
                        help="stop a method after this many epochs without a better validation score (0: never)")
    parser.add_argument("--precision", choices=["fp32", "bf16-target", "bf16"], default=None,
                        help="training arithmetic: fp32 (default), bf16-target (TD target pass under bf16 autocast) "
                             "or bf16 (the whole forward pass); pays only on CPUs with AMX/AVX-512-bf16 and GPUs")
    parser.add_argument("--d-model", type=int, default=None, help="model width (128; smoke 64)")
    parser.add_argument("--n-layers", type=int, default=None, help="temporal transformer layers (2)")
    parser.add_argument("--text-encoder", choices=["minilm", "hash"], default=None, help="task-text encoder")
    parser.add_argument("--obs-set", choices=list(OBS_SETS), default=None,
                        help="what every model reads: cameras+proprio (cameras + hand position and gripper), "
                             "cameras, or privileged (MetaWorld's full 39-d state too: a reference row) "
                             f"(default {DEFAULT_OBS_SET})")
    parser.add_argument("--progress-failures", action="store_true", default=None,
                        help="progress baseline: also train on noisy-rollout failures with label 0")
    parser.add_argument("--schedule", default=None, metavar="PATH",
                        help="noise schedule JSON from `evta calibrate` (default: the one packaged with evta)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (for logs)")


def run(args: argparse.Namespace) -> int:
    fields = ("tasks", "seeds", "episodes", "train_demos", "demos", "eval_rollouts", "epochs", "methods", "workers",
              "threads", "jobs", "size", "cameras", "frame_skip", "window", "every", "val_fraction", "lr", "ema_every",
              "batch_size", "chunk", "anchor_every", "terminal_weight", "context", "long_windows", "patience",
              "precision", "d_model", "n_layers", "text_encoder", "obs_set", "progress_failures", "schedule")
    overrides = {f: getattr(args, f) for f in fields}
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
