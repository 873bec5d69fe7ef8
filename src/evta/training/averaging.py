"""A running (Polyak/EMA) average of a model's trainable weights, for validation and the returned model.

Training moves the weights with every step's noise; an exponential moving average of them over the last
``~1/(1 − decay)`` optimizer steps is a cheap ensemble of the recent iterates. It never feeds back into
training (the TD target network ``θ⁻`` is separate and keeps its own interval and rate), so with the
average switched on the online weights follow exactly the path they follow without it. Validation scores
the averaged weights, the best epoch keeps them, and the returned model carries them.

The decay warms up as ``min(decay, (1 + n) / (10 + n))`` after ``n`` updates, so the first steps (random
initialisation) do not dominate the average of a short run.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn


class WeightAverage:
    """An exponential moving average of ``model``'s trainable parameters (frozen ones and buffers are the
    model's own). ``swapped(model)`` puts the average in place for a block and restores the weights after."""

    def __init__(self, model: nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"WeightAverage: decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.updates = 0
        self.shadow = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
        if not self.shadow:
            raise ValueError("WeightAverage: the model has no trainable parameters")

    def current_decay(self) -> float:
        return min(self.decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One step of ``avg ← d·avg + (1 − d)·θ`` (call after every optimizer step)."""
        weight = 1.0 - self.current_decay()
        for name, p in model.named_parameters():
            avg = self.shadow.get(name)
            if avg is not None:
                avg.lerp_(p.detach(), weight)
        self.updates += 1

    @contextlib.contextmanager
    def swapped(self, model: nn.Module) -> Iterator[nn.Module]:
        """``model`` with the averaged weights for the duration of the block; its own weights come back after
        (also when the block raises)."""
        params = dict(model.named_parameters())
        kept = {name: params[name].detach().clone() for name in self.shadow if name in params}
        self.copy_to(model)
        try:
            yield model
        finally:
            with torch.no_grad():
                for name, value in kept.items():
                    params[name].copy_(value)

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Put the averaged weights into ``model`` for good."""
        params = dict(model.named_parameters())
        missing = sorted(set(self.shadow) - set(params))
        if missing:
            raise ValueError(f"WeightAverage: the model has no parameter(s) {missing[:3]}")
        for name, avg in self.shadow.items():
            params[name].copy_(avg)

    def state(self) -> dict[str, torch.Tensor]:
        """The averaged tensors (on the CPU), for a checkpoint; ``updates`` is the step count it records."""
        return {n: v.detach().cpu().contiguous() for n, v in self.shadow.items()}

    @torch.no_grad()
    def load(self, tensors: dict[str, torch.Tensor], updates: int) -> None:
        if set(tensors) != set(self.shadow):
            raise ValueError("WeightAverage: the checkpoint's averaged weights name other parameters "
                             f"({len(tensors)} saved, {len(self.shadow)} trainable now)")
        for name, value in tensors.items():
            self.shadow[name].copy_(value)
        self.updates = int(updates)
