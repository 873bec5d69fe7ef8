"""``evta calibrate``: measure a per-task noise schedule that gives mixed rollouts (:func:`evta.envs.calibrate.calibrate`)."""

from __future__ import annotations

import argparse

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.envs.calibrate import CalibrateConfig, calibrate

CONFIGS = (CalibrateConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, CalibrateConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(CalibrateConfig, args)
    data = calibrate(cfg.tasks, episodes=cfg.episodes, seed=cfg.seed, out=cfg.out, workers=cfg.workers,
                     schedule=cfg.schedule, target=cfg.target, band=tuple(cfg.band), max_steps=cfg.max_steps,
                     mode=cfg.mode, frame_skip=cfg.frame_skip)
    print(f"{'task':24s} {'cap':>4s} {'p_random':>9s} {'std':>6s} {'p_fault':>8s} {'success':>8s}")
    for task, e in data["tasks"].items():
        print(f"{task:24s} {e['max_steps']:4d} {e['random_action_prob']:9.3f} {e['noise_std']:6.2f} "
              f"{e.get('fault_prob', 0.0):8.3f} {e['success_rate']:8.0%}")
    print(f"wrote {cfg.out}")
    return 0
