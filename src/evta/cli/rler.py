"""``evta rler``: RL with Evolving Rewards, the closed loop and the fixed-reward baseline (:func:`evta.pipelines.rler.run_rler`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.pipelines.rler import RLERConfig, StopRequested, run_rler

CONFIGS = (RLERConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, RLERConfig)


def config_from_args(args: argparse.Namespace) -> RLERConfig:
    return dataclass_from_args(RLERConfig, args)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    try:
        data = run_rler(cfg)
    except StopRequested as exc:
        print(f"evta rler: {exc}; rerun the same command to continue")
        return 0
    start, last = data["start"], data["rounds"][-1]
    text = (f"{cfg.task} seed {cfg.seed}: success ID {start['success_id']:.2f} -> {last['success_id']:.2f}, "
            f"OOD {start['success_ood']:.2f} -> {last['success_ood']:.2f} after {cfg.rounds} rounds")
    if data["fixed"]:
        text += f"; fixed baseline ID {data['fixed']['success_id']:.2f}, OOD {data['fixed']['success_ood']:.2f}"
    print(f"{text}; wrote {Path(cfg.out) / 'REPORT.md'}")
    return 0
