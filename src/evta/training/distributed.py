""":func:`train_accelerate`: :func:`evta.training.trainer.train` with accelerate settings, the function behind
``evta train-dist`` (:mod:`evta.cli.train_dist`: the same loop under a launcher, with the Qwen3-VL preset).

The loop is the same as ``evta train``'s: every optimizer step takes the same global batch whatever the
number of processes and micro-batches (a 2-process run follows the 1-process run; a test checks it on
CPU with gloo), it checkpoints every epoch and every ``--checkpoint-every`` steps, and a rerun of the
same command resumes. Data parallel only (DDP); accelerate's sharded modes are refused.

Run on GPUs (see docs/VLM.md)::

    accelerate launch --num_processes 8 -m evta.cli train-dist --store data/rollouts --out runs/paper \\
        --preset paper --cameras agentview wrist
"""

from __future__ import annotations

from collections.abc import Sequence

from evta.data.episode import Episode
from evta.data.store import EpisodeStore
from evta.models.base import SuccessModel
from evta.models.factory import load_model  # noqa: F401  (also importable from here, as before)
from evta.training.batching import split_step  # noqa: F401  (importable from here, as before)
from evta.training.config import AccelerateConfig, TrainConfig
from evta.training.trainer import train


def train_accelerate(episodes: Sequence[Episode] | EpisodeStore, cfg: TrainConfig | None = None,
                     model: SuccessModel | None = None, acc: AccelerateConfig | None = None) -> SuccessModel:
    """:func:`evta.training.trainer.train` with accelerate settings (the same loop; kept under this name)."""
    return train(episodes, cfg, model=model, acc=acc)
