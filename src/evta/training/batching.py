"""Batches: which anchors an epoch trains on (:func:`epoch_chunks`: chunks of consecutive anchors, or
sampled tuples), and :func:`build_batch`, which gathers the frames a chunk's windows need once per network
(online for ``x_t``, EMA target for ``x_t⁺``) so that a frame shared by several windows is encoded once."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from evta.data.episode import Episode, observation_kind
from evta.data.windows import PAD, compact, index_stride, next_window_indices, window_indices
from evta.models import scoring
from evta.models.base import SuccessModel
from evta.training.objectives import make_objective
from evta.training.source import EpisodeSource

if TYPE_CHECKING:  # pragma: no cover
    from evta.training.config import TrainConfig


@dataclasses.dataclass
class Batch:
    tasks: list[str]
    frames: dict[str, torch.Tensor]  # frames for x_t, each once
    local: np.ndarray  # [B, w] indices into frames (PAD = -1)
    next_frames: dict[str, torch.Tensor] | None  # frames for x_t⁺, each once (TD; None when shared)
    next_local: np.ndarray | None  # [B', w+1] (or [B', w] shifted): into next_frames, or into frames when shared
    terminal: torch.Tensor  # d_t [B]
    target: torch.Tensor  # z [B]
    label: torch.Tensor  # MC / progress label [B]
    segments: tuple[int, ...] = ()  # windows per chunk, in order (consecutive anchors inside each)
    shared: bool = False  # x_t and x_t⁺ index one frame set, encoded once for both networks
    next_rows: np.ndarray | None = None  # the B' rows next_local belongs to (None: every row)
    prepared: Any = None  # frames already preprocessed for the model's encoder (model.prepare_frames)


class Chunk(NamedTuple):
    """Anchors of one episode that go into a batch together; ``long``: their online windows hold
    ``w+1`` frames (see ``TrainConfig.long_windows``); ``shift``: the ``(dy, dx)`` pixel offset of its
    images under random-shift augmentation (see ``TrainConfig.shift_pixels``), ``None`` without it."""

    episode: int
    anchors: tuple[int, ...]
    long: bool = False
    shift: tuple[int, int] | None = None


def chunk_anchors(num_frames: int, start: int, size: int, step: int) -> np.ndarray:
    """The anchors of one chunk: ``start, start+step, …`` (at most ``size``), with ``step`` the window's
    stride in stored frames, so that neighbouring anchors share all but one of their window frames."""
    return np.arange(start, num_frames, step)[:size]


def sampled_anchors(num_frames: int, every: int, phase: int) -> np.ndarray:
    """Anchors ``phase, phase+every, …`` plus the terminal frame (``every`` in stored frames)."""
    last = num_frames - 1
    anchors = np.arange(min(phase, last), last, every)
    return np.append(anchors, last)


def anchor_every_frames(anchor_every: int, frame_skip: int) -> int:
    """``TrainConfig.anchor_every`` (environment steps) in stored frames."""
    if anchor_every % frame_skip:
        raise ValueError(f"anchor_every {anchor_every} is not a multiple of the episode's frame_skip {frame_skip}")
    return anchor_every // frame_skip


def epoch_chunks(source: EpisodeSource, episodes: Sequence[int], chunk: int, seed: int, epoch: int,
                 stride: int = 1, anchor_every: int = 0, long_windows: float = 0.0,
                 shift_pixels: int = 0) -> list[Chunk]:
    """One epoch's chunks, in an order drawn from ``(seed, epoch)``.

    ``anchor_every = 0``: every anchor of every episode once, in chunks of up to ``chunk`` consecutive
    anchors (see :func:`chunk_anchors`). ``anchor_every = k``: every k-th environment step from a phase
    drawn per episode and epoch, plus the terminal frame, one anchor per chunk (tuples are drawn on their
    own across episodes, as in the authors' release). ``long_windows`` of the chunks, drawn from the same
    stream, get ``w+1``-frame online windows. ``shift_pixels > 0`` draws each chunk's image offset from the
    same stream, after everything else (so the anchors and window lengths do not depend on it).
    """
    rng = np.random.default_rng([seed, epoch])
    chunks: list[Chunk] = []
    for i in episodes:
        num_frames, skip = source.meta[i][0], source.meta[i][4]
        if anchor_every:
            every = anchor_every_frames(anchor_every, skip)
            anchors = sampled_anchors(num_frames, every, int(rng.integers(every)))
            chunks += [Chunk(i, (int(a),)) for a in anchors]
            continue
        step = index_stride(stride, skip)
        for residue in range(min(step, num_frames)):
            chunks += [Chunk(i, tuple(int(a) for a in chunk_anchors(num_frames, start, chunk, step)))
                       for start in range(residue, num_frames, step * chunk)]
    if long_windows > 0:
        flags = rng.random(len(chunks)) < long_windows
        chunks = [c._replace(long=bool(f)) for c, f in zip(chunks, flags)]
    order = rng.permutation(len(chunks))
    chunks = [chunks[j] for j in order]
    if shift_pixels > 0:
        shifts = rng.integers(-shift_pixels, shift_pixels + 1, size=(len(chunks), 2))
        chunks = [c._replace(shift=(int(dy), int(dx))) for c, (dy, dx) in zip(chunks, shifts)]
    return chunks


def chunks_per_step(cfg: TrainConfig) -> int:
    """Chunks in one optimizer step: ``batch_size`` windows."""
    return cfg.batch_size if cfg.anchor_every else max(1, cfg.batch_size // cfg.chunk)


def shift_images(images: np.ndarray, shift: tuple[int, int] | None) -> np.ndarray:
    """``images [N, H, W, C]`` moved by ``shift = (dy, dx)`` pixels: the border pixels are repeated into the
    uncovered margin (edge padding, then a crop of the original size). ``None`` or ``(0, 0)``: unchanged."""
    if shift is None or shift == (0, 0):
        return images
    dy, dx = shift
    pad = max(abs(dy), abs(dx))
    h, w = images.shape[1:3]
    padded = np.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    return padded[:, pad + dy:pad + dy + h, pad + dx:pad + dx + w]


def _gather(parts: list[tuple[Episode, np.ndarray, tuple[int, int] | None]], keys: list[str]) -> dict[str, torch.Tensor]:
    """The frames of every ``(episode, frames, shift)`` part, concatenated per key; a part's camera images
    are moved by its shift (see :func:`shift_images`)."""

    def frames_of(ep: Episode, f: np.ndarray, k: str, shift: tuple[int, int] | None) -> np.ndarray:
        x = ep.observations[k][f]
        return shift_images(x, shift) if observation_kind(x) == "image" else x

    return {k: torch.from_numpy(np.concatenate([frames_of(ep, f, k, shift) for ep, f, shift in parts])) for k in keys}


def _offset(local: np.ndarray, offset: int) -> np.ndarray:
    return np.where(local >= 0, local + offset, local)


def _union(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`compact` of two window sets over one frame set: ``(unique_frames, local_a, local_b)``."""
    uniq, local = compact(np.concatenate([a.reshape(-1), b.reshape(-1)]))
    return uniq, local[:a.size].reshape(a.shape), local[a.size:].reshape(b.shape)


def shares_frame_features(model: SuccessModel | None) -> bool:
    """True when the model's frame encoder is frozen and shared with its target (the VLM's vision tower):
    then TD encodes the frames of ``x_t`` and ``x_t⁺`` once for both passes."""
    return model is not None and bool(model.frame_features_shared_with_target)


def build_batch(source: EpisodeSource, chunks: Sequence[Chunk], cfg: TrainConfig, keys: list[str],
                shared: bool = False) -> Batch:
    """A batch of ``chunks``; ``x_t⁺`` windows only for an objective with a target network. ``shared`` (TD with :func:`shares_frame_features`): one frame set per chunk for
    ``x_t`` and ``x_t⁺`` (``next_frames`` is None and ``next_local`` points into ``frames``)."""
    tasks, locals_, next_locals, frames, next_frames, next_rows = [], [], [], [], [], []
    terminal, target, label = [], [], []
    n_frames = n_next = n_rows = 0
    objective = make_objective(cfg)
    need_next = objective.uses_target_network
    # With long windows in the batch every online window has w+1 slots; a w-frame one is left-padded
    # (a masked slot, which the temporal core ignores).
    width = cfg.window + (1 if any(c.long for c in chunks) else 0)
    for i, chunk_anchor_ids, long, shift in chunks:
        ep = source[i]
        last = ep.num_frames - 1
        step = index_stride(cfg.stride, ep.frame_skip)
        anchors = np.asarray(chunk_anchor_ids, dtype=np.int64)
        windows = window_indices(anchors, cfg.window + int(long), step)
        if windows.shape[1] < width:
            windows = np.concatenate([np.full((len(anchors), width - windows.shape[1]), PAD), windows], axis=1)
        if need_next and shared:
            uniq, local, local_n = _union(windows, next_window_indices(anchors, last, cfg.window, step,
                                                                       cfg.shifted_next))
            next_locals.append(_offset(local_n, n_frames))
        else:
            uniq, local = compact(windows)
        frames.append((ep, uniq, shift))
        locals_.append(_offset(local, n_frames))
        n_frames += len(uniq)
        if need_next and not shared:
            # A terminal tuple's target is z: its x_t⁺ is not encoded (its bootstrap would be multiplied by 0).
            live = np.flatnonzero(anchors != last)
            if len(live):
                uniq_n, local_n = compact(next_window_indices(anchors[live], last, cfg.window, step,
                                                              cfg.shifted_next))
                next_frames.append((ep, uniq_n, shift))
                next_locals.append(_offset(local_n, n_next))
                next_rows.append(n_rows + live)
                n_next += len(uniq_n)
        n_rows += len(anchors)
        tasks += [ep.task] * len(anchors)
        terminal.append(anchors == last)
        target.append(np.full(len(anchors), ep.target))
        label.append(objective.labels(ep, anchors, last))
    as_t = lambda parts: torch.from_numpy(np.concatenate(parts).astype(np.float32))  # noqa: E731
    separate = need_next and not shared
    return Batch(tasks=tasks, frames=_gather(frames, keys), local=np.concatenate(locals_),
                 next_frames=_gather(next_frames, keys) if separate and next_frames else None,
                 next_local=(np.concatenate(next_locals) if next_locals else None) if need_next else None,
                 terminal=as_t(terminal), target=as_t(target), label=as_t(label),
                 segments=tuple(len(c.anchors) for c in chunks), shared=need_next and shared,
                 next_rows=(np.concatenate(next_rows) if next_rows else np.zeros(0, np.int64)) if separate else None)


def config_epoch_chunks(source: EpisodeSource, ids: Sequence[int], cfg: TrainConfig, epoch: int) -> list[Chunk]:
    """:func:`epoch_chunks` with ``cfg``'s chunking, anchors and window lengths (every training loop's call)."""
    return epoch_chunks(source, ids, cfg.chunk, cfg.seed, epoch, cfg.stride, cfg.anchor_every, cfg.long_windows,
                        cfg.shift_pixels)


def split_step(chunks: Sequence[Chunk], world: int, accum: int) -> list[list[list[Chunk]]]:
    """``parts[micro][rank]``: contiguous micro-batches, each dealt round-robin over the processes."""
    per_micro = math.ceil(len(chunks) / accum)
    micros = [list(chunks[j:j + per_micro]) for j in range(0, len(chunks), per_micro)]
    return [[micro[r::world] for r in range(world)] for micro in micros]


def batches_ahead(items: Sequence[Any], make: Any, ahead: bool):
    """``make(item)`` for each item in order; with ``ahead`` the next one is made in a background thread while
    the caller works on the current one (closing the generator waits for that thread)."""
    if not ahead:
        for item in items:
            yield make(item)
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="evta-batches") as pool:
        pending = pool.submit(make, items[0]) if items else None
        for item in items[1:]:
            current, pending = pending.result(), pool.submit(make, item)
            yield current
        if pending is not None:
            yield pending.result()


def encode_batch_frames(model: SuccessModel, batch: Batch) -> torch.Tensor:
    """Features of the batch's (online) frames, from its preprocessed form when the batch carries one."""
    if batch.prepared is not None:
        return model.encode_prepared(batch.prepared)
    return scoring.encode(model, batch.frames, batch_size=None)
