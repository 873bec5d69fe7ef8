"""``evta collect``: roll out a policy in MetaWorld and append the episodes to a store (:func:`evta.data.collect.collect`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from evta.config import add_dataclass_arguments, dataclass_from_args, explicit_fields
from evta.data.collect import CollectConfig, collect

CONFIGS = (CollectConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, CollectConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(CollectConfig, args)
    cameras, size = cfg.cameras, cfg.size
    if cfg.camera_config is not None:  # the config sets both; given alongside it, they are an error
        given = [f"--{name.replace('_', '-')}" for name in ("cameras", "size") if name in explicit_fields(CollectConfig, args)]
        if given:
            raise ValueError(f"--camera-config {cfg.camera_config} sets the camera and the image size; "
                             f"drop {' and '.join(given)}")
        cameras = size = None
    store = collect(Path(cfg.out), cfg.tasks, policy=cfg.policy, episodes_per_task=cfg.episodes,
                    seed=cfg.seed, workers=cfg.workers, frame_skip=cfg.frame_skip, cameras=cameras,
                    size=size, max_steps=cfg.max_steps, round=cfg.round, progress=cfg.progress,
                    schedule=cfg.schedule, layouts=cfg.layouts, camera_config=cfg.camera_config,
                    bc_schedule=cfg.bc_schedule)
    records = store.records
    wins = sum(r["success"] for r in records)
    print(f"{store.root}: {len(records)} episodes ({wins} successes), "
          f"{sum(r['num_frames'] for r in records)} stored observations")
    return 0
