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

    .venv/bin/python bench/stopping_rule.py --data-seeds 0 1 2 --seeds 0 1 2 --rules epochs recipe

Prints a table and writes bench/out/stopping_rule.json.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from _common import OUT_DIR, machine, write_json
from evta.envs.synthetic import make_dataset
from evta.training.loop import TrainConfig, propagation_floor, train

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
        from evta.training.loop import EpisodeSource

        floor = propagation_floor(EpisodeSource(train_eps, 0), range(len(train_eps)),
                                  dataclasses.replace(cfg, min_steps=-1))
        cfg = dataclasses.replace(cfg, min_steps=2 * floor["steps"])
    return cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data-seeds", nargs="+", type=int, default=[0], help="walk data sets (0 is the tests')")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds")
    ap.add_argument("--rules", nargs="+", choices=list(RULES), default=["epochs", "recipe"])
    ap.add_argument("--walks", type=int, default=300, help="training walks a data seed")
    ap.add_argument("--test-walks", type=int, default=80)
    ap.add_argument("--epochs", type=int, default=0, help="override every rule's epoch count (smoke runs)")
    ap.add_argument("--ema-every", type=int, default=0, help="override the target update interval K of every "
                                                               "rule (the floor scales with it; smoke runs)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(OUT_DIR / "stopping_rule.json"))
    args = ap.parse_args()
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
    print("\n| data seed | rule | seed | mean abs. error | steps | weights from step | floor | stopped early |\n"
          "|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['data_seed']} | {r['rule']} | {r['seed']} | {r['mae']:.4f} | {r['steps']} | "
              f"{r['best_step'] if r['best_step'] is not None else 'last'} | {r['min_steps']} | "
              f"{'yes' if r['stopped_early'] else 'no'} |")
    means = {}
    for rule in args.rules:
        for data_seed in args.data_seeds:
            vals = [r["mae"] for r in rows if r["rule"] == rule and r["data_seed"] == data_seed]
            means[f"{rule}/data{data_seed}"] = round(float(np.mean(vals)), 4)
    print("\nmean over training seeds:", means)
    path = write_json({"rows": rows, "means": means, "args": vars(args), "machine": machine(),
                       "threads": args.threads}, args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
