"""TD bootstrapping (eVTA0): ``y_t = d_t·z + (1−d_t)·p̂_θ⁻(x_t⁺)``, ``θ⁻ ← α·θ + (1−α)·θ⁻`` every ``K`` steps.

Its targets: the one-step target above, or with ``td_lambda > 0`` the truncated λ-return inside each chunk of
consecutive anchors (:func:`lambda_returns`). Soft targets (``td_soft`` in the benchmark) are this objective on
episodes whose ``z`` of a failure was replaced (:mod:`evta.training.augment`)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from evta.models import scoring
from evta.training.objectives.base import Objective, bf16_autocast, forward_windows, register_objective


class TDObjective(Objective):
    uses_target_network = True
    reward_kind = "evta"
    options = ("ema_every", "ema_alpha", "shifted_next", "td_lambda")

    @classmethod
    def check_config(cls, cfg) -> None:
        if cfg.td_lambda and cfg.anchor_every:
            raise ValueError(f"TrainConfig.td_lambda: {cfg.td_lambda} has no effect with anchor_every="
                             f"{cfg.anchor_every}: each sampled anchor is a tuple of its own, so no chunk holds the "
                             "consecutive anchors the λ-return runs over; use anchor_every=0 (--anchor-every 0)")

    def targets(self, batch, target_model, features=None) -> torch.Tensor:
        y, bootstrap = self.one_step_targets(batch, target_model, features)
        if self.cfg.td_lambda:
            return lambda_returns(y, bootstrap, batch.terminal, batch.segments, self.cfg.td_lambda)
        return y

    def one_step_targets(self, batch, target_model, features=None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(y, bootstrap)``: the one-step targets and the target network's ``p̂⁻(x_t⁺)`` they bootstrap from
        (0 at terminal rows of a batch that encodes ``x_t⁺`` separately, where it is multiplied by 0)."""
        with torch.no_grad(), bf16_autocast(target_model, self.cfg.precision != "fp32"):
            if batch.shared:
                bootstrap = scoring.score_local(target_model, batch.tasks, features, batch.next_local).float().cpu()
            else:  # only the rows whose target bootstraps; terminal rows keep 0 (multiplied by d_t = 1 below)
                bootstrap = torch.zeros(len(batch.tasks))
                rows = batch.next_rows
                if len(rows):
                    bootstrap[torch.from_numpy(rows)] = forward_windows(
                        target_model, [batch.tasks[r] for r in rows], batch.next_frames,
                        batch.next_local).float().cpu()
        return batch.terminal * batch.target + (1.0 - batch.terminal) * bootstrap, bootstrap


def lambda_returns(one_step: torch.Tensor, bootstrap: torch.Tensor, terminal: torch.Tensor,
                   segments: Sequence[int], lam: float) -> torch.Tensor:
    """Truncated λ-returns inside each chunk of consecutive anchors (no reward, no discount):
    ``G_j = (1−λ)·p̂⁻(x_j⁺) + λ·G_{j+1}``, ``G = z`` at the terminal anchor and the one-step target at the
    chunk's last anchor. Anchor ``j+1`` of a chunk is the anchor whose window is ``x_j⁺``'s newest w frames."""
    out = one_step.clone()
    start = 0
    for n in segments:
        for k in range(start + n - 2, start - 1, -1):
            if not terminal[k]:
                out[k] = (1.0 - lam) * bootstrap[k] + lam * out[k + 1]
        start += n
    return out


register_objective("td")(TDObjective)
