"""The main job's models trained on MetaWorld's MT1 layouts (50 per collection seed) against fresh layouts
(a new object/goal layout every episode), each evaluated on both runs' held-out data.

    .venv/bin/python experiments/ablations/layouts_ablation.py [--seeds 0 1] [--methods td mc] [--out-dir runs/layouts]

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

import dataclasses
import json
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from evta.cli.demo import DemoConfig  # noqa: E402
from evta.config import opt, same_as  # noqa: E402
from evta.data.store import open_store  # noqa: E402
from evta.eval import report  # noqa: E402
from evta.eval.evaluate import evaluate  # noqa: E402
from evta.models.factory import load_model  # noqa: E402
from evta.pipelines.benchmark import BenchmarkConfig, preset_config, run_benchmark, train_config  # noqa: E402
from evta.results import Column, parse_config, print_table, write_result  # noqa: E402
from evta.training.source import EpisodeSource  # noqa: E402
from evta.training.validation import split_validation, validation_metrics  # noqa: E402

ARMS = ("mt1", "fresh")
METRICS = ("voc", "vroc", "mse", "tau_a")
VAL_METRICS = {"val_score": "Brier", "val_terminal_mse": "tMSE", "val_tau_a": "tau_a"}


def on_validation(model, cfg, source: EpisodeSource, val_ids: list[int]) -> dict[str, float]:
    """``model`` scored on a validation split (``cfg``: the method's training config, which says how)."""
    scores = validation_metrics(model, source, val_ids, cfg)
    return {k: report.jsonable(scores.get(k)) for k in VAL_METRICS}


@dataclasses.dataclass
class LayoutsAblationConfig:
    """The options of ``layouts_ablation.py``: the ``evta demo`` settings both arms share."""

    preset: str = same_as(DemoConfig, "preset")
    seeds: list[int] = same_as(BenchmarkConfig, "seeds", default=[0])
    methods: list[str] = same_as(BenchmarkConfig, "methods", default=["td", "mc"])
    jobs: int = same_as(BenchmarkConfig, "jobs")
    threads: int = same_as(BenchmarkConfig, "threads")
    workers: int = same_as(BenchmarkConfig, "workers")
    episodes: int | None = same_as(BenchmarkConfig, "episodes", default=None,
                                   help="training rollouts per task (default: the preset's)")
    eval_rollouts: int | None = same_as(BenchmarkConfig, "eval_rollouts", default=None,
                                        help="held-out rollouts per task (default: the preset's)")
    demos: int | None = same_as(BenchmarkConfig, "demos", default=None,
                                help="held-out expert demos per task (default: the preset's)")
    epochs: int | None = same_as(BenchmarkConfig, "epochs", default=None, help="training epochs (default: the preset's)")
    out_dir: str = opt("runs/layouts", "one evta demo run per arm in OUT_DIR/ARM, the table in OUT_DIR")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(LayoutsAblationConfig, __doc__, argv)
    out = Path(args.out_dir)
    overrides = dict(seeds=args.seeds, methods=args.methods, jobs=args.jobs, threads=args.threads, workers=args.workers,
                     episodes=args.episodes, eval_rollouts=args.eval_rollouts, demos=args.demos, epochs=args.epochs)
    configs = {}
    for arm in ARMS:
        configs[arm] = cfg = preset_config(args.preset, layouts=arm, **overrides)
        cfg.progress_bar = False
        run_benchmark(cfg, out / arm, command=f"experiments/ablations/layouts_ablation.py (arm {arm})")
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
    def flat(r: dict, part: str, keys) -> dict:
        return {f"{part}_{h}_{k}": r[f"{part}_{h}"][k] for h in (*ARMS, "mean") if f"{part}_{h}" in r for k in keys}

    shown = [{**r, **flat(r, "on", METRICS), **flat(r, "val", VAL_METRICS)} for r in rows]
    keys = [Column("seed"), Column("layouts"), Column("method")]
    held_out = [*keys, Column("best_epoch", "best"), Column("val_score", "val", ".4f"),
                *(Column(f"on_{h}_{k}", f"{h} {k}", ".3f") for h in ARMS for k in METRICS)]
    print_table(shown, held_out, title="held-out data of each arm: VOC, VROC, terminal MSE, tau_a")
    print_table(shown, [*keys, *(Column(f"val_{h}_{k}", f"val {h} {name}", ".4f") for h in (*ARMS, "mean")
                                 for k, name in VAL_METRICS.items())],
                title="On the training rollouts' validation splits (neither arm trained on either; Brier selects "
                      "epochs):")
    write_result(Path(args.out_dir) / "layouts_ablation.json", "layouts_ablation", kind="experiment", config=args,
                 rows=rows,
                 headline="; ".join(f"seed {r['seed']} {r['layouts']} {r['method']}: VOC on fresh "
                                    f"{r['on_fresh']['voc']}" for r in rows))

if __name__ == "__main__":
    main()
