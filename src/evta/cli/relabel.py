"""``evta relabel``: dense rewards ``r = p̂ − 1`` for every stored episode (:func:`evta.rl.relabel.relabel`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.models.factory import load_model
from evta.rl.relabel import RelabelConfig, read_rewards, relabel

CONFIGS = (RelabelConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, RelabelConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(RelabelConfig, args)
    model = load_model(cfg.model)
    out = relabel(model, cfg.store, cfg.out, batch_size=cfg.batch_size, overwrite=cfg.overwrite,
                  model_name=str(Path(cfg.model).resolve()), progress=True)
    n = sum(1 for _ in read_rewards(out))
    print(f"wrote rewards for {n} episodes to {out}")
    return 0
