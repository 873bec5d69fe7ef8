"""Does the image encoder limit the benchmark's terminal error? The `demo` preset's training recipe on the
39-d state alone (cameras dropped from every episode), on one seed of an ``evta demo`` run's data.

    .venv/bin/python bench/state_only.py --run /work/demo_runs/demo3 --seed 0 --method td

Trains with the preset's settings (10 epochs, lr 3e-4, 15% validation split, K as given), evaluates on
the run's held-out demos and rollouts (every 3 stored frames, as the preset) and on its own training
rollouts, prints one JSON line and writes bench/out/state_only_<method>_e<epochs>_seed<S>.json. The model reads
observation set ``privileged`` (the only key left, the simulator's full state); compare with the run's own
model in its REPORT.md (its observation set is ``config.obs_set`` in the run's benchmark.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from evta.data.store import open_store
from evta.eval.evaluate import evaluate
from evta.training.loop import TrainConfig, train

KEYS = ("voc", "vroc", "mse", "tau_a",
        "mse_failure_high", "mse_success_low", "mse_failure_low", "mse_success_high")


def state_only(path: Path) -> list:
    return [dataclasses.replace(ep, observations={"state": ep.observations["state"]}) for ep in open_store(path)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="an evta demo --out directory")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", default="td", choices=["td", "mc"])
    ap.add_argument("--ema-every", type=int, default=16)
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--text-encoder", default="minilm", choices=["minilm", "hash"],
                    help="task-text encoder (the preset's: minilm; hash for a quick smoke run)")
    ap.add_argument("--out", default=None,
                    help="JSON output (default bench/out/state_only_<method>_e<epochs>_seed<S>.json)")
    args = ap.parse_args()
    data = Path(args.run) / "data" / f"seed{args.seed}"
    train_eps = state_only(data / "train_rollouts")
    start = time.perf_counter()
    model = train(train_eps, TrainConfig(method=args.method, epochs=args.epochs, lr=3e-4, val_fraction=0.15,
                                         seed=args.seed, ema_every=args.ema_every, threads=args.threads,
                                         text_encoder=args.text_encoder,
                                         obs_set="privileged", progress_bar=False))
    seconds = time.perf_counter() - start
    held_out = evaluate(model, state_only(data / "eval_demos"), state_only(data / "eval_rollouts"), every=3)
    fit = evaluate(model, [], train_eps)
    row = {"run": args.run, "seed": args.seed, "method": args.method, "ema_every": args.ema_every,
           "epochs": args.epochs, "train_s": round(seconds, 1), "best_epoch": model.training_log["best_epoch"],
           "held_out": {k: held_out["average"][k] for k in KEYS},
           "train_rollouts": {k: fit["average"][k] for k in KEYS if k not in ("voc", "vroc")}}
    print(json.dumps(row))
    out = Path(args.out or f"bench/out/state_only_{args.method}_e{args.epochs}_seed{args.seed}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(row, indent=1) + "\n")


if __name__ == "__main__":
    main()
