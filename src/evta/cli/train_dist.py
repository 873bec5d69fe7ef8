"""``evta train-dist``: :func:`evta.training.trainer.train` (one loop, on accelerate) under a launcher, with
the Qwen3-VL preset.

The loop is the same as ``evta train``'s: every optimizer step takes the same global batch whatever the
number of processes and micro-batches, it checkpoints every epoch and every ``--checkpoint-every`` steps,
and a rerun of the same command resumes. Data parallel only (DDP); accelerate's sharded modes are refused.

Run on GPUs (see docs/VLM.md)::

    accelerate launch --num_processes 8 -m evta.cli train-dist --store data/rollouts --out runs/paper \\
        --preset paper --cameras agentview wrist
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from typing import Any

import torch

from evta.cli.train import TrainRunConfig, report_finish
from evta.config import add_dataclass_arguments, dataclass_from_args, explicit_fields, opt, same_as
from evta.data.episode import Episode
from evta.data.store import EpisodeStore, open_store
from evta.models.base import SuccessModel
from evta.models.factory import load_model
from evta.training.config import AccelerateConfig, TrainConfig
from evta.training.presets import PAPER_PRESET, PRESETS
from evta.training.trainer import train


@dataclasses.dataclass
class TrainDistConfig:
    """The options of ``evta train-dist`` beyond the training (:class:`TrainConfig`) and accelerate
    (:class:`AccelerateConfig`) settings: data, output, preset and the preset model's overrides."""

    store: list[str] = same_as(TrainRunConfig, "store")
    out: str = same_as(TrainRunConfig, "out", help="output directory (model/, train_log.json)")
    init: str | None = same_as(TrainRunConfig, "init", help="start from this model directory (either backbone)")
    preset: str | None = opt(None, "paper: Qwen3-VL-4B-Instruct + LoRA and the paper's training settings; a flag "
                                   "given on the command line always wins over the preset", choices=list(PRESETS))
    base_model: str | None = opt(None, "Qwen3-VL id or local path (with --preset)")
    cameras: list[str] | None = opt(None, "image keys in prompt order, third-person first (with --preset)",
                                    nargs="+")
    image_size: tuple[int, int] | None = opt(None, "image height and width (with --preset)", nargs=2,
                                             metavar=("H", "W"))
    local_files_only: bool = opt(False, "never download the base model")


CONFIGS = (TrainDistConfig, TrainConfig, AccelerateConfig)
#: What each preset sets, per config class (shown in ``--help``; a flag given on the command line wins).
CONFIG_PRESETS: dict[str, dict[type, dict[str, Any]]] = {
    name: {TrainDistConfig: preset.model, TrainConfig: preset.train, AccelerateConfig: preset.accelerate}
    for name, preset in PRESETS.items()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    for cls in CONFIGS:
        add_dataclass_arguments(parser, cls, skip=("out_dir",),  # TrainConfig.out_dir is --out
                                presets={name: values[cls] for name, values in CONFIG_PRESETS.items()})


def configs_from_args(args: argparse.Namespace) -> dict[type, Any]:
    """Each config of :data:`CONFIGS` as the command line gives it, a preset's values under the flags given."""
    opts = dataclass_from_args(TrainDistConfig, args)
    if opts.preset == "paper":
        cfg = PAPER_PRESET.train_config(**_explicit_train_fields(args), out_dir=opts.out)
        acc = PAPER_PRESET.accelerate_config(**explicit_fields(AccelerateConfig, args))
    else:
        cfg = dataclass_from_args(TrainConfig, args, out_dir=opts.out)
        acc = dataclass_from_args(AccelerateConfig, args)
    return {TrainDistConfig: opts, TrainConfig: cfg, AccelerateConfig: acc}


def run(args: argparse.Namespace) -> int:
    configs = configs_from_args(args)
    opts, cfg, acc = configs[TrainDistConfig], configs[TrainConfig], configs[AccelerateConfig]
    stores = [open_store(p) for p in opts.store]
    episodes: Sequence[Episode] | EpisodeStore = stores[0] if len(stores) == 1 else [e for s in stores for e in s]
    model: SuccessModel | None = None
    if opts.preset == "paper":
        overrides: dict[str, Any] = {"local_files_only": opts.local_files_only,
                                     "gradient_checkpointing": acc.gradient_checkpointing}
        if opts.base_model:
            overrides["base_model"] = opts.base_model
        if opts.cameras:
            overrides["cameras"] = tuple(opts.cameras)
        if opts.image_size:
            overrides["image_size"] = tuple(opts.image_size)
        if opts.init is None:
            from evta.models.qwen3vl import Qwen3VLRewardModel

            torch.manual_seed(cfg.seed)
            model = Qwen3VLRewardModel(PAPER_PRESET.model_config(**overrides))
    if opts.init:
        model = load_model(opts.init, expect={"window": cfg.window, "stride": cfg.stride})
    model = train(episodes, cfg, model=model, acc=acc)
    from accelerate import PartialState  # the loop's process state: which process is the main one

    if PartialState().is_main_process:
        report_finish(model, opts.out)
    return 0


def _explicit_train_fields(args: argparse.Namespace) -> dict[str, Any]:
    """TrainConfig fields given on the command line override the preset, even when equal to the default."""
    return explicit_fields(TrainConfig, args, skip=("out_dir",))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evta.cli.train_dist", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
