"""Named configurations. ``PAPER_PRESET`` is the paper's eVTA0 setup (appendix C, "Implementation of eVTA0").

From the paper: Qwen3-VL-4B-Instruct, LoRA rank 16 (α 32, dropout 0.05 on the attention and MLP
projections), the appendix-B instruction prompt, a third-person and a wrist image per frame and nothing
else (observation set ``cameras``: no robot state), window 5,
stride 2, 5 epochs, batch 32, learning rate 1e-5, target update every K = 16 steps with α = 0.1, weight
decay 0.01 and gradient clipping 0.5 (the last two are listed in its real-world table).

Choices the paper leaves open, made here: ``chunk = 1`` (each batch holds 32 independently sampled
anchors, like the paper's mini-batches of tuples, rather than runs of consecutive anchors); images at
256x256 (Qwen3-VL's processor's smallest default area, 64 visual tokens per image).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from evta.training.config import AccelerateConfig, TrainConfig


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    train: dict[str, Any]
    model: dict[str, Any]
    accelerate: dict[str, Any]
    notes: str = ""

    def train_config(self, **overrides: Any) -> TrainConfig:
        return TrainConfig(**{**self.train, **overrides})

    def model_config(self, **overrides: Any):
        from evta.models.qwen3vl import Qwen3VLRewardConfig

        return Qwen3VLRewardConfig(**{**self.model, **overrides})

    def accelerate_config(self, **overrides: Any) -> AccelerateConfig:
        return AccelerateConfig(**{**self.accelerate, **overrides})


PAPER_PRESET = Preset(
    name="paper",
    train=dict(method="td", window=5, stride=2, epochs=5, batch_size=32, chunk=1, lr=1e-5, weight_decay=0.01,
               grad_clip=0.5, ema_every=16, ema_alpha=0.1, seed=0, obs_set="cameras"),
    model=dict(base_model="Qwen/Qwen3-VL-4B-Instruct", window=5, stride=2, lora_rank=16, lora_alpha=32,
               lora_dropout=0.05, image_size=(256, 256), dtype="auto"),
    accelerate=dict(mixed_precision="auto", grad_accum=1),
    notes="eVTA0 as in the paper's appendix C; chunk=1 and 256x256 images are evta's choices.",
)

PRESETS = {PAPER_PRESET.name: PAPER_PRESET}
