"""``evta rl``: fine-tune a policy with a chosen reward and algorithm, one table cell (:func:`evta.rl.run.run_cell`)."""

from __future__ import annotations

import argparse

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.rl.algorithms import add_algorithm_arguments, algorithm_from_args, option_classes
from evta.rl.run import CellConfig, run_cell

CONFIGS = (CellConfig, *option_classes())  # the cell's options, then each algorithm's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, CellConfig)
    add_algorithm_arguments(parser)  # --<algo>-<field> of every registered algorithm's config


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(CellConfig, args)
    m = run_cell(cfg, algorithm_from_args(cfg.algo, args))
    print(f"{cfg.task} {cfg.reward}/{cfg.algo} seed {cfg.seed}: success {m['bc_success']:.2f} (BC) -> "
          f"{m['final_success']:.2f} after {cfg.episodes} episodes ({m['seconds']:.0f} s); wrote {cfg.out}")
    return 0
