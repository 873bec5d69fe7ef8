"""The main job's models trained on MetaWorld's MT1 layouts (50 per collection seed) against fresh layouts
(a new object/goal layout every episode), each evaluated on both runs' held-out data.

    .venv/bin/python bench/layouts_ablation.py [--seeds 0 1] [--methods td mc] [--out-dir runs/layouts]

Runs ``evta demo --preset PRESET --layouts L`` for L in mt1 and fresh into ``OUT/L`` (resumable: a rerun
skips what is finished), with the same seeds, so both arms have the same episode budget and the same
episode seeds; only how layouts are drawn differs. Each arm selects its epoch on its own validation split
(with fresh layouts the validation episodes' layouts are new to training; with MT1 many are not). Every
model is then evaluated on both arms' held-out demos and rollouts, which are new layouts for both arms.
Prints the table (validation score, then held-out VOC, VROC, terminal MSE and tau_a per evaluation set)
and writes ``OUT/layouts_ablation.json``.

For choosing between the arms on training data alone, each model is also scored on both arms' validation
splits (the Brier score that selects epochs, the terminal MSE and tau_a): neither arm trained on either
split, and each arm chose its epoch on its own, so the mean over the two splits gives neither a home
advantage.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from evta.data.store import open_store  # noqa: E402
from evta.eval import report  # noqa: E402
from evta.eval.evaluate import evaluate  # noqa: E402
from evta.models.factory import load_model  # noqa: E402
from evta.pipelines.benchmark import preset_config, run_benchmark, train_config  # noqa: E402
from evta.training.loop import EpisodeSource, split_validation, validation_metrics  # noqa: E402

ARMS = ("mt1", "fresh")
METRICS = ("voc", "vroc", "mse", "tau_a")
VAL_METRICS = {"val_score": "Brier", "val_terminal_mse": "tMSE", "val_tau_a": "tau_a"}


def on_validation(model, cfg, source: EpisodeSource, val_ids: list[int]) -> dict[str, float]:
    """``model`` scored on a validation split (``cfg``: the method's training config, which says how)."""
    scores = validation_metrics(model, source, val_ids, cfg)
    return {k: report.jsonable(scores.get(k)) for k in VAL_METRICS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--methods", nargs="+", default=["td", "mc"])
    ap.add_argument("--jobs", type=int, default=2, help="methods trained at once (evta demo --jobs)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2, help="collection worker processes")
    ap.add_argument("--episodes", type=int, default=None, help="training rollouts per task (default: the preset's)")
    ap.add_argument("--eval-rollouts", type=int, default=None)
    ap.add_argument("--demos", type=int, default=None)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--out-dir", default="runs/layouts")
    args = ap.parse_args()
    out = Path(args.out_dir)
    overrides = dict(seeds=args.seeds, methods=args.methods, jobs=args.jobs, threads=args.threads, workers=args.workers,
                     episodes=args.episodes, eval_rollouts=args.eval_rollouts, demos=args.demos, epochs=args.epochs)
    configs = {}
    for arm in ARMS:
        configs[arm] = cfg = preset_config(args.preset, layouts=arm, **overrides)
        cfg.progress_bar = False
        run_benchmark(cfg, out / arm, command=f"bench/layouts_ablation.py (arm {arm})")
    rows = []
    for seed in args.seeds:
        data = {arm: out / arm / "data" / f"seed{seed}" for arm in ARMS}
        splits = {}  # arm -> (its training rollouts, the validation split evta demo drew from them): drawn once
        for arm in ARMS:
            source = EpisodeSource(open_store(data[arm] / "train_rollouts"))
            cfg = train_config(configs[arm], args.methods[0], seed, None)
            splits[arm] = source, split_validation(source, cfg.val_fraction, cfg.seed, cfg.val_split)[1]
        for arm in ARMS:
            info = json.loads((out / arm / "benchmark.json").read_text())
            for method in args.methods:
                run = out / arm / "runs" / f"seed{seed}" / method
                model = load_model(run / "model").eval()
                row = {"seed": seed, "layouts": arm, "method": method,
                       "best_epoch": info["selection"][str(seed)][method]["best_epoch"],
                       "val_score": info["selection"][str(seed)][method]["best_val_score"]}
                for held_out in ARMS:
                    if held_out == arm:  # the benchmark evaluated it on its own held-out data already
                        average = json.loads((run / "eval.json").read_text())["results"]["average"]
                    else:
                        average = evaluate(model, open_store(data[held_out] / "eval_demos"),
                                           open_store(data[held_out] / "eval_rollouts"),
                                           every=configs[held_out].every)["average"]
                    row[f"on_{held_out}"] = {k: report.jsonable(average.get(k)) for k in METRICS}
                    row[f"val_{held_out}"] = on_validation(model, train_config(configs[held_out], method, seed, None),
                                                           *splits[held_out])
                row["val_mean"] = {k: None if any(row[f"val_{h}"][k] is None for h in ARMS)
                                   else sum(row[f"val_{h}"][k] for h in ARMS) / len(ARMS) for k in VAL_METRICS}
                rows.append(row)
                del model
    print(f"{'seed':>4s} {'layouts':7s} {'method':6s} {'best':>4s} {'val':>7s}  "
          + "  ".join(f"{'held-out ' + h + ': VOC VROC MSE tau_a':34s}" for h in ARMS))
    for r in rows:
        cells = "  ".join(" ".join(report.format_value(r[f"on_{h}"][k], digits=3) for k in METRICS).ljust(34)
                          for h in ARMS)
        print(f"{r['seed']:4d} {r['layouts']:7s} {r['method']:6s} {r['best_epoch']!s:>4s} "
              f"{report.format_value(r['val_score'], digits=4):>7s}  {cells}")
    print("\nOn the training rollouts' validation splits (neither arm trained on either; Brier selects epochs):")
    print(f"{'seed':>4s} {'layouts':7s} {'method':6s}  "
          + "  ".join(f"{'val ' + h + ': ' + ' '.join(VAL_METRICS.values()):26s}" for h in (*ARMS, "mean")))
    for r in rows:
        cells = "  ".join(" ".join(report.format_value(r[f"val_{h}"][k], digits=4) for k in VAL_METRICS).ljust(26)
                          for h in (*ARMS, "mean"))
        print(f"{r['seed']:4d} {r['layouts']:7s} {r['method']:6s}  {cells}")
    path = out / "layouts_ablation.json"
    path.write_text(json.dumps({"preset": args.preset, "seeds": args.seeds, "methods": args.methods,
                                "rows": rows}, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
