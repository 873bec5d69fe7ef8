"""Training a success-probability model: TD bootstrapping (eVTA0), MC regression, progress-from-demos.

One loop for all three objectives and every way of running it: on accelerate, in one process when called
plainly (``evta train``) and data parallel under a launcher (``evta train-dist``). A batch is a few *chunks* of consecutive anchors of one episode;
the frames a chunk's windows need are encoded once per network (online for ``x_t``, EMA target for
``x_t⁺``) and the windows are gathered from those features, instead of encoding every window's
frames separately.

Targets, per anchor ``t`` of an episode with terminal index ``T`` and terminal target ``z``:

* ``td``: ``y_t = d_t·z + (1−d_t)·p̂_θ⁻(x_t⁺)``, ``θ⁻ ← α·θ + (1−α)·θ⁻`` every ``K`` steps.
* ``mc``: ``y_t = z``.
* ``progress``: ``y_t = t / T`` on successful episodes (expert demos); failures, when included
  (e.g. perturbed-action rollouts), get ``y_t = 0``.

Resumable: with ``out_dir`` set, ``checkpoint.safetensors`` holds model, target, optimizer, best
weights, step and RNG state, written atomically; rerunning the same command continues exactly. A
checkpoint written with another config or for other training data (:func:`data_fingerprint`) is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from evta.config import opt
from evta.data.episode import Episode, observation_kind
from evta.data.observations import DEFAULT_OBS_SET, OBS_SETS, check_obs_set, missing_key_error, select_spec
from evta.data.store import EpisodeStore, write_atomic
from evta.data.windows import PAD, compact, index_stride, next_window_indices, window_indices
from evta.eval.metrics import kendall_tau_a, terminal_mse
from evta.models import scoring
from evta.models.base import CheckpointError, SuccessModel
from evta.models.memory import plan_training_memory, with_oom_advice
from evta.models.reward_model import CONV_CHANNELS, conv_channels_tuple
from evta.progress import set_postfix
from evta.training.averaging import WeightAverage

METHODS = ("td", "mc", "progress")
PRECISIONS = ("fp32", "bf16-target", "bf16")
VAL_SPLITS = ("episode", "layout")


@dataclasses.dataclass
class TrainConfig:
    method: str = opt("td", "objective: td (eVTA0), mc (Monte-Carlo regression) or progress (demos)",
                      choices=list(METHODS))
    window: int = opt(5, "frames per window w")
    stride: int = opt(2, "environment steps between window frames s")
    epochs: int = opt(5, "passes over the training anchors")
    batch_size: int = opt(32, "windows per optimizer step")
    chunk: int = opt(8, "consecutive anchors per chunk (frames shared inside a chunk are encoded once)")
    lr: float = opt(3e-4, "AdamW learning rate")
    weight_decay: float = opt(0.01, "AdamW weight decay")
    grad_clip: float = opt(1.0, "gradient-norm clip (0 disables)")
    ema_every: int = opt(16, "target update interval K, in optimizer steps")
    ema_alpha: float = opt(0.1, "target update rate alpha")
    shifted_next: bool = opt(False, "x_t+ as the w-frame window ending at t+s instead of x_t plus one frame")
    anchor_every: int = opt(16, "anchors every k environment steps (a random phase per episode and epoch) plus "
                               "the terminal frame, each tuple drawn on its own as in the authors' release; "
                               "0: every stored frame, in chunks of consecutive anchors")
    terminal_weight: float = opt(1.0, "loss weight of terminal tuples (d_t = 1) against the others")
    long_windows: float = opt(0.5, "share of chunks whose online windows hold w+1 frames, so that a model "
                                   "reading all of x_t+ (context 'all') is trained on both lengths")
    context: str = opt("all", "frames the temporal core reads: window (the newest w of what it is "
                                 "given) or all (x_t+ read whole)", choices=["window", "all"])
    shift_pixels: int = opt(0, "random-shift image augmentation (as in DrQ/RAD): each training tuple's camera "
                               "images are edge-padded by this many pixels and cropped back at a random "
                               "offset, the same offset for every frame of x_t and x_t+ (0: off)")
    td_lambda: float = opt(0.0, "TD(lambda) inside each chunk of consecutive anchors: the truncated "
                                "lambda-return, bootstrapped at the chunk's end (0: one-step TD)")
    precision: str = opt("fp32", "arithmetic of the training step: fp32, bf16-target (the TD target pass under "
                              "bf16 autocast) or bf16 (the whole forward pass too); bf16 pays only on CPUs "
                              "with AMX or AVX-512-bf16 and on GPUs", choices=list(PRECISIONS))
    weight_average: float = opt(0.0, "decay of a running average of the trainable weights per optimizer step "
                                     "(Polyak/EMA, e.g. 0.98: about the last 50 steps); validation, the best "
                                     "epoch and the returned model use the average, training is unchanged "
                                     "(0: off)")
    patience: int = opt(0, "early stopping: stop after this many epochs without a better validation "
                           "score (needs val_fraction > 0; 0: run every epoch)")
    patience_steps: int = opt(0, "early stopping in optimizer steps: stop once this many steps have passed since "
                                 "the best validation score (validated at each epoch's end; needs val_fraction > 0; "
                                 "0: off). Epochs of sampled anchors are short, so this is the budget-independent "
                                 "form of patience")
    min_steps: int = opt(0, "early stopping never stops, and never picks a best epoch, before this many optimizer "
                            "steps; training may run past --epochs: up to twice the floor plus the patience. -1: "
                            "for TD, the steps its targets need to travel from the terminal frame back to the first "
                            "(K / alpha steps per bootstrap hop of s env steps, over the longest training episode); "
                            "0 for MC and progress. 0: no floor")
    include_failures: bool = opt(False, "progress method: also train on failures with label 0")
    val_fraction: float = opt(0.0, "fraction of training episodes held out for early stopping (0: none)")
    val_split: str = opt("episode", "how the validation split is drawn: episode (per task and outcome) or layout "
                                    "(whole initial object/goal layouts per task, so none of them is trained on; "
                                    "MetaWorld's is read from the stored simulator state)", choices=list(VAL_SPLITS))
    seed: int = opt(0, "seed for initialisation, data order and the validation split")
    text_encoder: str = opt("minilm", "frozen task-text encoder", choices=["minilm", "hash"])
    obs_set: str = opt(DEFAULT_OBS_SET, "observations the model reads: cameras+proprio (cameras + the robot's own "
                       "'proprio' state), cameras, or privileged (every stored key, simulator state included)",
                       choices=list(OBS_SETS))
    d_model: int = opt(128, "model width")
    n_layers: int = opt(2, "temporal transformer layers")
    conv_channels: tuple[int, ...] = opt(CONV_CHANNELS, "output channels of the conv encoder's stride-2 layers, "
                                                       "one per layer (each halves the image side)")
    threads: int = opt(0, "torch CPU threads (0: leave torch's default)")
    checkpoint_every: int = opt(200, "optimizer steps between resumable checkpoints (needs out_dir)")
    max_steps: int = opt(0, "pause after this many optimizer steps in total: with an output directory the "
                            "checkpoint is written and model/ is not (rerun without it to finish); 0: no limit")
    cache_episodes: int = opt(32, "decoded episodes kept in memory when streaming from a store")
    progress_bar: bool = opt(True, "show a progress bar")
    out_dir: str | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"TrainConfig.method: unknown {self.method!r}; choose one of {METHODS}")
        check_obs_set(self.obs_set, "TrainConfig.obs_set")  # before any data is read
        for name, least in (("batch_size", 1), ("chunk", 1), ("epochs", 0)):
            if getattr(self, name) < least:
                raise ValueError(f"TrainConfig.{name} must be >= {least}, got {getattr(self, name)}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"TrainConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        if not 0.0 < self.ema_alpha <= 1.0 or self.ema_every < 1:
            raise ValueError("TrainConfig: ema_alpha must be in (0, 1] and ema_every >= 1")
        for name in ("anchor_every", "patience", "patience_steps", "shift_pixels"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.terminal_weight <= 0:
            raise ValueError(f"TrainConfig.terminal_weight must be > 0, got {self.terminal_weight}")
        if not 0.0 <= self.weight_average < 1.0:
            raise ValueError(f"TrainConfig.weight_average must be in [0, 1), got {self.weight_average}")
        if not 0.0 <= self.td_lambda <= 1.0:
            raise ValueError(f"TrainConfig.td_lambda must be in [0, 1], got {self.td_lambda}")
        if self.td_lambda and self.anchor_every and self.method == "td":
            raise ValueError(f"TrainConfig.td_lambda: {self.td_lambda} has no effect with anchor_every="
                             f"{self.anchor_every}: each sampled anchor is a tuple of its own, so no chunk holds the "
                             "consecutive anchors the λ-return runs over; use anchor_every=0 (--anchor-every 0)")
        if not 0.0 <= self.long_windows <= 1.0:
            raise ValueError(f"TrainConfig.long_windows must be in [0, 1], got {self.long_windows}")
        if self.context not in ("window", "all"):
            raise ValueError(f"TrainConfig.context must be 'window' or 'all', got {self.context!r}")
        if self.val_split not in VAL_SPLITS:
            raise ValueError(f"TrainConfig.val_split must be one of {VAL_SPLITS}, got {self.val_split!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        self.conv_channels = conv_channels_tuple(self.conv_channels, "TrainConfig.conv_channels")
        if self.patience and self.val_fraction <= 0:
            raise ValueError("TrainConfig.patience needs a validation split (val_fraction > 0)")
        if self.patience_steps and self.val_fraction <= 0:
            raise ValueError("TrainConfig.patience_steps needs a validation split (val_fraction > 0)")
        if self.min_steps < -1:
            raise ValueError(f"TrainConfig.min_steps must be >= -1 (-1: TD's propagation floor), got {self.min_steps}")

    @property
    def early_stopping(self) -> bool:
        return bool(self.val_fraction > 0 and (self.patience or self.patience_steps))

    def resume_key(self) -> dict[str, Any]:
        """Fields a resumed run must share with the run that wrote the checkpoint. The epoch cap is not one
        of them: nothing in training depends on it but where the loop ends (there is no learning-rate
        schedule), so a run that reached its cap continues, exactly, when it is resumed with a larger one."""
        skip = {"progress_bar", "out_dir", "max_steps", "cache_episodes", "checkpoint_every", "threads", "epochs"}
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in skip}

    def resume_differences(self, logged: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
        """The resume-key fields where a training run that wrote ``logged`` (a checkpoint's or a finished run's
        config, which may hold fields this version no longer compares) differs from this config, as
        ``{field: (logged, now)}``. JSON gives lists for tuples; a run logged before the encoder's size was an
        option trained the default encoder."""
        logged = {"conv_channels": CONV_CHANNELS, "shift_pixels": 0, "val_split": "episode", "weight_average": 0.0,
                  "patience_steps": 0, "min_steps": 0, **logged}
        differences = {}
        for k, now in self.resume_key().items():
            then = logged.get(k)
            then = tuple(then) if isinstance(now, tuple) and isinstance(then, list) else then
            if then != now:
                differences[k] = (then, now)
        return differences

    def same_run(self, logged: dict[str, Any]) -> bool:
        """Whether a training run that wrote ``logged`` shares this config's resume key."""
        return not self.resume_differences(logged)

    def reproduces(self, log: dict[str, Any]) -> bool:
        """Whether a finished run's training log (``train_log.json``) is what this config would train: the
        same resume key, and the same epoch cap or a run that stopped early within this config's cap."""
        logged = log.get("config", {})
        if not self.same_run(logged):
            return False
        stopped_within = bool(log.get("stopped_early")) and log.get("epoch", 0) <= self.epochs
        return logged.get("epochs") == self.epochs or stopped_within


class EpisodeSource:
    """Uniform access to a list of episodes, a store, or several stores; stores are streamed through a
    small LRU cache, so memory does not grow with the amount of stored data."""

    def __init__(self, episodes: Sequence[Episode] | EpisodeStore | Sequence[EpisodeStore], cache: int = 32):
        if isinstance(episodes, EpisodeStore):
            episodes = [episodes]
        self.stores = [e for e in episodes if isinstance(e, EpisodeStore)]
        if self.stores and len(self.stores) != len(episodes):
            raise TypeError("EpisodeSource: give episodes or stores, not a mix")
        self.is_store = bool(self.stores)
        self.items = episodes
        self.cache: OrderedDict[int, Episode] = OrderedDict()
        self.cache_size = max(1, cache)
        if self.is_store:
            self.locations = [(s, j) for s in self.stores for j in range(len(s))]
            self.meta = [(r["num_frames"], r["task"], float(r["target"]), bool(r["success"]),
                          int(r.get("frame_skip", 1))) for s in self.stores for r in s.records]
        else:
            self.meta = [(e.num_frames, e.task, float(e.target), e.success, e.frame_skip) for e in episodes]

    def __len__(self) -> int:
        return len(self.meta)

    def layout_view(self, i: int) -> Episode:
        """Episode ``i`` as far as :func:`evta.data.layouts.episode_layout` reads it: from a store, its
        ``state`` vector alone when it has one (the images are not decoded), else the whole episode."""
        if self.is_store and i not in self.cache:
            store, j = self.locations[i]
            if "state" in store.record(j)["spec"]:
                return store.read(j, keys=("state",))
        return self[i]

    def __getitem__(self, i: int) -> Episode:
        if not self.is_store:
            return self.items[i]
        if i in self.cache:
            self.cache.move_to_end(i)
            return self.cache[i]
        store, j = self.locations[i]
        ep = store[j]
        self.cache[i] = ep
        if len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return ep


# ---------------------------------------------------------------------------------------------- batches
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
    return bool(getattr(model, "frame_features_shared_with_target", False))


def build_batch(source: EpisodeSource, chunks: Sequence[Chunk], cfg: TrainConfig, keys: list[str],
                shared: bool = False) -> Batch:
    """A batch of ``chunks``. ``shared`` (TD with :func:`shares_frame_features`): one frame set per chunk for
    ``x_t`` and ``x_t⁺`` (``next_frames`` is None and ``next_local`` points into ``frames``)."""
    tasks, locals_, next_locals, frames, next_frames, next_rows = [], [], [], [], [], []
    terminal, target, label = [], [], []
    n_frames = n_next = n_rows = 0
    need_next = cfg.method == "td"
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
        if cfg.method == "progress":
            label.append(anchors / max(last, 1) if ep.success else np.zeros(len(anchors)))
        else:
            label.append(np.full(len(anchors), ep.target))
    as_t = lambda parts: torch.from_numpy(np.concatenate(parts).astype(np.float32))  # noqa: E731
    separate = need_next and not shared
    return Batch(tasks=tasks, frames=_gather(frames, keys), local=np.concatenate(locals_),
                 next_frames=_gather(next_frames, keys) if separate and next_frames else None,
                 next_local=(np.concatenate(next_locals) if next_locals else None) if need_next else None,
                 terminal=as_t(terminal), target=as_t(target), label=as_t(label),
                 segments=tuple(len(c.anchors) for c in chunks), shared=need_next and shared,
                 next_rows=(np.concatenate(next_rows) if next_rows else np.zeros(0, np.int64)) if separate else None)


def forward_windows(model: SuccessModel, tasks: list[str], frames: dict[str, torch.Tensor],
                    local: np.ndarray) -> torch.Tensor:
    """``p̂`` for windows given as indices into a set of frames that are each encoded once."""
    return scoring.score_local(model, tasks, scoring.encode(model, frames, batch_size=None), local)


def bf16_autocast(model: SuccessModel, enabled: bool):
    """bf16 autocast on the model's device (a no-op context when not enabled)."""
    return torch.autocast(model.device.type, dtype=torch.bfloat16, enabled=enabled)


def regression_targets(batch: Batch, cfg: TrainConfig, target_model: SuccessModel | None,
                       features: torch.Tensor | None = None) -> torch.Tensor:
    """The regression target per anchor; ``features``: the encoded frames of a shared batch."""
    if cfg.method != "td":
        return batch.label
    with torch.no_grad(), bf16_autocast(target_model, cfg.precision != "fp32"):
        if batch.shared:
            bootstrap = scoring.score_local(target_model, batch.tasks, features, batch.next_local).float().cpu()
        else:  # only the rows whose target bootstraps; terminal rows keep 0 (multiplied by d_t = 1 below)
            bootstrap = torch.zeros(len(batch.tasks))
            rows = batch.next_rows
            if len(rows):
                bootstrap[torch.from_numpy(rows)] = forward_windows(
                    target_model, [batch.tasks[r] for r in rows], batch.next_frames, batch.next_local).float().cpu()
    y = batch.terminal * batch.target + (1.0 - batch.terminal) * bootstrap
    return lambda_returns(y, bootstrap, batch.terminal, batch.segments, cfg.td_lambda) if cfg.td_lambda else y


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


def loss_and_stats(model: SuccessModel, target_model: SuccessModel | None, batch: Batch,
                   cfg: TrainConfig) -> tuple[torch.Tensor, dict[str, float]]:
    """The objective, shared by every training loop (single process here, accelerate in distributed)."""
    with bf16_autocast(model, cfg.precision == "bf16"):
        features = encode_batch_frames(model, batch)  # a shared batch's target pass reads them too
    y = regression_targets(batch, cfg, target_model, features).to(model.device)
    with bf16_autocast(model, cfg.precision == "bf16"):
        p = scoring.score_local(model, batch.tasks, features, batch.local).float()
    if cfg.terminal_weight != 1.0:
        weight = (1.0 + (cfg.terminal_weight - 1.0) * batch.terminal).to(p.device)
        loss = torch.sum(weight * (p - y) ** 2) / torch.sum(weight)
    else:
        loss = torch.mean((p - y) ** 2)
    return loss, {"loss": float(loss.detach()), "target_mean": float(y.mean()), "pred_mean": float(p.detach().mean())}


# ---------------------------------------------------------------------------------------------- helpers
def split_validation(source: EpisodeSource, fraction: float, seed: int,
                     by: str = "episode") -> tuple[list[int], list[int]]:
    """Hold out ``fraction`` of the episodes for early stopping; returns ``(train_ids, val_ids)``.

    ``by="episode"``: per (task, outcome), that fraction of the episodes (at least one where a group has
    >= 4). ``by="layout"``: per task, whole initial layouts (:func:`evta.data.layouts.episode_layout`) in a
    seeded random order until the fraction is reached (at least one layout where a task has >= 4 episodes
    and > 1 layout), so no validation layout occurs in training."""
    if by not in VAL_SPLITS:
        raise ValueError(f"split_validation: by must be one of {VAL_SPLITS}, got {by!r}")
    if fraction <= 0:
        return list(range(len(source))), []
    rng = np.random.default_rng([seed, 7919])
    val: list[int] = []
    if by == "episode":
        groups: dict[tuple[str, bool], list[int]] = {}
        for i, (_, task, _, success, _) in enumerate(source.meta):
            groups.setdefault((task, success), []).append(i)
        for key in sorted(groups):
            members = groups[key]
            k = int(round(fraction * len(members)))
            if len(members) >= 4:
                k = max(k, 1)
            val += [members[j] for j in rng.permutation(len(members))[:k]]
    else:
        from evta.data.layouts import episode_layout

        by_task: dict[str, dict[Any, list[int]]] = {}
        for i in range(len(source)):
            task, layout = episode_layout(source.layout_view(i), _spec_and_where(source, i)[1])
            by_task.setdefault(task, {}).setdefault(layout, []).append(i)
        for task in sorted(by_task):
            layouts = list(by_task[task].values())  # in order of first occurrence
            n = sum(len(members) for members in layouts)
            k = int(round(fraction * n))
            if n >= 4 and len(layouts) > 1:
                k = max(k, 1)
            taken = 0
            for j in rng.permutation(len(layouts)):
                if taken >= k or len(layouts[j]) > k - taken + len(layouts[j]) // 2:
                    continue  # skip a layout that would overshoot the fraction by more than half its size
                val += layouts[j]
                taken += len(layouts[j])
    val_set = set(val)
    return [i for i in range(len(source)) if i not in val_set], sorted(val)


def fit_normalizers(model: SuccessModel, source: EpisodeSource, episodes: Sequence[int]) -> None:
    keys = getattr(model, "vector_keys", [])
    if not keys:
        return
    sums = {k: 0.0 for k in keys}
    squares = {k: 0.0 for k in keys}
    count = 0
    for i in episodes:
        ep = source[i]
        for k in keys:
            x = ep.observations[k].astype(np.float64)
            sums[k] = sums[k] + x.sum(0)
            squares[k] = squares[k] + (x ** 2).sum(0)
        count += ep.num_frames
    for k in keys:
        mean = sums[k] / count
        model.fit_normalizer(k, mean, np.sqrt(np.maximum(squares[k] / count - mean ** 2, 0.0)))


@torch.no_grad()
def validation_metrics(model: SuccessModel, source: EpisodeSource, episodes: Sequence[int],
                       cfg: TrainConfig) -> dict[str, float]:
    """The validation split scored with the current weights. ``val_score`` (lower is better) chooses the
    epoch: for TD/MC the Brier score of p̂ at every anchor against the outcome (a proper scoring rule,
    minimised by the true success probability), for progress the MSE against normalised time on
    successes. TD/MC also report, for reading the curves only, the terminal MSE of ``p̂(x_T)`` against
    the outcome (``val_terminal_mse``) and Kendall's τ_a of ``p̂(x_T)`` per task (``val_tau_a``)."""
    errors, final, outcome, tasks = [], [], [], []
    for i in episodes:
        ep = source[i]
        p = model.predict(ep)
        if cfg.method == "progress":
            if not ep.success:
                continue
            y = np.arange(ep.num_frames) / max(ep.num_frames - 1, 1)
        else:
            y = np.full(ep.num_frames, float(ep.success))
            final.append(float(p[-1]))
            outcome.append(bool(ep.success))
            tasks.append(ep.task)
        errors.append(np.mean((p - y) ** 2))
    out = {"val_score": float(np.mean(errors)) if errors else math.nan}
    if final:
        out["val_terminal_mse"] = terminal_mse(final, outcome)
        tau = kendall_tau_a(tasks, outcome, final)
        if not math.isnan(tau):
            out["val_tau_a"] = tau
    return out


def _spec_and_where(source: EpisodeSource, i: int) -> tuple[dict[str, Any], str]:
    """Episode ``i``'s observation spec (from the store index when streaming) and how errors name it."""
    if source.is_store:
        store, j = source.locations[i]
        return store.record(j)["spec"], f"{store.root / 'episodes' / store.record(j)['file']} (episode {j})"
    label = source.items[i]._where()
    return source.items[i].spec(), label if label != "episode" else f"episode {i} of the training list"


def check_observation_specs(model: SuccessModel, source: EpisodeSource, episodes: Sequence[int]) -> None:
    """Every episode must carry the observations the model reads (its observation set; other keys are
    ignored), in the shapes it was built for (checked up front from the store index or the episodes'
    specs, so a bad episode fails with its name, not mid-run)."""
    config = getattr(model, "config", None)
    want = getattr(config, "obs_spec", None)
    if not want:
        return
    for i in episodes:
        spec, where = _spec_and_where(source, i)
        for key in model.observation_keys:
            if key not in spec:
                raise missing_key_error(where, key, spec, getattr(config, "obs_set", None))
            if list(spec[key]["shape"]) != list(want[key]["shape"]):
                raise ValueError(f"{where}: field 'observations[{key!r}]': shape {list(spec[key]['shape'])} but "
                                 f"the model expects {list(want[key]['shape'])}")


def build_model(source: EpisodeSource, episodes: Sequence[int], cfg: TrainConfig) -> SuccessModel:
    """A small-backbone model for the keys ``cfg.obs_set`` selects from the first training episode."""
    from evta.models.reward_model import ModelConfig, RewardModel

    torch.manual_seed(cfg.seed)
    spec, where = _spec_and_where(source, episodes[0])
    model = RewardModel(ModelConfig(obs_spec=select_spec(spec, cfg.obs_set, where), obs_set=cfg.obs_set,
                                    window=cfg.window, stride=cfg.stride, text_encoder=cfg.text_encoder,
                                    d_model=cfg.d_model, n_layers=cfg.n_layers, context=cfg.context,
                                    conv_channels=cfg.conv_channels))
    fit_normalizers(model, source, episodes)
    return model


# ---------------------------------------------------------------------------------------------- checkpoint
def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    state = optimizer.state_dict()
    tensors = {f"optim.{idx}.{name}": (v if torch.is_tensor(v) else torch.tensor(v)).detach().cpu().contiguous()
               for idx, slot in state["state"].items() for name, v in slot.items()}
    return tensors, {"param_groups": state["param_groups"]}


def data_fingerprint(source: EpisodeSource) -> str:
    """What a resumed run must train on: the stored episodes' checksums in order (a store, several stores or
    a subset), or, for in-memory episodes, each one's length, task, target, outcome and frame skip."""
    digest = hashlib.sha256()
    if source.is_store:
        for store in source.stores:
            for record in store.records:
                digest.update(record["sha256"].encode() + b"\n")
    else:
        for meta in source.meta:
            digest.update(json.dumps(list(meta)).encode() + b"\n")
    return f"{len(source)}:{digest.hexdigest()[:16]}"


def checkpoint_state(model: SuccessModel) -> dict[str, torch.Tensor]:
    """What a training checkpoint holds of a model: what the model names (the VLM: its adapters, ``[REWARD]``
    embeddings and heads; the frozen base is reloaded from its source), else its whole ``state_dict``."""
    own = getattr(model, "checkpoint_state", None)
    if own is not None:
        return own()
    return {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}


def load_checkpoint_state(model: SuccessModel, tensors: dict[str, torch.Tensor]) -> None:
    own = getattr(model, "load_checkpoint_state", None)
    if own is not None:
        own(tensors)
    else:
        model.load_state_dict(tensors)


def save_checkpoint(path: Path, model: SuccessModel, target: SuccessModel | None, optimizer, best_state,
                    progress: dict[str, Any], cfg: TrainConfig, data: str | None = None,
                    average: WeightAverage | None = None) -> None:
    from safetensors.torch import save

    tensors = {f"model.{k}": v for k, v in checkpoint_state(model).items()}
    if target is not None:
        tensors.update({f"target.{k}": v.detach().cpu().contiguous() for k, v in target.state_dict().items()})
    if best_state is not None:
        tensors.update({f"best.{k}": v.contiguous() for k, v in best_state.items()})
    if average is not None:
        tensors.update({f"avg.{k}": v for k, v in average.state().items()})
    optim_tensors, optim_meta = _optimizer_tensors(optimizer)
    tensors.update(optim_tensors)
    tensors["rng.torch"] = torch.get_rng_state()
    meta = {"evta-train": json.dumps({"version": 1, "train_config": cfg.resume_key(), "data": data,
                                      "model_config": model.config.to_dict(), "optimizer": optim_meta,
                                      "progress": progress})}
    write_atomic(path, save(tensors, metadata=meta))


def load_checkpoint(path: Path, model: SuccessModel, target: SuccessModel | None, optimizer,
                    cfg: TrainConfig, data: str | None = None, average: WeightAverage | None = None
                    ) -> tuple[dict[str, Any], dict[str, torch.Tensor] | None]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = json.loads((fh.metadata() or {})["evta-train"])
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 (safe_open is not iterable)
    except (SafetensorError, OSError, KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable training checkpoint ({exc}); delete it to start over") from exc
    diff = cfg.resume_differences(meta["train_config"])
    if diff:
        raise CheckpointError(f"{path}: checkpoint was written with a different training config {diff} "
                              "(checkpoint, now); use another out_dir or delete it")
    reached = meta["progress"].get("epoch", 0)
    if reached > cfg.epochs:
        raise CheckpointError(f"{path}: checkpoint has trained {reached} epochs, more than epochs={cfg.epochs}; "
                              f"resume with epochs >= {reached}, or use another out_dir")
    if data is not None and meta.get("data") not in (None, data):
        raise CheckpointError(f"{path}: checkpoint was written for other training data (episodes:fingerprint "
                              f"{meta['data']}, now {data}); use another out_dir or delete it")
    part = lambda prefix: {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}  # noqa: E731
    load_checkpoint_state(model, part("model."))
    if target is not None:
        target.load_state_dict(part("target."))
    optim_state = {"state": {}, "param_groups": meta["optimizer"]["param_groups"]}
    for k, v in part("optim.").items():
        idx, name = k.split(".", 1)
        optim_state["state"].setdefault(int(idx), {})[name] = v
    optimizer.load_state_dict(optim_state)
    torch.set_rng_state(tensors["rng.torch"])
    if average is not None:
        try:
            average.load(part("avg."), meta["progress"]["step"])  # updated once per optimizer step
        except ValueError as exc:
            raise CheckpointError(f"{path}: {exc}; use another out_dir or delete it") from exc
    best = part("best.") or None
    return meta["progress"], best


# ---------------------------------------------------------------------------------------------- the loop
def propagation_floor(source: EpisodeSource, ids: Sequence[int], cfg: TrainConfig) -> dict[str, int]:
    """The optimizer steps TD's targets need to carry the terminal label back to an episode's first frame.

    Each TD tuple bootstraps ``x_t`` from ``x_t⁺``, which reaches ``s`` env steps further; the target network
    moves a fraction ``α`` of the way to the online one every ``K`` steps, so one hop of ``s`` env steps takes
    about ``K / α`` optimizer steps to settle (one time constant of the EMA). The longest training episode of
    ``T`` env steps needs ``ceil(T / s)`` hops: ``floor = ceil(T / s) · K / α``. This is the tabular bound; a
    network that generalises across states may propagate faster. MC and progress regress on labels that are
    there from the first step: no floor.
    """
    if cfg.min_steps >= 0:
        return {"steps": cfg.min_steps, "hops": 0, "steps_per_hop": 0, "longest_episode": 0}
    if cfg.method != "td" or not ids:
        return {"steps": 0, "hops": 0, "steps_per_hop": 0, "longest_episode": 0}
    longest = max((source.meta[i][0] - 1) * source.meta[i][4] for i in ids)  # env steps
    hops = max(1, math.ceil(longest / cfg.stride))
    per_hop = math.ceil(cfg.ema_every / cfg.ema_alpha)
    return {"steps": hops * per_hop, "hops": hops, "steps_per_hop": per_hop, "longest_episode": int(longest)}


def config_epoch_chunks(source: EpisodeSource, ids: Sequence[int], cfg: TrainConfig, epoch: int) -> list[Chunk]:
    """:func:`epoch_chunks` with ``cfg``'s chunking, anchors and window lengths (every training loop's call)."""
    return epoch_chunks(source, ids, cfg.chunk, cfg.seed, epoch, cfg.stride, cfg.anchor_every, cfg.long_windows,
                        cfg.shift_pixels)


def prepare_training(episodes, cfg: TrainConfig, model: SuccessModel | None, who: str = "train",
                     val_fraction: float | None = None):
    """Source, train/validation split, and a model checked against the config and the data: shared by
    :func:`train` and the accelerate loop. Returns ``(source, train_ids, val_ids, model)``."""
    model_set = getattr(getattr(model, "config", None), "obs_set", None)
    if model_set is not None and model_set != cfg.obs_set:
        raise ValueError(f"{who}: the model passed in reads obs_set {model_set!r} but the config asks obs_set "
                         f"{cfg.obs_set!r}; train it with obs_set={model_set!r} (--obs-set {model_set}) or start "
                         f"a new model")
    source = EpisodeSource(episodes, cfg.cache_episodes)
    if len(source) == 0:
        raise ValueError(f"{who}: no episodes to train on")
    fraction = cfg.val_fraction if val_fraction is None else val_fraction
    train_ids, val_ids = split_validation(source, fraction, cfg.seed, cfg.val_split)
    if cfg.method == "progress" and not cfg.include_failures:
        train_ids = [i for i in train_ids if source.meta[i][3]]
        if not train_ids:
            raise ValueError(f"{who}: the progress method needs successful episodes (expert demos)")
    model = model if model is not None else build_model(source, train_ids, cfg)
    if (model.window, model.stride) != (cfg.window, cfg.stride):
        raise ValueError(f"{who}: the model's protocol is w={model.window}, s={model.stride} but the config asks "
                         f"w={cfg.window}, s={cfg.stride}")
    check_observation_specs(model, source, train_ids + val_ids)
    return source, train_ids, val_ids, model


@dataclasses.dataclass
class AccelerateConfig:
    """How :func:`train` runs: devices, processes, precision, accumulation (``accelerate launch`` sets the
    processes; a plain call is one process)."""

    mixed_precision: str = opt("auto", "no | bf16 | fp16 | auto (bf16 on GPU, none on CPU)",
                               choices=["auto", "no", "bf16", "fp16"])
    grad_accum: int = opt(1, "micro-batches per optimizer step (the global batch stays batch_size)")
    gradient_checkpointing: bool = opt(False, "recompute activations in the backward pass (VLM backbone)")
    memory_plan: bool = opt(True, "one process, Qwen3-VL: print the memory estimate and, on a GPU the batch would "
                                  "not fit in one pass, choose --grad-accum and --gradient-checkpointing from it")
    find_unused_parameters: bool | None = opt(None, "DDP: search for parameters that get no gradient (default: "
                                                "on for the small backbone, which has some, e.g. camera embeddings "
                                                "of a state-only model; off for the VLM, whose trainable LoRA "
                                                "weights and head are all used)")
    cpu: bool = opt(False, "force CPU (gloo between processes)")
    prefetch: bool = opt(True, "build and preprocess the next micro-batch in a background thread while the step "
                               "runs (backbones with their own image preprocessing: the VLM)")

    def __post_init__(self) -> None:
        if self.grad_accum < 1:
            raise ValueError(f"AccelerateConfig.grad_accum must be >= 1, got {self.grad_accum}")


class _Objective(nn.Module):
    """What DDP wraps: a forward that returns the loss, so gradient sync hooks fire as DDP expects."""

    def __init__(self, model: SuccessModel, cfg: TrainConfig):
        super().__init__()
        self.model = model
        self.__dict__["target"] = None  # not a submodule: DDP must only see the online parameters
        self.__dict__["cfg"] = cfg

    def forward(self, batch: Batch | None, scale: float) -> tuple[torch.Tensor, dict[str, float]]:
        if batch is None:  # this process got no chunk in this micro-batch: join the all-reduce with zeros
            zero = sum(p.sum() for p in self.model.parameters() if p.requires_grad) * 0.0
            return zero, {}
        loss, stats = loss_and_stats(self.model, self.target, batch, self.cfg)
        return (loss * scale if scale != 1.0 else loss), stats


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


def enable_gradient_checkpointing(model: SuccessModel) -> bool:
    enable = getattr(model, "enable_gradient_checkpointing", None)
    if enable is None:
        return False
    enable()
    return True


def _accelerator(acc: AccelerateConfig, model: SuccessModel | None):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, DistributedType

    mixed = acc.mixed_precision
    if mixed == "auto":
        mixed = "bf16" if torch.cuda.is_available() and not acc.cpu else "no"
    find_unused = acc.find_unused_parameters
    if find_unused is None:  # a backbone whose trainable weights all get gradients says so
        find_unused = not getattr(model, "all_trainable_weights_used", False)
    accelerator = Accelerator(cpu=acc.cpu, mixed_precision=mixed, kwargs_handlers=[
        DistributedDataParallelKwargs(find_unused_parameters=find_unused)])
    if accelerator.distributed_type not in (DistributedType.NO, DistributedType.MULTI_CPU, DistributedType.MULTI_GPU):
        raise ValueError(f"train: accelerate's {accelerator.distributed_type.value} mode is not supported; "
                         "launch plain data parallel (DDP: the default of `accelerate launch --multi_gpu`)")
    return accelerator, mixed


@with_oom_advice
def train(episodes: Sequence[Episode] | EpisodeStore | Sequence[EpisodeStore], cfg: TrainConfig | None = None,
          model: SuccessModel | None = None, acc: AccelerateConfig | None = None) -> SuccessModel:
    """Train (or continue training) a success-probability model on mixed-quality rollouts.

    Runs through accelerate: one process when called plainly (the CPU, or the GPU when there is one),
    data parallel when started by ``accelerate launch`` / ``torchrun``. Every optimizer step takes the same
    global batch (``batch_size // chunk`` chunks of consecutive anchors) whatever the number of processes
    and ``acc.grad_accum``: the step's chunks are split into micro-batches, each dealt round-robin over the
    processes, and each process scales its loss so that the averaged gradient is that of the mean squared
    error over the whole batch (a 2-process run follows the 1-process run; a test checks it).

    With ``cfg.val_fraction > 0`` the returned weights are those of the epoch with the best validation
    score on the held-out part of the training data (never on evaluation data). With ``cfg.out_dir`` the
    main process writes a resumable checkpoint every ``checkpoint_every`` steps and every epoch,
    TensorBoard logs, and at the end ``model/`` and ``train_log.json``. Returns the trained model
    (unwrapped) on every process.
    """
    cfg = cfg or TrainConfig()
    acc = acc or AccelerateConfig()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    accelerator, mixed = _accelerator(acc, model)
    world, rank, main = accelerator.num_processes, accelerator.process_index, accelerator.is_main_process
    source, train_ids, val_ids, model = prepare_training(episodes, cfg, model)
    acc = plan_training_memory(model, cfg, acc, world, accelerator.print, accelerator.device)
    if acc.gradient_checkpointing and not enable_gradient_checkpointing(model):
        accelerator.print("gradient checkpointing: not available for this backbone, ignored")
    keys = model.observation_keys
    shared = shares_frame_features(model)
    prepare = getattr(model, "prepare_frames", None)  # the VLM's image preprocessing, done with the batch
    prefetch = acc.prefetch and prepare is not None

    def make_batch(chunks: list[Chunk]) -> Batch | None:
        if not chunks:  # this process has no chunk in this micro-batch
            return None
        batch = build_batch(source, chunks, cfg, keys, shared=shared)
        if prepare is not None:
            batch.prepared = prepare(batch.frames)
        return batch

    model.train()
    objective = _Objective(model, cfg)
    wrapped = accelerator.prepare(objective)
    params = [p for p in wrapped.parameters() if p.requires_grad]
    optimizer = accelerator.prepare(torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay))
    model = accelerator.unwrap_model(wrapped).model
    target = model.make_target() if cfg.method == "td" else None
    objective.__dict__["target"] = target
    average = WeightAverage(model, cfg.weight_average) if cfg.weight_average else None

    out = Path(cfg.out_dir) if cfg.out_dir else None
    ckpt = out / "checkpoint.safetensors" if out else None
    fingerprint = data_fingerprint(source) if ckpt is not None else None
    progress = {"step": 0, "epoch": 0, "batch_in_epoch": 0, "best_score": None, "best_epoch": None, "history": []}
    best_state = None
    if ckpt is not None and ckpt.exists():  # every process resumes from the same file
        progress, best_state = load_checkpoint(ckpt, model, target, optimizer, cfg, data=fingerprint,
                                               average=average)
    writer = None
    if out is not None and main:
        out.mkdir(parents=True, exist_ok=True)
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tensorboard"), purge_step=progress["step"] or None)
        except ImportError:  # tensorboard is a declared dependency; tolerate its absence for library use
            writer = None

    def checkpoint() -> None:
        if ckpt is not None and main:
            save_checkpoint(ckpt, model, target, optimizer, best_state, progress, cfg, data=fingerprint,
                            average=average)
        accelerator.wait_for_everyone()

    per_step = chunks_per_step(cfg)
    epoch_sizes = [math.ceil(len(config_epoch_chunks(source, train_ids, cfg, 0)) / per_step)]
    floor = propagation_floor(source, train_ids, cfg) if cfg.early_stopping else {"steps": 0}
    epoch_cap = cfg.epochs
    if floor["steps"]:  # room for the floor, as many steps again to improve on it, and patience after that
        after = max(cfg.patience_steps, cfg.patience * epoch_sizes[0])
        epoch_cap = max(cfg.epochs, math.ceil((2 * floor["steps"] + after) / max(epoch_sizes[0], 1)))
        if main and floor.get("hops"):
            accelerator.print(f"train[{cfg.method}]: early stopping from step {floor['steps']} on (the targets' "
                              f"propagation floor: {floor['hops']} hops of s = {cfg.stride} env steps over a "
                              f"{floor['longest_episode']}-step episode, {floor['steps_per_hop']} steps a hop at "
                              f"K = {cfg.ema_every}, alpha = {cfg.ema_alpha}); up to {epoch_cap} epochs")
    total = epoch_sizes[0] * epoch_cap
    if cfg.max_steps:
        total = min(total, cfg.max_steps)
    bar = None
    if cfg.progress_bar and main:
        from evta.progress import progress_bar

        bar = progress_bar(total=total, initial=min(progress["step"], total), desc=f"train[{cfg.method}]",
                           unit="step")
    stopped = False
    for epoch in range(progress["epoch"], epoch_cap):
        if progress.get("stopped_early"):
            break
        chunks = config_epoch_chunks(source, train_ids, cfg, epoch)
        steps = [chunks[j:j + per_step] for j in range(0, len(chunks), per_step)]
        plan = [(b, split_step(steps[b], world, acc.grad_accum)) for b in range(progress["batch_in_epoch"], len(steps))]
        stream = batches_ahead([micro[rank] for _, parts in plan for micro in parts], make_batch, prefetch)
        for b, parts in plan:
            if cfg.max_steps and progress["step"] >= cfg.max_steps:
                stopped = True
                break
            n_step = sum(len(c.anchors) for c in steps[b])
            step_loss, stats = 0.0, {}
            for m, micro in enumerate(parts):
                mine = micro[rank]
                batch = next(stream)
                # DDP averages over processes: scale the local mean so the sum is the global-batch mean.
                scale = sum(len(c.anchors) for c in mine) * world / n_step
                with contextlib.nullcontext() if m == len(parts) - 1 else accelerator.no_sync(wrapped):
                    loss, stats_m = wrapped(batch, scale)
                    accelerator.backward(loss)
                step_loss += float(loss.detach()) / world
                stats = stats_m or stats
            if cfg.grad_clip:
                accelerator.clip_grad_norm_(params, cfg.grad_clip)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            progress["step"] += 1
            progress["batch_in_epoch"] = b + 1
            if world > 1:  # the step's loss over the whole global batch (each process holds its share)
                step_loss = accelerator.gather(torch.tensor([step_loss], device=accelerator.device)).sum().item()
            progress.setdefault("epoch_losses", []).append(step_loss)  # checkpointed: a resumed mean is exact
            if target is not None and progress["step"] % cfg.ema_every == 0:
                model.ema_update(target, cfg.ema_alpha)
            if average is not None:
                average.update(model)
            if writer is not None and stats:
                writer.add_scalar("losses/train", stats["loss"], progress["step"])
                writer.add_scalar("charts/target_mean", stats["target_mean"], progress["step"])
                writer.add_scalar("charts/pred_mean", stats["pred_mean"], progress["step"])
            if bar is not None:
                bar.update(1)
                if stats:
                    set_postfix(bar, loss=f"{stats['loss']:.4f}", y=f"{stats['target_mean']:.3f}", ep=epoch)
            if progress["step"] % cfg.checkpoint_every == 0:
                checkpoint()
        stream.close()  # a batch built ahead of a pause is dropped
        if stopped:  # a pause: resumable from here; model/ is written when the run finishes
            checkpoint()
            break
        record: dict[str, Any] = {"epoch": epoch, "step": progress["step"]}
        losses = progress.pop("epoch_losses", [])
        if losses:
            record["train_loss"] = math.fsum(losses) / len(losses)  # the epoch's mean step loss
        if val_ids:  # every process scores the same held-out episodes with the same weights: no sync needed
            online = {}  # with an average, the online weights' scores are kept beside, for reading the curves
            if average is not None:
                online = {f"online_{k}": v for k, v in validation_metrics(model, source, val_ids, cfg).items()}
            with average.swapped(model) if average is not None else contextlib.nullcontext():
                scores = {**validation_metrics(model, source, val_ids, cfg), **online}
                score = scores["val_score"]
                if progress["step"] < floor["steps"]:
                    pass  # before the floor no epoch is a candidate: the targets have not propagated yet
                elif progress["best_score"] is None or score < progress["best_score"]:
                    progress["best_score"], progress["best_epoch"] = score, epoch
                    progress["best_step"] = progress["step"]
                    best_state = {k: v.clone() for k, v in checkpoint_state(model).items()}
                elif (cfg.patience and epoch - progress["best_epoch"] >= cfg.patience) or (
                        cfg.patience_steps and progress["step"] - progress["best_step"] >= cfg.patience_steps):
                    progress["stopped_early"] = True
            model.train()
            record.update(scores)
            if writer is not None:
                for name, value in scores.items():
                    writer.add_scalar(f"eval/{name}", value, progress["step"])
        progress["history"].append(record)
        progress["epoch"], progress["batch_in_epoch"] = epoch + 1, 0
        checkpoint()
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    if best_state is not None and not stopped:
        load_checkpoint_state(model, best_state)
    elif average is not None and not stopped:  # no validation: the average at the end
        average.copy_to(model)
    model.eval()
    model.training_log = {"config": dataclasses.asdict(cfg), "accelerate": dataclasses.asdict(acc),
                          "processes": world, "mixed_precision": mixed, "train_episodes": len(train_ids),
                          "val_episodes": len(val_ids), **progress, "paused": stopped,
                          "min_steps": floor["steps"], "epoch_cap": epoch_cap}
    if out is not None and not stopped and main:
        model.save_pretrained(out / "model")
        write_atomic(out / "train_log.json", (json.dumps(model.training_log, indent=2) + "\n").encode())
    accelerator.wait_for_everyone()
    return model
