"""TD on the random walk with the small backbone reading the newest w frames of x_t⁺ (context=window)
vs all w+1 frames (context=all), with the online network trained on w-frame windows only or on both
lengths (``long_windows``), and the shifted-window x_t⁺ variant for reference.

    .venv/bin/python experiments/ablations/context_ablation.py [--episodes 300] [--epochs 30] [--seeds 0 1]

Prints mean absolute error against the closed-form success probability and writes
runs/experiments/context_ablation.json.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from evta.config import opt, same_as
from evta.envs.synthetic import make_dataset
from evta.models.reward_model import ModelConfig, RewardModel
from evta.results import Column, parse_config, print_table, write_result
from evta.training.config import TrainConfig
from evta.training.prepare import fit_normalizers
from evta.training.source import EpisodeSource
from evta.training.trainer import train

VARIANTS = {  # name: (context, shifted_next, long_windows)
    "newest w frames": ("window", False, 0.0),
    "all w+1 frames, online on w": ("all", False, 0.0),
    "all w+1 frames, online on both lengths": ("all", False, 0.5),
    "shifted x_t+": ("window", True, 0.0),
}


@dataclasses.dataclass
class ContextAblationConfig:
    """The options of ``context_ablation.py``."""

    episodes: int = opt(300, "training walks")
    epochs: int = same_as(TrainConfig, "epochs", default=30)
    seeds: list[int] = opt([0, 1], "training seeds", nargs="+")
    out: str = opt("runs/experiments/context_ablation.json", "JSON written here")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(ContextAblationConfig, __doc__, argv)
    torch.set_num_threads(1)
    train_eps, _ = make_dataset(args.episodes, seed=0)
    test_eps, truth = make_dataset(100, seed=1)
    rows = []
    for name, (context, shifted, long_windows) in VARIANTS.items():
        errors = []
        for seed in args.seeds:
            cfg = TrainConfig(method="td", epochs=args.epochs, lr=1e-3, text_encoder="hash", d_model=32, n_layers=1,
                              progress_bar=False, seed=seed, shifted_next=shifted,
                              long_windows=long_windows, context=context, obs_set="privileged")
            torch.manual_seed(seed)
            model = RewardModel(ModelConfig(obs_spec=train_eps[0].spec(), text_encoder="hash", d_model=32,
                                            n_layers=1, context=context, obs_set="privileged"))
            fit_normalizers(model, EpisodeSource(train_eps), range(len(train_eps)))
            start = time.perf_counter()
            model = train(train_eps, cfg, model=model)
            err = np.concatenate([np.abs(model.predict(e) - t) for e, t in zip(test_eps, truth)])
            errors.append(float(err.mean()))
            print(f"{name:40s} seed {seed}: MAE {errors[-1]:.3f} ({time.perf_counter() - start:.0f} s)", flush=True)
        rows.append({"variant": name, "context": context, "shifted_next": shifted, "long_windows": long_windows,
                     "mae": errors,
                     "mae_mean": float(np.mean(errors))})
    columns = [Column("variant", "x_t+ read as"), Column("mae_mean", "MAE vs true p (mean over seeds)", ".3f"),
               Column("per_seed", "per seed")]
    print_table([{**r, "per_seed": ", ".join(f"{e:.3f}" for e in r["mae"])} for r in rows], columns, title="",
                markdown=True)
    write_result(args.out, "context_ablation", kind="experiment", config=args, rows=rows, columns=columns,
                 headline=", ".join(f"{r['variant']}: MAE {r['mae_mean']:.3f}" for r in rows))


if __name__ == "__main__":
    main()
