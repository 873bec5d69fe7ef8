"""The contract every success-probability model backbone fulfils.

Scoring is split in two so that each frame is encoded once (the per-frame cache) and windows are
assembled by gathering encoded frames:

* :meth:`encode_frames` maps ``N`` frames (a dict of observation arrays, one entry per key) to
  per-frame features ``[N, F, d]`` (``F`` tokens per frame: one per camera plus one per vector key for
  the small backbone, the merged vision tokens for a VLM).
* :meth:`score_features` maps a batch of windows of encoded frames ``[B, L, F, d]`` with a frame mask
  ``[B, L]`` (``False`` = left padding) and the tasks to ``p̂ ∈ (0, 1)``, shape ``[B]``.

Training (TD, MC, progress) and scoring, the RL wrapper and the reward server only use these two
methods, :meth:`make_target` / :meth:`ema_update` for the EMA target network, and the save/load pair.

Optional capabilities are declared here with the default a backbone without them has (the Qwen3-VL backbone
overrides most): :attr:`frame_features_shared_with_target`, :attr:`all_trainable_weights_used`,
:attr:`prepare_frames` (None, or a method) with :meth:`encode_prepared`,
:attr:`enable_gradient_checkpointing` (None, or a method), :meth:`checkpoint_state` / :meth:`load_checkpoint_state`,
:attr:`vector_keys` with :meth:`fit_normalizer`, :attr:`obs_set` and :meth:`observation_schema`, and the
:attr:`training_log` training leaves on the model it returns. Code that drives a model reads these instead of
probing with ``getattr``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from evta.data.episode import Episode
from evta.data.schema import ObservationSchema
from evta.data.windows import eval_anchors, index_stride, window_indices
from evta.models import scoring


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded as asked (missing, corrupt, other protocol)."""


def read_safetensors_checkpoint(path: Path, fmt: str, version: int,
                                what: str = "a model directory") -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Read a safetensors checkpoint and the evta header in its metadata; never unpickles."""
    from safetensors import SafetensorError, safe_open

    if not path.exists():
        raise CheckpointError(f"{path}: no such checkpoint file ({what} holds {path.name})")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 (safe_open is not iterable)
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated, corrupted or a pickle?): "
                              f"{exc}") from exc
    try:
        header = json.loads(meta["evta"])
    except (KeyError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{path}: safetensors file without an evta header; not an evta checkpoint") from exc
    if header.get("format") != fmt or header.get("version") != version:
        raise CheckpointError(f"{path}: checkpoint format {header.get('format')!r} v{header.get('version')!r} "
                              f"is not {fmt} v{version}")
    return header, tensors


def check_protocol(have: dict[str, Any], expect: dict[str, Any], where: Path) -> None:
    """Raise unless every field of ``expect`` equals the checkpoint's recorded protocol."""
    for key, value in expect.items():
        if key not in have:
            raise CheckpointError(f"{where}: the checkpoint records no protocol field {key!r}")
        want = list(value) if isinstance(value, tuple) else value
        if have[key] != want:
            raise CheckpointError(f"{where}: protocol mismatch on {key!r}: the checkpoint was trained with "
                                  f"{have[key]!r}, but {want!r} was asked for")


class SuccessModel(nn.Module):
    """Base class: subclasses implement the encoders; windows, caching and prediction live here."""

    window: int
    stride: int

    # ---------------------------------------------------------------- optional capabilities (defaults)
    frame_features_shared_with_target: bool = False
    """Whether the target network's frame features equal the online network's (a frozen shared encoder), so a
    TD batch may encode the frames of ``x_t`` and ``x_t⁺`` once for both."""
    all_trainable_weights_used: bool = False
    """Whether every trainable weight gets a gradient from every step (distributed training then need not look
    for unused parameters)."""
    prepare_frames: Callable[[dict[str, Any]], dict[str, Any]] | None = None
    """A backbone whose frames need CPU preprocessing defines it (the VLM: resize + image processor), and
    :meth:`encode_prepared` for the rest: training then prepares the next batch ahead of the step. None: the
    frames go to :meth:`encode_frames` as they are."""
    enable_gradient_checkpointing: Callable[[], Any] | None = None
    """A backbone with activation checkpointing defines it (a method turning it on); None: it has none."""
    vector_keys: Sequence[str] = ()
    """State-vector keys whose input standardisation :meth:`fit_normalizer` sets from training data."""
    training_log: dict[str, Any] | None = None
    """What training recorded (config, steps, history) on the model it returned; None for a model not trained
    here."""

    def encode_prepared(self, inputs: dict[str, Any]) -> torch.Tensor:
        """:meth:`encode_frames` on :attr:`prepare_frames`' output (backbones that define it)."""
        raise NotImplementedError(f"{type(self).__name__} encodes frames directly (its prepare_frames is None)")

    def fit_normalizer(self, key: str, mean: np.ndarray, std: np.ndarray) -> None:
        raise KeyError(f"{type(self).__name__} has no input standardisation for {key!r} (vector_keys: "
                       f"{list(self.vector_keys)})")

    def checkpoint_state(self) -> dict[str, torch.Tensor]:
        """What a training checkpoint holds of the model: its whole ``state_dict`` here; a backbone with a large
        frozen base names only what training changes."""
        return {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}

    def load_checkpoint_state(self, tensors: dict[str, torch.Tensor]) -> None:
        """Restore what :meth:`checkpoint_state` saved."""
        self.load_state_dict(tensors)

    @property
    def obs_set(self) -> str | None:
        """The observation set the model reads (:mod:`evta.data.observations`), as its config records it."""
        return getattr(getattr(self, "config", None), "obs_set", None)

    def observation_schema(self) -> ObservationSchema | None:
        """The declared features of the keys the model reads (None where the backbone declares none)."""
        return None

    # ---------------------------------------------------------------- to implement
    def encode_frames(self, frames: dict[str, torch.Tensor]) -> torch.Tensor:  # [N, F, d]
        raise NotImplementedError

    def score_features(self, tasks: Sequence[str], features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def make_target(self) -> SuccessModel:
        """A frozen copy for the EMA target ``θ⁻`` (starts equal to ``θ``). Frozen parameters
        (``requires_grad`` False, e.g. a pretrained encoder) are the same tensors in both networks, not copies:
        the EMA leaves them unchanged anyway."""
        import copy

        shared = {id(p): p for p in self.parameters() if not p.requires_grad}
        target = copy.deepcopy(self, memo=shared)
        for p in target.parameters():
            p.requires_grad_(False)
        return target.eval()  # bootstrap targets must not be stochastic (dropout)

    @torch.no_grad()
    def ema_update(self, target: SuccessModel, alpha: float) -> None:
        """``θ⁻ ← α·θ + (1−α)·θ⁻`` (parameters shared by both networks are left as they are)."""
        for p_t, p in zip(target.parameters(), self.parameters()):
            if p_t is p:
                continue
            p_t.mul_(1.0 - alpha).add_(p.detach(), alpha=alpha)
        for b_t, b in zip(target.buffers(), self.buffers()):
            b_t.copy_(b)

    # ---------------------------------------------------------------- shared machinery
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def frames_to_tensors(self, observations: dict[str, np.ndarray], frames: np.ndarray) -> dict[str, torch.Tensor]:
        """Select ``frames`` of an episode's observation arrays as tensors on the model's device."""
        return scoring.as_tensors(self, {k: observations[k][frames] for k in self.observation_keys})

    @property
    def observation_keys(self) -> list[str]:
        raise NotImplementedError

    def windows_from_features(self, features: torch.Tensor, local: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Gather ``[B, L, F, d]`` windows (zeros at padding) and the ``[B, L]`` mask from frame features."""
        return scoring.gather(features, local)

    def score_windows(self, task: str, observations: dict[str, np.ndarray], indices: np.ndarray,
                      batch_size: int = 256) -> torch.Tensor:
        """``p̂`` for windows ``indices [B, L]`` of one episode's frames, encoding each frame once."""
        return scoring.score_episode(self, task, observations, indices, batch_size)

    @torch.no_grad()
    def predict(self, episode: Episode, anchors: np.ndarray | None = None, batch_size: int = 256) -> np.ndarray:
        """``p̂`` at every stored observation (shape ``[T+1]``), or at the given anchors."""
        self.check_episode(episode)
        was_training = self.training
        self.eval()
        try:
            if anchors is None:
                anchors = np.arange(episode.num_frames)
            indices = window_indices(anchors, self.window, index_stride(self.stride, episode.frame_skip))
            return self.score_windows(episode.task, episode.observations, indices, batch_size).float().cpu().numpy()
        finally:
            self.train(was_training)

    @torch.no_grad()
    def predict_eval(self, episode: Episode, every: int = 5) -> np.ndarray:
        """``p̂`` at the VOC anchors ``range(k, T, k)``."""
        return self.predict(episode, eval_anchors(episode.num_frames, every))

    def check_episode(self, episode: Episode) -> None:
        """Raise a clear error when an episode does not match the observation spec the model was built for."""
        raise NotImplementedError
