"""``evta augment``: soft terminal targets for failed episodes (:func:`evta.training.augment.augment_store`)."""

from __future__ import annotations

import argparse
import math

import numpy as np

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.training.augment import AugmentConfig, augment_store

CONFIGS = (AugmentConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, AugmentConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(AugmentConfig, args)
    report = augment_store(cfg.store, cfg.out, encoder=cfg.encoder, eps=cfg.eps, min_samples=cfg.min_samples,
                           scale=cfg.scale, temperature=cfg.temperature, center=cfg.center,
                           report_path=cfg.report, max_frames=cfg.max_frames, obs_set=cfg.obs_set)
    failures = [a for a in report["assignments"] if not a["success"]]
    soft = [a["target"] for a in failures if a["distance"] is not None]
    print(f"{len(report['assignments'])} episodes, {len(failures)} failures "
          f"({len(soft)} with soft targets, mean {np.mean(soft) if soft else math.nan:.3f}) "
          f"across {len(report['tasks'])} tasks -> {cfg.out}; report {report['report_path']}")
    for task, info in report["tasks"].items():
        if info["note"]:
            print(f"  {task}: {info['note']}")
    return 0
