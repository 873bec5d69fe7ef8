"""``evta train``: train a reward model (TD, MC or progress) on one or more stores (:func:`evta.training.trainer.train`)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from evta.config import add_dataclass_arguments, dataclass_from_args, opt, required
from evta.data.store import open_store
from evta.models.base import SuccessModel
from evta.models.factory import load_model
from evta.training.config import TrainConfig
from evta.training.trainer import train


@dataclasses.dataclass
class TrainRunConfig:
    """The options of ``evta train`` beyond the training settings (:class:`TrainConfig`): its data and output."""

    store: list[str] = required("episode store(s) to train on", nargs="+")
    out: str = required("output directory (checkpoint, tensorboard, model/)")
    init: str | None = opt(None, "continue from this model directory (e.g. an earlier round)")


CONFIGS = (TrainRunConfig, TrainConfig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, TrainRunConfig)
    add_dataclass_arguments(parser, TrainConfig, skip=("out_dir",))  # out_dir is --out


def report_finish(model: SuccessModel, out: str) -> None:
    """What ``evta train`` / ``train-dist`` print when the loop returns (on the main process)."""
    if model.training_log["paused"]:
        print(f"paused at step {model.training_log['step']}: checkpoint in {out}; rerun without --max-steps "
              "to finish")
    else:
        print(f"model written to {Path(out) / 'model'}")


def run(args: argparse.Namespace) -> int:
    opts = dataclass_from_args(TrainRunConfig, args)
    cfg = dataclass_from_args(TrainConfig, args, out_dir=opts.out)
    stores = [open_store(p) for p in opts.store]
    episodes = stores[0] if len(stores) == 1 else stores
    init = load_model(opts.init, expect={"window": cfg.window, "stride": cfg.stride}) if opts.init else None
    report_finish(train(episodes, cfg, model=init), opts.out)
    return 0
