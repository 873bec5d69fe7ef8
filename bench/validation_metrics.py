"""Model selection without the evaluation data: terminal MSE, Kendall τ_a and Brier score on the
validation episodes that ``evta train --val-fraction F --seed S`` held out of the training rollouts.

    .venv/bin/evta train --store DIR/data/seed0/train_rollouts --out runs/sel/td_lr3e-4_e10 \
        --method td --epochs 10 --lr 3e-4 --val-fraction 0.15
    .venv/bin/python bench/validation_metrics.py --store DIR/data/seed0/train_rollouts runs/sel/*

A run stopped before it finished (no ``train_log.json`` yet) is read from its resumable
``checkpoint.safetensors``: the best-validation weights so far, and the epochs and steps run until then.

``--at-steps N ...`` (after the run directories) adds a comparison at equal optimizer steps from the runs' own logs: for each N, the
validation figures each run logged at its last epoch ending at or before step N (every epoch logs the
Brier score, the terminal MSE and τ_a of its validation split), so runs that stopped at different
epochs are also compared at the same training budget.

Prints the tables and writes bench/out/validation_metrics.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from evta.data.store import open_store
from evta.models.reward_model import ModelConfig, RewardModel
from evta.training.loop import EpisodeSource, TrainConfig, split_validation, validation_metrics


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True, help="the training rollouts the runs were trained on")
    ap.add_argument("--val-fraction", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0, help="the runs' --seed (it draws the validation split)")
    ap.add_argument("--out", default="bench/out/validation_metrics.json", help="JSON written here")
    ap.add_argument("--at-steps", type=int, nargs="*", default=[],
                    help="also compare the runs' logged validation figures at these optimizer steps "
                         "(give it after the run directories)")
    ap.add_argument("runs", nargs="+", help="evta train --out directories")
    args = ap.parse_args()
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
    print(f"{'run':32s} {'method':6s} {'lr':>7s} {'k':>3s} {'w_T':>4s} {'context':7s} {'long':>4s} {'ep':>3s} "
          f"{'best':>4s} {'steps':>6s} {'MSE':>6s} {'tau_a':>6s} {'Brier':>6s}")
    for r in rows:
        print(f"{r['run'][-32:]:32s} {r['method']:6s} {r['lr']:7.0e} {r['anchor_every']:3d} "
              f"{r['terminal_weight']:4.1f} {r['context']:7s} {r['long_windows']:4.2f} {r['epochs']:3d} "
              f"{r['best_epoch'] + 1:4d} {r['steps']:6d} {r['mse']:6.3f} {r['tau_a']:6.3f} {r['brier']:6.3f}")
    at_steps = [{"run": run, "steps": n, **at_step(history, n)} for run, history in histories for n in args.at_steps]
    if at_steps:
        print(f"\n{'run':32s} {'steps':>6s} {'epoch':>5s} {'at step':>7s} {'MSE':>6s} {'tau_a':>6s} {'Brier':>6s}")
        for r in at_steps:
            if r["epoch"] is None:
                print(f"{r['run'][-32:]:32s} {r['steps']:6d}  (no epoch finished by then)")
                continue
            print(f"{r['run'][-32:]:32s} {r['steps']:6d} {r['epoch'] + 1:5d} {r['at_step']:7d} "
                  f"{r.get('val_terminal_mse', float('nan')):6.3f} {r.get('val_tau_a', float('nan')):6.3f} "
                  f"{r['val_score']:6.3f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"store": args.store, "validation_episodes": len(val), "runs": rows,
                               "at_steps": at_steps}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
