"""Model selection without the evaluation data: terminal MSE, Kendall τ_a and Brier score on the
validation episodes that ``evta train --val-fraction F --seed S`` held out of the training rollouts.

    .venv/bin/evta train --store DIR/data/seed0/train_rollouts --out runs/sel/td_lr3e-4_e10 \
        --method td --epochs 10 --lr 3e-4 --val-fraction 0.15
    .venv/bin/python experiments/ablations/validation_metrics.py --store DIR/data/seed0/train_rollouts runs/sel/*

A run stopped before it finished (no ``train_log.json`` yet) is read from its resumable
``checkpoint.safetensors``: the best-validation weights so far, and the epochs and steps run until then.

``--at-steps N ...`` (after the run directories) adds a comparison at equal optimizer steps from the runs' own logs: for each N, the
validation figures each run logged at its last epoch ending at or before step N (every epoch logs the
Brier score, the terminal MSE and τ_a of its validation split), so runs that stopped at different
epochs are also compared at the same training budget.

Prints the tables and writes runs/experiments/validation_metrics.json.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from evta.config import opt, required, same_as
from evta.data.store import open_store
from evta.models.reward_model import ModelConfig, RewardModel
from evta.results import Column, parse_config, print_table, write_result
from evta.training.config import TrainConfig
from evta.training.source import EpisodeSource
from evta.training.validation import split_validation, validation_metrics


def from_checkpoint(run: Path, val_fraction: float, seed: int) -> tuple[dict, RewardModel]:
    """The log and the best-validation model of a run stopped before it wrote ``model/``."""
    from safetensors import safe_open

    with safe_open(str(run / "checkpoint.safetensors"), framework="pt") as fh:
        meta = json.loads(fh.metadata()["evta-train"])
        best = {k[len("best."):]: fh.get_tensor(k) for k in fh.keys() if k.startswith("best.")}  # noqa: SIM118
    cfg = meta["train_config"]
    if (cfg["val_fraction"], cfg["seed"]) != (val_fraction, seed):
        raise SystemExit(f"{run}: trained with --val-fraction {cfg['val_fraction']} --seed {cfg['seed']}, not "
                         f"{val_fraction} / {seed}")
    if not best:
        raise SystemExit(f"{run}: its checkpoint holds no validated epoch yet")
    model = RewardModel(ModelConfig(**meta["model_config"]))
    model.load_state_dict(best)
    return {"config": cfg, **meta["progress"]}, model


def at_step(history: list[dict], steps: int) -> dict:
    """The validation figures of the last epoch that ended at or before ``steps`` optimizer steps (runs
    logged before the terminal MSE and τ_a were logged per epoch carry the Brier score only)."""
    done = [h for h in history if h["step"] <= steps and "val_score" in h]
    if not done:
        return {"epoch": None}
    last = done[-1]
    return {"epoch": last["epoch"], "at_step": last["step"],
            **{k: last[k] for k in ("val_score", "val_terminal_mse", "val_tau_a") if k in last}}


@dataclasses.dataclass(kw_only=True)  # the positional runs come last on the command line
class ValidationMetricsConfig:
    """The options of ``validation_metrics.py``."""

    store: str = required("the training rollouts the runs were trained on")
    val_fraction: float = same_as(TrainConfig, "val_fraction", default=0.15)
    seed: int = same_as(TrainConfig, "seed", help="the runs' --seed (it draws the validation split)")
    out: str = opt("runs/experiments/validation_metrics.json", "JSON written here")
    at_steps: list[int] = opt([], "also compare the runs' logged validation figures at these optimizer steps "
                                  "(give it after the run directories)")
    runs: list[str] = required("evta train --out directories", positional=True, nargs="+")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(ValidationMetricsConfig, __doc__, argv)
    source = EpisodeSource(open_store(args.store), cache=512)
    _, val = split_validation(source, args.val_fraction, args.seed)
    rows, histories = [], []
    for run in args.runs:
        if not (Path(run) / "train_log.json").exists():
            log, model = from_checkpoint(Path(run), args.val_fraction, args.seed)
        else:
            log = json.loads((Path(run) / "train_log.json").read_text())
            if log.get("val_episodes") != len(val):
                raise SystemExit(f"{run}: trained with {log.get('val_episodes')} validation episodes, but "
                                 f"--val-fraction {args.val_fraction} --seed {args.seed} gives {len(val)}")
            model = RewardModel.from_pretrained(Path(run) / "model")
        model.eval()
        histories.append((run, log["history"]))
        cfg = log["config"]
        scores = validation_metrics(model, source, val, TrainConfig(method=cfg["method"]))
        rows.append({"run": run, "method": cfg["method"], "lr": cfg["lr"], "epochs": len(log["history"]),
                     "anchor_every": cfg.get("anchor_every", 0), "terminal_weight": cfg.get("terminal_weight", 1.0),
                     "context": cfg.get("context", "window"), "long_windows": cfg.get("long_windows", 0.0),
                     "best_epoch": log["best_epoch"], "steps": log["step"],
                     "mse": scores.get("val_terminal_mse", float("nan")),
                     "tau_a": scores.get("val_tau_a", float("nan")), "brier": scores["val_score"]})
    columns = [Column("run"), Column("method"), Column("lr", "lr", ".0e"), Column("anchor_every", "k"),
               Column("terminal_weight", "w_T", ".1f"), Column("context"), Column("long_windows", "long", ".2f"),
               Column("epochs", "ep"), Column("best_epoch_from_1", "best"), Column("steps"), Column("mse", "MSE", ".3f"),
               Column("tau_a", "tau_a", ".3f"), Column("brier", "Brier", ".3f")]
    print_table([{**r, "best_epoch_from_1": r["best_epoch"] + 1} for r in rows], columns)
    at_steps = [{"run": run, "steps": n, **at_step(history, n)} for run, history in histories for n in args.at_steps]
    if at_steps:  # an epoch of None: no epoch had finished by then
        print_table([{**r, "epoch": None if r["epoch"] is None else r["epoch"] + 1} for r in at_steps],
                    [Column("run"), Column("steps"), Column("epoch"), Column("at_step", "at step"),
                     Column("val_terminal_mse", "MSE", ".3f"), Column("val_tau_a", "tau_a", ".3f"),
                     Column("val_score", "Brier", ".3f")], title="")
    write_result(args.out, "validation_metrics", kind="experiment", config=args, rows=rows, columns=columns,
                 summary={"validation_episodes": len(val), "at_steps": at_steps},
                 headline="; ".join(f"{r['run']}: Brier {r['brier']:.3f}" for r in rows))

if __name__ == "__main__":
    main()
