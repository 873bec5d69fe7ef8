"""TD on the random walk with the small backbone reading the newest w frames of x_t⁺ (context=window)
vs all w+1 frames (context=all), with the online network trained on w-frame windows only or on both
lengths (``long_windows``), and the shifted-window x_t⁺ variant for reference.

    .venv/bin/python bench/context_ablation.py [--episodes 300] [--epochs 30] [--seeds 0 1]

Prints mean absolute error against the closed-form success probability and writes
bench/out/context_ablation.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from evta.envs.synthetic import make_dataset
from evta.models.reward_model import ModelConfig, RewardModel
from evta.training.loop import EpisodeSource, TrainConfig, fit_normalizers, train

VARIANTS = {  # name: (context, shifted_next, long_windows)
    "newest w frames": ("window", False, 0.0),
    "all w+1 frames, online on w": ("all", False, 0.0),
    "all w+1 frames, online on both lengths": ("all", False, 0.5),
    "shifted x_t+": ("window", True, 0.0),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--out", default="bench/out/context_ablation.json")
    args = ap.parse_args()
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
    print("\n| x_t+ read as | MAE vs true p (mean over seeds) | per seed |\n|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['mae_mean']:.3f} | {', '.join(f'{e:.3f}' for e in r['mae'])} |")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
