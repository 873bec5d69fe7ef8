"""Progress from demos: ``y_t = t / T`` on successful episodes (expert demos); failures, when included (e.g.
perturbed-action rollouts), get ``y_t = 0``."""

from __future__ import annotations

import numpy as np

from evta.training.objectives.base import Objective, register_objective


class ProgressObjective(Objective):
    """Normalised time on successes; validation scores the MSE against it on the successful episodes only."""

    needs_demos = True
    reports_outcome = False
    reward_kind = "progress"
    options = ("include_failures",)

    def training_episodes(self, source, ids: list[int], who: str) -> list[int]:
        if self.cfg.include_failures:
            return ids
        ids = [i for i in ids if source.meta[i][3]]
        if not ids:
            raise ValueError(f"{who}: the progress method needs successful episodes (expert demos)")
        return ids

    def labels(self, ep, anchors: np.ndarray, last: int) -> np.ndarray:
        return anchors / max(last, 1) if ep.success else np.zeros(len(anchors))

    def validation_target(self, ep) -> np.ndarray | None:
        if not ep.success:
            return None
        return np.arange(ep.num_frames) / max(ep.num_frames - 1, 1)


register_objective("progress")(ProgressObjective)
