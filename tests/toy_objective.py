"""A toy reward-model objective, the whole of it in one file: what adding a method takes (its test registers it
with one line, ``register_objective("toy")(ToyObjective)``, and one more for the benchmark).

It regresses every window on its episode's outcome squeezed into [0.25, 0.75], ``y_t = 0.25 + 0.5·z``, with no
target network; validation scores p̂ against the same squeezed outcome."""

from __future__ import annotations

import numpy as np

from evta.training.objectives import Objective


class ToyObjective(Objective):
    reports_outcome = False

    def labels(self, ep, anchors: np.ndarray, last: int) -> np.ndarray:
        return np.full(len(anchors), 0.25 + 0.5 * ep.target)

    def validation_target(self, ep) -> np.ndarray | None:
        return np.full(ep.num_frames, 0.25 + 0.5 * float(ep.success))
