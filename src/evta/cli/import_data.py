"""``evta import``: read a LeRobot dataset or HDF5 rollouts/demos and append them to an episode store
(:func:`evta.data.io.importer.import_dataset`: idempotent, all or nothing)."""

from __future__ import annotations

import argparse
from pathlib import Path

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.data.io.importer import ImportConfig, import_dataset

CONFIGS = (ImportConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, ImportConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(ImportConfig, args)
    done = import_dataset(cfg)
    if not done.added and not done.skipped:
        print(f"no episodes in {cfg.src}; {cfg.out} left as it was")
        return 0
    print(f"imported {done.added} episodes ({done.successes} successes) from {cfg.src} into {cfg.out} "
          f"(store holds {done.total})")
    if done.skipped:
        print(f"skipped {done.skipped} episodes already in {cfg.out} (same origin: {cfg.format} source "
              f"{Path(cfg.src).resolve()} and episode key)")
    if done.note:
        print(done.note)
    return 0
