"""``evta collect``: roll out a policy in MetaWorld and append the episodes to a store (:func:`evta.data.collect.collect`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.data.collect import CollectConfig, collect

CONFIGS = (CollectConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, CollectConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(CollectConfig, args)
    store = collect(Path(cfg.out), cfg.tasks, policy=cfg.policy, episodes_per_task=cfg.episodes,
                    seed=cfg.seed, workers=cfg.workers, frame_skip=cfg.frame_skip, cameras=cfg.cameras,
                    size=cfg.size, max_steps=cfg.max_steps, round=cfg.round, progress=cfg.progress,
                    schedule=cfg.schedule, layouts=cfg.layouts)
    records = store.records
    wins = sum(r["success"] for r in records)
    print(f"{store.root}: {len(records)} episodes ({wins} successes), "
          f"{sum(r['num_frames'] for r in records)} stored observations")
    return 0
