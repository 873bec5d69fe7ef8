"""``evta score``: per-step success probabilities for every episode of a store (:func:`evta.eval.score.score_store`)."""

from __future__ import annotations

import argparse

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.data.store import open_store
from evta.eval.score import ScoreConfig, score_store
from evta.models.factory import load_model

CONFIGS = (ScoreConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, ScoreConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(ScoreConfig, args)
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    store = open_store(cfg.store)
    model = load_model(cfg.model)
    stats = score_store(model, store, cfg.out, progress=cfg.progress)
    print(f"scored {stats['episodes']} episodes ({stats['frames']} frames, "
          f"{stats['frames_per_second']:.0f} frames/s) -> {cfg.out}")
    return 0
