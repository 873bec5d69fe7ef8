"""``evta calibrate-bc``: choose, per task, how many expert demos a behaviour-cloned policy learns from so that its
stochastic success lands in a band (:func:`evta.envs.bc.calibrate_bc`); ``evta collect --policy bc`` reads it."""

from __future__ import annotations

import argparse

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.envs.bc import BCCalibrateConfig, calibrate_bc

CONFIGS = (BCCalibrateConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, BCCalibrateConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(BCCalibrateConfig, args)
    entries = calibrate_bc(cfg)
    print(f"{'task':24s} {'demos':>5s} {'sigma':>6s} {'cap':>4s} {'success':>8s} {'in band':>8s}")
    for task, e in entries.items():
        print(f"{task:24s} {e['num_demos']:5d} {e['sigma']:6.2f} {e['max_steps']:4d} {e['success_rate']:8.0%} "
              f"{'yes' if e['in_band'] else 'no':>8s}")
    print(f"wrote {cfg.out}")
    return 0
