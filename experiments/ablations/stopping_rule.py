"""TD's stopping rule on the random walk, whose success probability is known in closed form (Theorem 2's
setting: a Markov state, window 1, labels only at the end).

Each row trains TD on ``--walks`` walks of one data seed with one training seed and one stopping rule, and
reports the mean absolute error of p̂ against the closed-form probability over every state of
``--test-walks`` held-out walks, with the steps run, the step of the weights returned and whether early
stopping ended the run. The rules:

* ``epochs``: the earlier documented recipe, patience 5 epochs of sampled anchors (at most 45 epochs);
* ``recipe``: patience 500 optimizer steps from the targets' propagation floor on (``min_steps=-1``), with a
  running average of the weights (0.995);
* ``floor2x``: the recipe with twice the floor (two EMA time constants a hop);
* ``long``: 300 epochs, no validation split: every walk trained on, the last weights returned.

Nothing here is timed (it can run beside other work); the machine is recorded because where early
stopping lands moves with the CPU and thread count.

    .venv/bin/python experiments/ablations/stopping_rule.py --data-seeds 0 1 2 --seeds 0 1 2 --rules epochs recipe

Prints a table and writes runs/experiments/stopping_rule.json.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from evta.config import opt, same_as
from evta.envs.synthetic import make_dataset
from evta.results import Column, parse_config, print_table, write_result
from evta.training.config import TrainConfig
from evta.training.trainer import train
from evta.training.validation import propagation_floor

BASE = dict(method="td", lr=1e-3, text_encoder="hash", d_model=32, n_layers=1, progress_bar=False,
            obs_set="privileged", window=1)
RULES = {
    "epochs": dict(val_fraction=0.15, patience=5, epochs=45),
    "recipe": dict(val_fraction=0.15, patience_steps=500, min_steps=-1, weight_average=0.995),
    "floor2x": dict(val_fraction=0.15, patience_steps=500, weight_average=0.995),  # min_steps set below
    "long": dict(val_fraction=0.0, epochs=300),
}


def config(rule: str, seed: int, train_eps, ema_every: int = 0) -> TrainConfig:
    cfg = TrainConfig(**BASE, **RULES[rule], seed=seed, **({"ema_every": ema_every} if ema_every else {}))
    if rule == "floor2x":
        from evta.training.source import EpisodeSource

        floor = propagation_floor(EpisodeSource(train_eps, 0), range(len(train_eps)),
                                  dataclasses.replace(cfg, min_steps=-1))
        cfg = dataclasses.replace(cfg, min_steps=2 * floor["steps"])
    return cfg


@dataclasses.dataclass
class StoppingRuleConfig:
    """The options of ``stopping_rule.py``."""

    data_seeds: list[int] = opt([0], "walk data sets (0 is the tests')", nargs="+")
    seeds: list[int] = opt([0], "training seeds", nargs="+")
    rules: list[str] = opt(["epochs", "recipe"], "stopping rules", nargs="+", choices=list(RULES))
    walks: int = opt(300, "training walks a data seed")
    test_walks: int = opt(80, "held-out walks")
    epochs: int = same_as(TrainConfig, "epochs", default=0, help="override every rule's epoch count (smoke runs)")
    ema_every: int = same_as(TrainConfig, "ema_every", default=0,
                             help="override the target update interval K of every rule (the floor scales with it; "
                                  "smoke runs)")
    threads: int = same_as(TrainConfig, "threads", default=1)
    out: str = opt("runs/experiments/stopping_rule.json", "JSON written here")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(StoppingRuleConfig, __doc__, argv)
    torch.set_num_threads(args.threads)
    rows = []
    for data_seed in args.data_seeds:
        train_eps, _ = make_dataset(args.walks, seed=data_seed)
        # data seed 0 is judged on the tests' held-out walks (seed 1), the others on walks of their own
        test_eps, truth = make_dataset(args.test_walks, seed=1 if data_seed == 0 else 100 + data_seed)
        for rule in args.rules:
            for seed in args.seeds:
                cfg = config(rule, seed, train_eps, args.ema_every)
                if args.epochs:
                    cfg = dataclasses.replace(cfg, epochs=args.epochs)
                model = train(train_eps, cfg)
                log = model.training_log
                mae = float(np.concatenate([np.abs(model.predict(e) - t) for e, t in zip(test_eps, truth)]).mean())
                rows.append({"data_seed": data_seed, "rule": rule, "seed": seed, "mae": round(mae, 4),
                             "steps": log["step"], "best_step": log.get("best_step"),
                             "min_steps": log.get("min_steps", 0), "stopped_early": bool(log.get("stopped_early"))})
                print(rows[-1], flush=True)
    columns = [Column("data_seed", "data seed"), Column("rule"), Column("seed"), Column("mae", "mean abs. error", ".4f"),
               Column("steps"), Column("best_step", "weights from step"), Column("min_steps", "floor"),
               Column("stopped_early", "stopped early")]
    print_table([{**r, "best_step": "last" if r["best_step"] is None else r["best_step"],
                  "stopped_early": "yes" if r["stopped_early"] else "no"} for r in rows], columns, title="",
                markdown=True)
    means = {}
    for rule in args.rules:
        for data_seed in args.data_seeds:
            vals = [r["mae"] for r in rows if r["rule"] == rule and r["data_seed"] == data_seed]
            means[f"{rule}/data{data_seed}"] = round(float(np.mean(vals)), 4)
    print("\nmean over training seeds:", means)
    write_result(args.out, "stopping_rule", kind="experiment", config=args, rows=rows, columns=columns,
                 summary={"means": means}, headline=", ".join(f"{k}: MAE {v}" for k, v in means.items()))

if __name__ == "__main__":
    main()
