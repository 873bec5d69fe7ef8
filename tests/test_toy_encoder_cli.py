"""A toy image encoder (``toy_encoder.py``: one file, one registration line) chosen by name through ``evta train``
and through the benchmark's training and evaluation steps."""

from __future__ import annotations

import json

import numpy as np
import torch

from evta.data.episode import Episode
from evta.data.store import EpisodeStore
from evta.models.reward_model import RewardModel

H = 8


def _episode(seed: int, frames: int = 10) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(task="push the puck", success=bool(seed % 2), name=f"rgb{seed}",
                   observations={"corner": rng.integers(0, 256, (frames, H, H, 3), dtype=np.uint8),
                                 "proprio": rng.standard_normal((frames, 4)).astype(np.float32)})


def _store(path, seeds) -> EpisodeStore:
    store = EpisodeStore(path)
    for i in seeds:
        store.append(_episode(i), source="synthetic", seed=i)
    return store


def test_the_toy_encoder_trains_through_evta_train(tmp_path):
    import toy_encoder  # noqa: F401  (its registration line makes "toy-mean" a choice)
    from evta.cli import main

    torch.set_num_threads(1)
    _store(tmp_path / "store", range(6))
    out = tmp_path / "toy"
    argv = ["train", "--store", str(tmp_path / "store"), "--out", str(out), "--image-encoder", "toy-mean",
            "--epochs", "1", "--text-encoder", "hash", "--d-model", "16", "--n-layers", "1", "--anchor-every", "2",
            "--threads", "1", "--no-progress-bar"]
    assert main(argv) == 0
    assert json.loads((out / "train_log.json").read_text())["config"]["image_encoder"] == "toy-mean"
    model = RewardModel.from_pretrained(out / "model")
    assert model.config.image_encoder == "toy-mean" and type(model.conv).__name__ == "MeanColourEncoder"


def test_the_toy_encoder_trains_and_is_evaluated_through_the_benchmark(tmp_path):
    import toy_encoder  # noqa: F401
    from evta.pipelines import benchmark
    from evta.pipelines.benchmark import BenchmarkConfig

    torch.set_num_threads(1)
    paths = {"train_rollouts": _store(tmp_path / "train", range(8)).root,
             "eval_demos": _store(tmp_path / "demos", [1, 3, 5]).root,
             "eval_rollouts": _store(tmp_path / "rollouts", range(10, 16)).root}
    cfg = BenchmarkConfig(tasks=["push-v3"], methods=["td"], epochs=1, d_model=16, n_layers=1, text_encoder="hash",
                          anchor_every=2, threads=1, jobs=1, progress_bar=False, every=2, image_encoder="toy-mean")
    timings = benchmark.Timings(tmp_path / "timings.json")
    model = benchmark.train_method(cfg, "td", 0, paths, tmp_path / "runs", timings)
    assert model.config.image_encoder == "toy-mean" and type(model.conv).__name__ == "MeanColourEncoder"
    results = benchmark.evaluate_method(cfg, "td", 0, model, paths, tmp_path / "runs", timings)
    assert np.isfinite(results["average"]["mse"])
