"""Scoring, the one path every caller takes: encode each frame once, gather windows, score them.

A window is ``w`` frames of one episode; neighbouring windows share ``w − 1`` of them, so frames are
encoded once (:meth:`SuccessModel.encode_frames` ``→ [N, F, d]``) and windows are gathered from those
features by index (``local [B, L]`` into the ``N`` frames, ``-1`` = padding) before the temporal core
scores them (:meth:`SuccessModel.score_features`). Offline prediction (``model.predict``), training,
the HTTP server, the online gym wrappers and the RLinf plug-in all go through these functions:

* :func:`encode` — features of a set of frames, in micro-batches;
* :func:`gather` — ``[B, L, F, d]`` windows (zeros at padding) and their ``[B, L]`` mask;
* :func:`score_local` — ``p̂`` of windows given as indices into encoded frames;
* :func:`score_episode` — ``p̂`` of windows of one episode's observation arrays;
* :func:`score_jobs` — many episodes' windows at once: every job's frames in one encoding pass (one per
  frame shape, for a model that reads any image size), the windows in chunks;
* :class:`BatchScorer` — :func:`score_jobs` for a long-lived caller (the server, the RLinf plug-in) that
  sees unbounded task strings: it keeps the per-task caches of the ``task_cache`` most recent ones.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from evta.data.windows import PAD, WindowJob, compact

if TYPE_CHECKING:  # pragma: no cover
    from evta.models.base import SuccessModel

ENCODE_BATCH = 256


Job = WindowJob  # windows of one episode: task, observation arrays, indices


def as_tensors(model: SuccessModel, arrays: Mapping[str, np.ndarray | torch.Tensor]) -> dict[str, torch.Tensor]:
    """The model's observation keys of ``arrays`` as tensors on its device."""
    out = {}
    for key in model.observation_keys:  # other keys of the observations are ignored
        if key not in arrays:
            obs_set = getattr(getattr(model, "config", None), "obs_set", None)
            raise ValueError(f"observation has no key {key!r} the reward model needs (model keys "
                             f"{list(model.observation_keys)}, obs_set {obs_set!r}; observation keys {sorted(arrays)})")
        value = arrays[key]
        if not isinstance(value, torch.Tensor):
            value = np.asarray(value)
            if value.dtype not in (np.uint8, np.float32):  # images are uint8, stored vectors float32
                value = value.astype(np.float32)
            value = torch.from_numpy(np.ascontiguousarray(value))
        out[key] = value.to(model.device)
    return out


def encode(model: SuccessModel, arrays: Mapping[str, np.ndarray | torch.Tensor],
           batch_size: int | None = ENCODE_BATCH) -> torch.Tensor:
    """Features ``[N, F, d]`` of ``N`` frames (``arrays[key]`` is ``[N, ...]``), ``batch_size`` frames per
    pass (``None``: one pass, as training does to keep the graph whole)."""
    tensors = as_tensors(model, arrays)
    total = len(next(iter(tensors.values())))
    if batch_size is None or total <= batch_size:
        return model.encode_frames(tensors)
    return torch.cat([model.encode_frames({k: v[start:start + batch_size] for k, v in tensors.items()})
                      for start in range(0, total, batch_size)])


def gather(features: torch.Tensor, local: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, L, F, d]`` windows of ``features [N, F, d]`` at ``local [B, L]`` (zeros at padding) and the mask."""
    idx = (local if isinstance(local, torch.Tensor) else torch.from_numpy(np.asarray(local))).to(features.device)
    mask = idx != PAD
    return masked(features[idx.clamp(min=0)], mask), mask


def masked(windows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Windows with their padded frames zeroed (``mask [B, L]`` true where a frame is real)."""
    return windows * mask[..., None, None].to(windows.dtype)


def score_local(model: SuccessModel, tasks: Sequence[str], features: torch.Tensor, local: np.ndarray,
                batch_size: int | None = None) -> torch.Tensor:
    """``p̂ [B]`` of windows ``local [B, L]`` into encoded frames, ``batch_size`` windows per call (None: one)."""
    step = len(local) if batch_size is None else max(1, int(batch_size))
    out = []
    for start in range(0, len(local), max(1, step)):
        windows, mask = gather(features, local[start:start + step])
        out.append(model.score_features(list(tasks[start:start + step]), windows, mask))
    return torch.cat(out) if out else features.new_zeros(0)


def score_episode(model: SuccessModel, task: str, observations: Mapping[str, np.ndarray], indices: np.ndarray,
                  batch_size: int = ENCODE_BATCH) -> torch.Tensor:
    """``p̂`` of windows ``indices [B, L]`` of one episode's frames, each frame encoded once."""
    frames, local = compact(indices)
    features = encode(model, {k: observations[k][frames] for k in model.observation_keys}, batch_size)
    return score_local(model, [task] * len(local), features, local, batch_size)


def score_jobs(model: SuccessModel, jobs: Sequence[Job], max_batch: int = ENCODE_BATCH) -> list[np.ndarray]:
    """``p̂`` of every job's windows: the frames of all jobs encoded together (jobs whose frames have
    one shape share passes), the windows scored ``max_batch`` at a time."""
    frames_of, locals_, tasks, offset = [], [], [], 0
    for job in jobs:
        frames, local = compact(job.indices)
        frames_of.append({key: job.observations[key][frames] for key in model.observation_keys})
        locals_.append(np.where(local == PAD, PAD, local + offset))
        tasks += [job.task] * len(local)
        offset += len(frames)
    local = np.concatenate(locals_) if locals_ else np.zeros((0, 1), np.int64)
    out = np.zeros(len(local), dtype=np.float32)
    if len(local):
        features = _encode_by_shape(model, frames_of)
        out[:] = score_local(model, tasks, features, local, max_batch).float().cpu().numpy()
    results, start = [], 0
    for lo in locals_:
        results.append(out[start:start + len(lo)])
        start += len(lo)
    return results


def _encode_by_shape(model: SuccessModel, frames_of: list[dict[str, np.ndarray]]) -> torch.Tensor:
    """Features ``[N, F, d]`` of every job's frames in job order; jobs of one frame shape share passes."""
    groups: dict[tuple, list[int]] = {}
    for j, frames in enumerate(frames_of):
        groups.setdefault(tuple(v.shape[1:] for v in frames.values()), []).append(j)
    per_job: list[torch.Tensor | None] = [None] * len(frames_of)
    for members in groups.values():
        arrays = {k: np.concatenate([frames_of[j][k] for j in members]) for k in frames_of[members[0]]}
        features, at = encode(model, arrays), 0
        for j in members:
            n = len(next(iter(frames_of[j].values())))
            per_job[j] = features[at:at + n]
            at += n
    return torch.cat(per_job)  # type: ignore[arg-type]


def forget_task(model: Any, task: str) -> None:
    """Drop what the model and the text encoder keep for one task string (it is recomputed, to the same
    value, if the task comes back)."""
    from evta.models import text

    for holder in (model, getattr(model, "online", None)):
        for name in ("_task_embeddings", "_prefix_cache"):
            cache = getattr(holder, name, None) if holder is not None else None
            if isinstance(cache, dict):
                cache.pop(task, None)
    # text.py keeps one module-wide cache per (encoder, string); a long-lived scorer bounds its share of it.
    with text._LOCK:
        for encoder in text.TEXT_DIMS:
            text._CACHE.pop((encoder, task), None)


class BatchScorer:
    """:func:`score_jobs` with the per-task caches bounded to the ``task_cache`` most recently scored tasks."""

    def __init__(self, model: SuccessModel, max_batch: int = ENCODE_BATCH, task_cache: int = 1024):
        self.model = model.eval()
        self.max_batch, self.task_cache = int(max_batch), int(task_cache)
        self.tasks: collections.OrderedDict[str, None] = collections.OrderedDict()
        """The task strings whose embeddings are kept, least recently scored first."""

    def score(self, jobs: Sequence[Job]) -> list[np.ndarray]:
        for job in jobs:
            self.tasks[job.task] = None
            self.tasks.move_to_end(job.task)
        try:
            with torch.no_grad():
                return score_jobs(self.model, jobs, self.max_batch)
        finally:  # after the call, so a batch with more distinct tasks than the cache holds still scores
            while len(self.tasks) > max(1, self.task_cache):
                forget_task(self.model, self.tasks.popitem(last=False)[0])
