"""Reward-model objectives, registered by name: ``td`` (eVTA0's TD bootstrapping, one-step or λ-return
targets), ``mc`` (Monte-Carlo regression) and ``progress`` (normalised time on demos). See
:class:`~evta.training.objectives.base.Objective` for the interface and how to add one."""

# ruff: noqa: I001  (the import order is the registration order: td, mc, progress)
from evta.training.objectives.base import (
    OBJECTIVES,
    Objective,
    bf16_autocast,
    forward_windows,
    get_objective,
    make_objective,
    objective_names,
    register_objective,
)
from evta.training.objectives.td import TDObjective, lambda_returns
from evta.training.objectives.mc import MCObjective
from evta.training.objectives.progress import ProgressObjective

__all__ = ["OBJECTIVES", "MCObjective", "Objective", "ProgressObjective", "TDObjective", "bf16_autocast",
           "forward_windows", "get_objective", "lambda_returns", "make_objective", "objective_names",
           "register_objective"]
