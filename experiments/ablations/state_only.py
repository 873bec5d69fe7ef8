"""Does the image encoder limit the benchmark's terminal error? The `demo` preset's training recipe on the
39-d state alone (cameras dropped from every episode), on one seed of an ``evta demo`` run's data.

    .venv/bin/python experiments/ablations/state_only.py --run /work/demo_runs/demo3 --seed 0 --method td

Trains with the preset's settings (10 epochs, lr 3e-4, 15% validation split, K as given), evaluates on
the run's held-out demos and rollouts (every 3 stored frames, as the preset) and on its own training
rollouts, prints one JSON line and writes runs/experiments/state_only_<method>_e<epochs>_seed<S>.json. The model reads
observation set ``privileged`` (the only key left, the simulator's full state); compare with the run's own
model in its REPORT.md (its observation set is ``config.obs_set`` in the run's benchmark.json).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from evta.config import opt, required, same_as
from evta.data.store import open_store
from evta.eval.evaluate import evaluate
from evta.results import parse_config, print_table, write_result
from evta.training import TrainConfig, train

KEYS = ("voc", "vroc", "mse", "tau_a",
        "mse_failure_high", "mse_success_low", "mse_failure_low", "mse_success_high")


def state_only(path: Path) -> list:
    return [dataclasses.replace(ep, observations={"state": ep.observations["state"]}) for ep in open_store(path)]


@dataclasses.dataclass
class StateOnlyConfig:
    """The options of ``state_only.py``; the rest of the training recipe is the `demo` preset's."""

    run: str = required("an evta demo --out directory")
    seed: int = same_as(TrainConfig, "seed")
    method: str = same_as(TrainConfig, "method", choices=["td", "mc"])
    ema_every: int = same_as(TrainConfig, "ema_every")
    epochs: int = same_as(TrainConfig, "epochs", default=10)
    threads: int = same_as(TrainConfig, "threads", default=1)
    text_encoder: str = same_as(TrainConfig, "text_encoder",
                                help="task-text encoder (the preset's: minilm; hash for a quick smoke run)")
    out: str | None = opt(None, "JSON output (default runs/experiments/state_only_<method>_e<epochs>_seed<S>.json)")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(StateOnlyConfig, __doc__, argv)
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
    print_table([{"on": "held out", **row["held_out"]}, {"on": "training rollouts", **row["train_rollouts"]}],
                title=f"{args.method}, state only, {args.epochs} epochs (best {row['best_epoch']}), {row['train_s']} s")
    out = args.out or f"runs/experiments/state_only_{args.method}_e{args.epochs}_seed{args.seed}.json"
    write_result(out, "state_only", kind="experiment", config=args, rows=[row],
                 headline=f"held-out terminal MSE {row['held_out']['mse']}")


if __name__ == "__main__":
    main()
