"""The one interface every reward-model objective implements, and the registry that names them.

An objective says what it needs (an EMA target network or not; which episodes it trains on), what it regresses
each window on (:meth:`Objective.labels` from the episode, or :meth:`Objective.targets` from a target network),
and how the validation split scores it. Adding one is a new module with a class and one registration line,
``register_objective("name")(MyObjective)`` (or the decorator form); :func:`make_objective` reads the registry,
and nothing else compares method names."""

from __future__ import annotations

from typing import TYPE_CHECKING, ClassVar

import numpy as np
import torch

from evta.models import scoring

if TYPE_CHECKING:  # pragma: no cover
    from evta.data.episode import Episode
    from evta.models.base import SuccessModel
    from evta.training.batching import Batch
    from evta.training.config import TrainConfig
    from evta.training.source import EpisodeSource


class Objective:
    """A training objective: the regression target of every window ``x_t`` and what the loop must provide.

    Subclasses set the class attributes and override what differs from the default, which is a regression
    on the episode's outcome label ``z`` with no target network, scored on validation by the Brier score."""

    name: ClassVar[str] = ""
    uses_target_network: ClassVar[bool] = False
    """Whether the loop keeps an EMA target network ``θ⁻`` (updated every ``ema_every`` steps), builds each
    batch's ``x_t⁺`` windows, and waits for the targets' propagation floor before early stopping."""
    needs_demos: ClassVar[bool] = False
    """Whether it trains on successful episodes only (expert demos) unless ``include_failures`` is set."""
    reports_outcome: ClassVar[bool] = True
    """Whether validation also reports the terminal MSE and Kendall's τ_a of ``p̂(x_T)`` against the outcome."""
    reward_kind: ClassVar[str | None] = None
    """The RL reward (:data:`evta.rl.reward.REWARDS`) a model trained with it gives, if any."""
    options: ClassVar[tuple[str, ...]] = ()
    """The :class:`TrainConfig` fields only this objective reads (a pipeline leaves them at their defaults for
    the others)."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg

    @classmethod
    def check_config(cls, cfg: TrainConfig) -> None:
        """Raise ``ValueError`` for settings that have no effect, or no meaning, with this objective."""

    def training_episodes(self, source: EpisodeSource, ids: list[int], who: str) -> list[int]:
        """The training episodes it learns from, of ``ids``."""
        return ids

    def labels(self, ep: Episode, anchors: np.ndarray, last: int) -> np.ndarray:
        """The label of each anchor of ``ep`` (``last``: its terminal index): the outcome target ``z``."""
        return np.full(len(anchors), ep.target)

    def targets(self, batch: Batch, target_model: SuccessModel | None,
                features: torch.Tensor | None = None) -> torch.Tensor:
        """The regression target per window of ``batch``; ``features``: the encoded frames of a shared batch."""
        return batch.label

    def validation_target(self, ep: Episode) -> np.ndarray | None:
        """What ``p̂`` is scored against on a validation episode, per frame (``None``: the episode is skipped):
        the outcome, which makes the mean squared error the Brier score."""
        return np.full(ep.num_frames, float(ep.success))


OBJECTIVES: dict[str, type[Objective]] = {}
"""name -> objective class, in registration order."""


def register_objective(name: str):
    """``register_objective("td")(TDObjective)``, or ``@register_objective("td")`` above the class."""

    def register(cls: type[Objective]) -> type[Objective]:
        if name in OBJECTIVES and OBJECTIVES[name] is not cls:
            raise ValueError(f"objective {name!r} is already registered ({OBJECTIVES[name].__name__})")
        cls.name = name
        OBJECTIVES[name] = cls
        return cls

    return register


def objective_names() -> tuple[str, ...]:
    return tuple(OBJECTIVES)


def get_objective(name: str, where: str = "TrainConfig.method") -> type[Objective]:
    if name not in OBJECTIVES:
        raise ValueError(f"{where}: unknown {name!r}; choose one of {objective_names()}")
    return OBJECTIVES[name]


def make_objective(cfg: TrainConfig) -> Objective:
    """The objective ``cfg.method`` names, for ``cfg``."""
    return get_objective(cfg.method)(cfg)


def bf16_autocast(model: SuccessModel, enabled: bool):
    """bf16 autocast on the model's device (a no-op context when not enabled)."""
    return torch.autocast(model.device.type, dtype=torch.bfloat16, enabled=enabled)


def forward_windows(model: SuccessModel, tasks: list[str], frames: dict[str, torch.Tensor],
                    local: np.ndarray) -> torch.Tensor:
    """``p̂`` for windows given as indices into a set of frames that are each encoded once."""
    return scoring.score_local(model, tasks, scoring.encode(model, frames, batch_size=None), local)


