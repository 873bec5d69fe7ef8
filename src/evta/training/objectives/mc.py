"""Monte-Carlo regression: every window regresses on its episode's outcome, ``y_t = z``."""

from __future__ import annotations

from evta.training.objectives.base import Objective, register_objective


class MCObjective(Objective):
    """``y_t = z``: the base objective's outcome label, with no target network."""

    reward_kind = "mc"


register_objective("mc")(MCObjective)
