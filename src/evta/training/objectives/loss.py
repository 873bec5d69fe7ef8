"""The loss every training loop takes: the mean squared error of ``p̂(x_t)`` against the objective's target
(terminal tuples weighted by ``terminal_weight``), and :func:`regression_targets`, the target per window."""

from __future__ import annotations

import torch

from evta.models import scoring
from evta.models.base import SuccessModel
from evta.training.batching import Batch, encode_batch_frames
from evta.training.config import TrainConfig
from evta.training.objectives.base import bf16_autocast, make_objective


def regression_targets(batch: Batch, cfg: TrainConfig, target_model: SuccessModel | None,
                       features: torch.Tensor | None = None) -> torch.Tensor:
    """The regression target per anchor (the objective's, :meth:`Objective.targets`); ``features``: the encoded
    frames of a shared batch."""
    return make_objective(cfg).targets(batch, target_model, features)


def loss_and_stats(model: SuccessModel, target_model: SuccessModel | None, batch: Batch,
                   cfg: TrainConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The objective, shared by every training loop (single process here, accelerate in distributed)."""
    with bf16_autocast(model, cfg.precision == "bf16"):
        features = encode_batch_frames(model, batch)  # a shared batch's target pass reads them too
    y = regression_targets(batch, cfg, target_model, features).to(model.device)
    with bf16_autocast(model, cfg.precision == "bf16"):
        p = scoring.score_local(model, batch.tasks, features, batch.local).float()
    if cfg.terminal_weight != 1.0:
        weight = (1.0 + (cfg.terminal_weight - 1.0) * batch.terminal).to(p.device)
        loss = torch.sum(weight * (p - y) ** 2) / torch.sum(weight)
    else:
        loss = torch.mean((p - y) ** 2)
    return loss, {"loss": float(loss.detach()), "target_mean": float(y.mean()), "pred_mean": float(p.detach().mean())}
