"""Write evta episodes as a LeRobot v3.0 dataset, with pyarrow and PyAV only (lerobot is never imported).

The layout (``evta export --format lerobot``)::

    meta/info.json        codebase_version "v3.0", fps, features, chunks_size, data_files_size_in_mb,
                          video_files_size_in_mb, data_path, video_path, totals, splits
    meta/stats.json       per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet    task_index and the task string (the pandas index, as LeRobot writes it)
    meta/episodes/chunk-000/file-000.parquet
                          one row per episode: episode_index, tasks, length, data/chunk_index,
                          data/file_index, dataset_from_index, dataset_to_index,
                          videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp},
                          stats/<feature>/<stat>, meta/episodes/{chunk_index,file_index},
                          evta/success, evta/target, evta/frame_skip, evta/name, evta/meta, evta/action_steps
    data/chunk-000/file-000.parquet
                          one row per frame: observation.<vector key>, action, next.reward, next.success, next.done,
                          timestamp, frame_index, episode_index, index, task_index
    videos/observation.images.<camera>/chunk-000/file-000.mp4
                          every camera as a video feature; several episodes per file, episode e at
                          ``videos/<key>/from_timestamp`` + the frame's ``timestamp``

Keys: an image observation ``<cam>`` becomes ``observation.images.<cam>``, the vector ``state`` becomes
``observation.state`` and any other vector ``<name>`` becomes ``observation.<name>`` (``key_map`` renames
first), which is exactly what :mod:`evta.data.io.lerobot` strips again on import.

The outcome lives in two places. ``evta/success``, ``evta/target`` (the terminal target z: 1.0, 0.0 or a
soft value after augmentation) and ``evta/frame_skip`` are columns of ``meta/episodes``: evta's import
reads them first. For other LeRobot tools the data files carry the usual per-frame ``next.done`` (true on
each episode's last frame) and ``next.success`` (true on the last frame of a successful episode).
``evta/meta`` holds the episode's evta metadata as JSON and ``evta/name`` its name.

An evta episode has ``T+1`` observations and the actions between them; LeRobot stores one action row per
frame, so the last frame's row is zeros (the import drops it again). Episodes stored every ``frame_skip > 1``
env steps keep an action per env step: a frame's row then holds the ``frame_skip`` env steps' actions to
the next frame, flattened (``action`` of shape ``[frame_skip * A]``; :mod:`evta.data.io.actions`), the
feature's ``evta`` entry says so and ``evta/action_steps`` counts each episode's actions.

evta's per-dataset settings also sit inside the ``next.success`` / ``next.done`` feature entries of
``info.json`` (key ``evta``: the frame skip when every episode shares one, where the target lives), and the
terminal target is the per-frame ``next.reward`` (z on the last frame, 0 before it): lerobot's dataset tools
(``lerobot-edit-dataset``) keep the features dict and the data columns but drop the ``evta/*`` episode
columns, and the import restores the frame skip and targets from these, or refuses when it cannot.

Frames are encoded once (H.264 through libx264, full chroma ``yuv444p``, where this PyAV build has it, else
AV1 ``yuv420p``) with a keyframe every ``gop`` frames and no B-frames, so each frame's presentation time is
exactly ``index / fps``; the codec is lossy, everything else is written exactly. The dataset is built in a
temporary directory beside ``root`` and renamed into place at the end, so a failed export leaves nothing
behind.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from collections.abc import Iterable, Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from evta.data.episode import Episode
from evta.data.io import require
from evta.data.io.actions import action_rows, fits, steps_per_row
from evta.data.io.lerobot import (  # read back there
    EVTA_ACTION_STEPS,
    EVTA_FEATURE_KEY,
    EVTA_FRAME_SKIP,
    EVTA_META,
    EVTA_NAME,
    EVTA_SUCCESS,
    EVTA_TARGET,
    MARKED_FEATURES,
)

CODEBASE_VERSION = "v3.0"
VERSIONS = ("3.0", "2.1")
CHUNKS_SIZE = 1000                     # files per chunk directory (LeRobot's default)
DATA_FILES_SIZE_IN_MB = 100            # a data parquet file is closed once it holds this much
VIDEO_FILES_SIZE_IN_MB = 200           # an mp4 file is closed once it holds this much
DEFAULT_FPS = 10
DEFAULT_CRF = 18
DEFAULT_GOP = 2
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
# v2.1: one data file and one video per episode (file f of chunk c holds episode c * chunks_size + f).
DATA_PATH_V21 = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH_V21 = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
V21_STAT_KEYS = ("min", "max", "mean", "std", "count")   # what lerobot 2.x's episodes_stats.jsonl holds
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# Encoders in order of preference, per codec family (names as av.codecs_available lists them).
ENCODERS = {"h264": ("libx264",), "av1": ("libsvtav1", "libaom-av1")}


class ExportError(ValueError):
    """Episodes that cannot be written as one LeRobot dataset. The message names the episode and field."""


# ---------------------------------------------------------------------------------------------- helpers
def video_encoder(vcodec: str = "auto") -> str:
    """The PyAV encoder for ``vcodec`` (``auto``: H.264 if this build can encode it, else AV1)."""
    av = require("av")
    families = {"auto": ("h264", "av1"), "h264": ("h264",), "av1": ("av1",)}
    if vcodec not in families:
        raise ValueError(f"vcodec {vcodec!r}: expected one of {sorted(families)}")
    available = set(av.codecs_available)
    for family in families[vcodec]:
        for name in ENCODERS[family]:
            if name not in available:
                continue
            try:
                av.Codec(name, "w")
            except Exception:  # noqa: BLE001 - listed, but only as a decoder in this build
                continue
            return name
    wanted = [n for f in families[vcodec] for n in ENCODERS[f]]
    raise RuntimeError(f"this PyAV build has none of the video encoders {wanted}; install a PyAV wheel that "
                       "bundles libx264 or SVT-AV1")


def feature_names(episode: Episode, key_map: dict[str, str] | None) -> dict[str, str]:
    """evta key -> LeRobot feature name for one episode's observations."""
    key_map = key_map or {}
    out: dict[str, str] = {}
    for key in sorted(episode.observations):
        name = key_map.get(key, key)
        if "/" in name or not name:
            raise ExportError(f"observation {key!r}: LeRobot feature names cannot contain '/' or be empty "
                              f"(got {name!r}); rename it with key_map / --camera-map {key}=NAME")
        out[key] = f"observation.images.{name}" if episode.schema[key].is_pixels else f"observation.{name}"
    taken: dict[str, str] = {}
    for key, name in out.items():
        if name in taken:
            raise ExportError(f"observations {taken[name]!r} and {key!r} both become LeRobot feature {name!r}")
        taken[name] = key
    return out


def _file_path(root: Path, template: str, chunk: int, file: int, chunks_size: int, **fields: Any) -> Path:
    """``template`` (v3.0 chunk/file or v2.1 episode numbering) for file ``file`` of chunk ``chunk``."""
    return root / template.format(chunk_index=chunk, file_index=file, episode_chunk=chunk,
                                  episode_index=chunk * chunks_size + file, **fields)


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    """The file after (chunk, file): ``chunks_size`` files per chunk directory."""
    return (chunk + 1, 0) if file + 1 >= chunks_size else (chunk, file + 1)


def _sample_indices(n: int) -> np.ndarray:
    """Frames an image feature's statistics are computed on: all of a short episode, evenly spaced otherwise."""
    if n <= 100:
        return np.arange(n)
    k = min(max(100, int(n ** 0.75)), 10_000)
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(np.int64))


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot per-feature statistics of ``[N, D]`` values (one row per frame): min, max, mean, std, count
    (N) and the quantiles q01 … q99, each of shape ``(D,)``."""
    flat = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    stats = {"min": flat.min(axis=0), "max": flat.max(axis=0), "mean": flat.mean(axis=0),
             "std": flat.std(axis=0)}
    for q, value in zip(QUANTILES, np.quantile(flat, QUANTILES, axis=0)):
        stats[f"q{round(q * 100):02d}"] = value
    stats["count"] = np.array([len(values)], dtype=np.int64)
    return stats


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot statistics of camera frames ``uint8 [N, H, W, C]``: per channel over all pixels, scaled to
    [0, 1] and shaped ``(C, 1, 1)``; count is N. Computed from each channel's 256-bin histogram, which gives
    the same values as sorting every pixel (quantiles interpolated linearly between order statistics)."""
    channels = frames.shape[-1]
    levels = np.arange(256, dtype=np.float64)
    out: dict[str, list[float]] = {k: [] for k in ("min", "max", "mean", "std")}
    out.update({f"q{round(q * 100):02d}": [] for q in QUANTILES})
    for c in range(channels):
        counts = np.bincount(np.ascontiguousarray(frames[..., c]).reshape(-1), minlength=256).astype(np.float64)
        total = counts.sum()
        nonzero = np.flatnonzero(counts)
        mean = float((levels * counts).sum() / total)
        out["min"].append(float(nonzero[0]))
        out["max"].append(float(nonzero[-1]))
        out["mean"].append(mean)
        out["std"].append(float(np.sqrt((counts * (levels - mean) ** 2).sum() / total)))
        cumulative = np.cumsum(counts)
        for q in QUANTILES:
            position = q * (total - 1)
            below = np.floor(position)
            low = float(np.searchsorted(cumulative, below, side="right"))
            high = float(np.searchsorted(cumulative, min(below + 1, total - 1), side="right"))
            out[f"q{round(q * 100):02d}"].append(low + (position - below) * (high - low))
    stats = {k: (np.asarray(v) / 255.0).reshape(channels, 1, 1) for k, v in out.items()}
    stats["count"] = np.array([len(frames)], dtype=np.int64)
    return stats


def aggregate_stats(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset statistics of one feature from its episodes', by lerobot 0.6.1's rule
    (``lerobot/datasets/compute_stats.py::aggregate_feature_stats``): exact min, max, mean and std
    (count-weighted, parallel variance) and each quantile the count-weighted mean of the episodes' quantiles.
    That mean is not the quantile of all frames (the median of two episodes is not the mean of their
    medians); it is what a dataset lerobot writes or edits carries, so quantile normalisation gets the
    same bounds from an evta export as from lerobot's own."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    total = counts.sum()
    means = np.stack([s["mean"] for s in per_episode])
    weights = counts.reshape(-1, *([1] * (means.ndim - 1)))
    mean = (means * weights).sum(axis=0) / total
    variances = np.stack([s["std"] ** 2 for s in per_episode])
    variance = ((variances + (means - mean) ** 2) * weights).sum(axis=0) / total
    out = {"min": np.min(np.stack([s["min"] for s in per_episode]), axis=0),
           "max": np.max(np.stack([s["max"] for s in per_episode]), axis=0),
           "mean": mean, "std": np.sqrt(variance), "count": np.array([int(total)], dtype=np.int64)}
    for q in QUANTILES:
        key = f"q{round(q * 100):02d}"
        out[key] = (np.stack([s[key] for s in per_episode]) * weights).sum(axis=0) / total
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {f: {k: v.tolist() for k, v in s.items()} for f, s in stats.items()}


def tasks_table(tasks: list[str]) -> Any:
    """``meta/tasks.parquet`` as pandas writes LeRobot's task frame: a ``task_index`` column and the task
    strings as the index (a ``task`` column named in the schema's pandas metadata)."""
    pa = require("pyarrow")
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


# ---------------------------------------------------------------------------------------------- writers
class _ParquetFiles:
    """Parquet files ``template`` (chunk/file numbered): tables go to the current file until it holds
    ``limit_mb`` (in memory), then to the next. ``batch`` tables are written as one row group."""

    def __init__(self, root: Path, template: str, limit_mb: float, chunks_size: int, batch: int = 1):
        self.root, self.template = root, template
        self.limit = limit_mb * 1024 * 1024
        self.chunks_size, self.batch = chunks_size, batch
        self.chunk = self.file = 0
        self.bytes = 0
        self.pending: list[Any] = []
        self.writer: Any = None

    def place(self, nbytes: int) -> tuple[int, int]:
        """(chunk, file) the next table of ``nbytes`` goes to; closes the current file first when it is full."""
        if (self.writer is not None or self.pending) and self.bytes + nbytes > self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        return self.chunk, self.file

    def append(self, table: Any) -> None:
        """Add ``table`` to the current file (call :meth:`place` first)."""
        self.pending.append(table)
        self.bytes += table.nbytes
        if len(self.pending) >= self.batch:
            self._flush()

    def _flush(self) -> None:
        if not self.pending:
            return
        pa = require("pyarrow")
        pq = require("pyarrow.parquet")
        if self.writer is None:
            path = _file_path(self.root, self.template, self.chunk, self.file, self.chunks_size)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(path, self.pending[0].schema, compression="snappy")
        schema = self.writer.schema
        self.writer.write_table(pa.concat_tables([t.cast(schema) for t in self.pending]))
        self.pending = []

    def close(self) -> None:
        self._flush()
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        self.bytes = 0

    def abandon(self) -> None:
        self.pending = []
        if self.writer is not None:
            try:
                self.writer.close()
            finally:
                self.writer = None


class _VideoFiles:
    """The mp4 files of one camera: episodes appended frame after frame, a new file once one holds
    ``limit_mb``. Frame ``i`` of a file has presentation time exactly ``i / fps``."""

    def __init__(self, root: Path, video_key: str, shape: tuple[int, int], fps: int, encoder: str,
                 pix_fmt: str, crf: int, gop: int, limit_mb: float, chunks_size: int, template: str = VIDEO_PATH):
        self.root, self.key, self.fps, self.template = root, video_key, fps, template
        self.height, self.width = shape
        self.encoder, self.pix_fmt, self.crf, self.gop = encoder, pix_fmt, crf, gop
        self.limit = limit_mb * 1024 * 1024
        self.chunks_size = chunks_size
        self.chunk = self.file = 0
        self.container: Any = None
        self.stream: Any = None
        self.frames = self.packets = 0
        self.bytes = 0

    def _options(self) -> dict[str, str]:
        options = {"g": str(self.gop), "crf": str(self.crf)}
        if self.encoder == "libx264":
            options["bf"] = "0"  # no B-frames: decode order is presentation order, every pts exact
        elif self.encoder == "libsvtav1":
            options["preset"] = "12"
        elif self.encoder == "libaom-av1":
            options["cpu-used"] = "8"
        return options

    def _open(self) -> None:
        av = require("av")
        path = _file_path(self.root, self.template, self.chunk, self.file, self.chunks_size, video_key=self.key)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(self.encoder, rate=self.fps, options=self._options())
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.width, self.height, self.pix_fmt
        self.frames = self.bytes = self.packets = 0

    def _mux(self, packets: Any) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.packets += 1
            self.container.mux(packet)

    def size_estimate(self) -> float:
        """Bytes of the current file: what was muxed, plus the frames the encoder still holds (its lookahead)
        at the average size so far (or a 20:1 compression guess before the first packet)."""
        held = self.frames - self.packets
        per_frame = self.bytes / self.packets if self.packets else self.width * self.height * 3 / 20
        return self.bytes + held * per_frame

    def append(self, frames: np.ndarray) -> tuple[int, int, float, float]:
        """Encode one episode's frames; returns (chunk, file, from_timestamp, to_timestamp)."""
        av = require("av")
        if self.container is not None and self.size_estimate() >= self.limit:
            self.close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
        if self.container is None:
            self._open()
        start = self.frames
        time_base = Fraction(1, self.fps)
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts, frame.time_base = self.frames, time_base
            self._mux(self.stream.encode(frame))
            self.frames += 1
        return self.chunk, self.file, start / self.fps, self.frames / self.fps

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode())
            self.container.close()
            self.container = None

    def abandon(self) -> None:
        """Close without flushing (the export failed; its temporary directory is removed)."""
        if self.container is not None:
            try:
                self.container.close()
            except Exception:  # noqa: BLE001 - the export is failing already; the file is discarded
                pass
            finally:
                self.container = None


@dataclasses.dataclass
class ExportSummary:
    """What :func:`write_lerobot` wrote."""

    root: Path
    episodes: int
    frames: int
    tasks: int
    video_keys: list[str]
    vector_keys: list[str]
    actions: bool
    actions_left_out: int    # episodes that had actions the layout could not hold (see write_lerobot)
    encoder: str | None


class _Schema:
    """The features every episode of the dataset must have, fixed by the first episode."""

    def __init__(self, first: Episode, key_map: dict[str, str] | None, actions: bool | None, fps: int,
                 encoder: str, pix_fmt: str | None, images: str = "video"):
        self.key_map = key_map
        self.image_storage = images
        self.names = feature_names(first, key_map)
        depth = first.schema.keys_of("depth")
        if depth:
            raise ExportError(f"{label(0, first)}: field 'observations[{depth[0]!r}]': a depth image; this exporter "
                              "writes LeRobot's RGB image/video features and state vectors only (export the episodes "
                              "without their depth keys)")
        self.images = {k: tuple(first.observations[k].shape[1:]) for k in first.schema.keys_of("image")}
        self.vectors = {k: int(first.observations[k].shape[1]) for k in first.schema.keys_of("vector")}
        per_row = steps_per_row(first)
        if actions is None:
            actions = per_row is not None
        if actions and per_row is None:
            got = "none stored" if first.actions is None else f"{len(first.actions)} stored"
            raise ExportError(f"{label(0, first)}: field 'actions': {got}, but actions were asked for and the "
                              f"episode's {first.num_frames} frames need one action between consecutive frames or "
                              f"one per env step (frame_skip {first.frame_skip}); export without actions "
                              "(--no-actions)")
        self.actions = bool(actions)
        self.action_dim = int(first.actions.shape[1]) if self.actions else 0
        self.steps_per_row = per_row if self.actions else 0
        self.pix_fmt: dict[str, str] = {}
        for key, (h, w, _) in (self.images.items() if images == "video" else ()):
            # H.264 keeps full chroma (yuv444p): 4:2:0 halves colour resolution, which costs small frames
            # their colour edges (see docs/INTEROP.md); AV1 encoders here write 4:2:0 only.
            fmt = pix_fmt or ("yuv444p" if encoder == "libx264" else "yuv420p")
            if fmt != "yuv444p" and (h % 2 or w % 2):
                raise ExportError(f"{label(0, first)}: field 'observations[{key!r}]': {h}x{w} images cannot be "
                                  f"encoded as {fmt} (it needs even sizes); use H.264 with yuv444p")
            if encoder != "libx264" and fmt != "yuv420p":
                raise ExportError(f"{label(0, first)}: field 'observations[{key!r}]': the AV1 encoder {encoder} "
                                  f"writes yuv420p only (got pix_fmt {fmt!r}, images {h}x{w}); use H.264 for "
                                  "yuv444p")
            self.pix_fmt[key] = fmt
        self.features = self._features(fps, encoder)

    def _features(self, fps: int, encoder: str) -> dict[str, dict[str, Any]]:
        features: dict[str, dict[str, Any]] = {}
        if self.image_storage == "parquet":  # PNG cells in the data files, LeRobot's "image" dtype: lossless
            for key, (h, w, c) in self.images.items():
                features[self.names[key]] = {"dtype": "image", "shape": [h, w, c],
                                             "names": ["height", "width", "channels"]}
        av = require("av") if self.images and self.image_storage == "video" else None
        codec = av.Codec(encoder, "w").canonical_name if av is not None else None
        for key, (h, w, c) in (self.images.items() if av is not None else ()):
            features[self.names[key]] = {
                "dtype": "video", "shape": [h, w, c], "names": ["height", "width", "channels"],
                "info": {"video.height": h, "video.width": w, "video.codec": codec,
                         "video.pix_fmt": self.pix_fmt[key], "video.is_depth_map": False, "video.fps": fps,
                         "video.channels": c, "has_audio": False}}
        for key, dim in self.vectors.items():
            short = self.names[key].removeprefix("observation.")
            features[self.names[key]] = {"dtype": "float32", "shape": [dim],
                                         "names": [f"{short}_{i}" for i in range(dim)]}
        if self.actions:
            c, dim = self.steps_per_row, self.action_dim
            names = [f"action_{i}" for i in range(dim)] if c == 1 else \
                [f"step{s}.action_{i}" for s in range(c) for i in range(dim)]
            # An action chunk: the c env steps' actions from this frame to the next (evta.data.io.actions).
            features["action"] = {"dtype": "float32", "shape": [c * dim], "names": names,
                                  EVTA_FEATURE_KEY: {"env_steps_per_frame": c, "env_action_dim": dim}}
        features["next.reward"] = {"dtype": "float64", "shape": [1], "names": None}
        features["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
        features["next.done"] = {"dtype": "bool", "shape": [1], "names": None}
        features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for name in ("frame_index", "episode_index", "index", "task_index"):
            features[name] = {"dtype": "int64", "shape": [1], "names": None}
        return features

    def check(self, index: int, episode: Episode) -> None:
        where = label(index, episode)
        keys = set(episode.observations)
        expected = set(self.images) | set(self.vectors)
        if keys != expected:
            missing, extra = sorted(expected - keys), sorted(keys - expected)
            field = f"observations[{(missing or extra)[0]!r}]"
            raise ExportError(f"{where}: field {field!r}: one LeRobot dataset has one set of features, fixed by "
                              f"the first episode ({sorted(expected)}); this episode "
                              + (f"lacks {missing}" if missing else "") + (" and " if missing and extra else "")
                              + (f"adds {extra}" if extra else "") + ". Export such episodes separately "
                              "(--task / --round select them)")
        for key, shape in self.images.items():
            value = episode.observations[key]
            if episode.schema[key].kind != "image" or tuple(value.shape[1:]) != shape:
                raise ExportError(f"{where}: field 'observations[{key!r}]': shape {list(value.shape[1:])}, but the "
                                  f"dataset's video feature {self.names[key]!r} is {list(shape)}")
        for key, dim in self.vectors.items():
            value = episode.observations[key]
            if episode.schema[key].kind != "vector" or value.shape[1] != dim:
                raise ExportError(f"{where}: field 'observations[{key!r}]': shape {list(value.shape[1:])}, but the "
                                  f"dataset's feature {self.names[key]!r} is [{dim}]")
        if self.actions:
            acts = episode.actions
            c, gaps = self.steps_per_row, episode.num_frames - 1
            if acts is None or acts.shape[1] != self.action_dim or not fits(episode, c):
                got = "none" if acts is None else f"{list(acts.shape)}"
                expected = f"[{gaps}, {self.action_dim}]" if c == 1 else \
                    f"[{max(gaps - 1, 0) * c + 1} to {gaps * c}, {self.action_dim}]"
                raise ExportError(f"{where}: field 'actions': {got}, but the dataset's 'action' feature holds "
                                  f"{c} env step(s) of {self.action_dim} numbers per frame, fixed by the first "
                                  f"episode (expected {expected} for {episode.num_frames} frames); export such "
                                  "episodes separately (--task / --round) or without actions (--no-actions)")


def mark_features(features: dict[str, dict[str, Any]], frame_skips: set[int]) -> None:
    """Record evta's per-dataset settings inside feature entries of ``info.json``: lerobot's dataset tools
    copy the features dict as it is but rebuild every other part of ``info.json`` and drop the ``evta/*``
    episode columns, so the import can restore the frame skip, or say what was lost."""
    marker = {"frame_skip": next(iter(frame_skips)) if len(frame_skips) == 1 else None,
              "target": "next.reward", "episode_fields": [EVTA_SUCCESS, EVTA_TARGET, EVTA_FRAME_SKIP, EVTA_NAME,
                                                          EVTA_META, EVTA_ACTION_STEPS]}
    for name in MARKED_FEATURES:
        features[name][EVTA_FEATURE_KEY] = dict(marker)


def label(index: int, episode: Episode) -> str:
    return f"episode {index} ({episode.name or episode.task!r})"


def _frames_table(schema: _Schema, episode: Episode, episode_index: int, start: int, task_index: int,
                  fps: int) -> tuple[Any, dict[str, np.ndarray]]:
    """One episode's rows of the data file, and the per-frame values its statistics are computed on."""
    pa = require("pyarrow")
    n = episode.num_frames
    columns: dict[str, Any] = {}
    values: dict[str, np.ndarray] = {}

    def vector(name: str, array: np.ndarray) -> None:
        array = np.ascontiguousarray(array, dtype=np.float32)
        columns[name] = pa.FixedSizeListArray.from_arrays(pa.array(array.reshape(-1), pa.float32()),
                                                          array.shape[1])
        values[name] = array

    if schema.image_storage == "parquet":
        import io

        from PIL import Image

        image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        for key in schema.images:
            cells = []
            for frame in episode.observations[key]:
                buffer = io.BytesIO()
                Image.fromarray(np.ascontiguousarray(frame)).save(buffer, format="PNG")
                cells.append({"bytes": buffer.getvalue(), "path": None})
            columns[schema.names[key]] = pa.array(cells, type=image_type)
    for key in schema.vectors:
        vector(schema.names[key], episode.observations[key])
    if schema.actions:
        vector("action", action_rows(episode, schema.steps_per_row))
    last = np.arange(n) == n - 1
    scalars = {
        # The terminal target z as a sparse reward on the last frame: a per-frame column, which lerobot's
        # dataset tools keep when they drop evta's episode columns.
        # float64, so a soft target comes back exactly.
        "next.reward": np.where(last, float(episode.target), 0.0),
        "next.success": last & bool(episode.success),
        "next.done": last,
        "timestamp": (np.arange(n, dtype=np.float64) / fps).astype(np.float32),
        "frame_index": np.arange(n, dtype=np.int64),
        "episode_index": np.full(n, episode_index, np.int64),
        "index": np.arange(start, start + n, dtype=np.int64),
        "task_index": np.full(n, task_index, np.int64),
    }
    for name, array in scalars.items():
        columns[name] = pa.array(array)
        values[name] = array.reshape(n, 1)
    fields = [pa.field(name, columns[name].type) for name in schema.features if name in columns]
    return pa.Table.from_arrays([columns[f.name] for f in fields], schema=pa.schema(fields)), values


# ---------------------------------------------------------------------------------------------- writer
def write_lerobot(episodes: Iterable[Episode], root: str | os.PathLike, fps: int | None = None,
                  key_map: dict[str, str] | None = None, vcodec: str = "auto", crf: int = DEFAULT_CRF,
                  pix_fmt: str | None = None, gop: int = DEFAULT_GOP, actions: bool | None = None,
                  robot_type: str | None = None, overwrite: bool = False, chunks_size: int = CHUNKS_SIZE,
                  data_files_size_in_mb: float = DATA_FILES_SIZE_IN_MB,
                  video_files_size_in_mb: float = VIDEO_FILES_SIZE_IN_MB, version: str = "3.0",
                  images: str = "video") -> ExportSummary:
    """Write ``episodes`` as the LeRobot v3.0 dataset ``root`` (see the module docstring for the layout), or
    with ``version="2.1"`` as a v2.1 one for readers of the 2.x layout: one data file and one video per
    episode (``data/chunk-000/episode_000000.parquet``, ``videos/chunk-000/<key>/episode_000000.mp4``, each
    video starting at 0 s), ``meta/episodes.jsonl`` (the episode rows, evta's fields included),
    ``meta/episodes_stats.jsonl``, ``meta/tasks.jsonl``; the data columns and ``info.json`` features are
    the same as v3.0's.

    ``fps``: the dataset's frame rate (timestamps are ``frame_index / fps``); by default the first episode's
    ``meta["fps"]`` when it is a whole number, else 10. ``key_map``: evta key -> LeRobot name (``corner ->
    top`` writes ``observation.images.top``). ``vcodec``: ``auto`` / ``h264`` / ``av1``; ``crf`` its quality
    (lower is better), ``pix_fmt`` (default ``yuv444p`` for H.264, ``yuv420p`` for AV1), ``gop`` the
    keyframe interval. ``actions``: write the ``action`` feature (True: every episode must have one action
    between consecutive frames; False: never; None: when the first episode has such actions, and later
    episodes without them are refused). ``overwrite``: replace an existing dataset at ``root``. ``images``:
    ``video`` (an mp4 per camera) or ``parquet`` (lossless PNG cells in the data files, LeRobot's ``image``
    dtype, for readers that decode images from parquet, e.g. the paper authors' VOC / VROC evaluation).

    Every episode must have the first episode's observation keys and shapes. The dataset is assembled in a
    temporary directory beside ``root`` and renamed into place once complete: on any error nothing is left.
    """
    root = Path(root).resolve()
    _check_write_options(root, overwrite, version, images, chunks_size, data_files_size_in_mb,
                         video_files_size_in_mb, fps)
    v21 = version == "2.1"
    first, iterator = _first_episode(episodes)
    fps = _dataset_fps(first, fps)
    encoder = video_encoder(vcodec) if first.image_keys and images == "video" else None
    schema = _Schema(first, key_map, actions, fps, encoder or "libx264", pix_fmt, images)

    tmp = _fresh_tmp(root)
    # v2.1 files hold one episode each: a size limit of 0 starts a new file for every episode.
    data = _ParquetFiles(tmp, DATA_PATH_V21 if v21 else DATA_PATH, 0 if v21 else data_files_size_in_mb, chunks_size)
    meta_files = _ParquetFiles(tmp, EPISODES_PATH, data_files_size_in_mb, chunks_size, batch=256)
    videos = {key: _VideoFiles(tmp, schema.names[key], shape[:2], fps, encoder or "", schema.pix_fmt[key], crf, gop,
                               0 if v21 else video_files_size_in_mb, chunks_size,
                               VIDEO_PATH_V21 if v21 else VIDEO_PATH)
              for key, shape in schema.images.items() if images == "video"}
    written = _Written({name: [] for name in schema.features})
    try:
        pa = require("pyarrow")
        av = require("av") if videos else None
        for index, episode in enumerate(_chain(first, iterator)):
            schema.check(index, episode)
            _write_episode(written, schema, index, episode, data, meta_files, videos, v21, fps, pa, av)
        for files in (data, meta_files, *videos.values()):
            files.close()
        mark_features(schema.features, written.frame_skips)
        info = _dataset_info(v21, schema, written.count, written.frames, len(written.tasks), len(videos), fps,
                             robot_type, chunks_size, data_files_size_in_mb, video_files_size_in_mb)
        _write_meta(tmp, v21, info, written.tasks, written.jsonl, written.stats)
        _replace_dir(tmp, root)
    finally:
        for files in (*videos.values(), data, meta_files):
            files.abandon()
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    count, frames, tasks, left_out = written.count, written.frames, written.tasks, written.left_out
    return ExportSummary(root=root, episodes=count, frames=frames, tasks=len(tasks),
                         video_keys=[schema.names[k] for k in videos],
                         vector_keys=[schema.names[k] for k in schema.vectors], actions=schema.actions,
                         actions_left_out=left_out, encoder=encoder)


@dataclasses.dataclass
class _Written:
    """What :func:`write_lerobot` has written so far."""

    stats: dict[str, list[dict[str, np.ndarray]]]
    """Per feature, each episode's stats (aggregated into meta/stats.json at the end)."""
    jsonl: dict[str, list[str]] = dataclasses.field(
        default_factory=lambda: {"episodes.jsonl": [], "episodes_stats.jsonl": []})
    tasks: dict[str, int] = dataclasses.field(default_factory=dict)
    frames: int = 0
    count: int = 0
    left_out: int = 0
    """Episodes whose actions were not written."""
    frame_skips: set[int] = dataclasses.field(default_factory=set)
    """Every frame_skip written, for the features' evta marker."""


def _write_episode(written: _Written, schema: _Schema, index: int, episode: Episode, data: _ParquetFiles,
                   meta_files: _ParquetFiles, videos: dict[str, _VideoFiles], v21: bool, fps: int, pa: Any,
                   av: Any) -> None:
    """One episode's frames (data file, videos) and its row of the episodes table."""
    written.left_out += int(not schema.actions and episode.actions is not None)
    task_index = written.tasks.setdefault(episode.task, len(written.tasks))
    table, values = _frames_table(schema, episode, index, written.frames, task_index, fps)
    chunk, file = data.place(table.nbytes)
    data.append(table)
    row, ep_stats = _episode_row(schema, episode, index, written.frames, (chunk, file), videos, values, av)
    for name in schema.features:
        written.stats[name].append(ep_stats[name])
    written.frame_skips.add(int(episode.frame_skip))
    if v21:
        _add_v21_rows(written.jsonl, row, ep_stats, index, schema)
    else:
        # meta/episodes/{chunk,file}_index: the file this row lands in (placed before it is written).
        m_chunk, m_file = meta_files.place(pa.Table.from_pylist([row]).nbytes)
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = m_chunk, m_file
        meta_files.append(pa.Table.from_pylist([_reorder(row)]))
    written.frames += episode.num_frames
    written.count += 1


def _check_write_options(root: Path, overwrite: bool, version: str, images: str, chunks_size: int,
                         data_files_size_in_mb: float, video_files_size_in_mb: float, fps: int | None) -> None:
    if root.exists() and not (root.is_dir() and not any(root.iterdir())) and not overwrite:
        raise ExportError(f"{root}: already exists; choose a new directory or pass overwrite=True (--overwrite)")
    if version not in VERSIONS:
        raise ValueError(f"version {version!r}: expected one of {VERSIONS}")
    if images not in ("video", "parquet"):
        raise ValueError(f"images {images!r}: expected 'video' or 'parquet'")
    if int(chunks_size) < 1 or data_files_size_in_mb <= 0 or video_files_size_in_mb <= 0:
        raise ValueError("chunks_size, data_files_size_in_mb and video_files_size_in_mb must be positive")
    if fps is not None and (int(fps) != fps or fps <= 0):
        raise ValueError(f"fps must be a positive whole number (LeRobot stores an integer), got {fps!r}")


def _first_episode(episodes: Iterable[Episode]) -> tuple[Episode, Iterator[Episode]]:
    iterator = iter(episodes)
    first = next(iterator, None)
    if first is None:
        raise ExportError("no episodes to export; nothing was written")
    return first, iterator


def _fresh_tmp(root: Path) -> Path:
    """An empty temporary directory beside ``root``, where the dataset is assembled."""
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.with_name(f".{root.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    return tmp


def _dataset_fps(first: Episode, fps: int | None) -> int:
    """``fps`` as given, else the first episode's ``meta["fps"]`` when it is a whole number, else the default."""
    if fps is None:
        meta_fps = first.meta.get("fps")
        fps = int(meta_fps) if isinstance(meta_fps, (int, float)) and not isinstance(meta_fps, bool) and \
            meta_fps > 0 and float(meta_fps).is_integer() else DEFAULT_FPS
    return int(fps)


def _episode_row(schema: _Schema, episode: Episode, index: int, frames: int, data_file: tuple[int, int],
                 videos: dict[str, _VideoFiles], values: dict[str, np.ndarray],
                 av: Any) -> tuple[dict[str, Any], dict[str, dict[str, np.ndarray]]]:
    """One episode's row of the episodes table (its videos appended on the way) and its feature stats."""
    chunk, file = data_file
    row: dict[str, Any] = {"episode_index": index, "tasks": [episode.task], "length": episode.num_frames,
                           "data/chunk_index": chunk, "data/file_index": file,
                           "dataset_from_index": frames, "dataset_to_index": frames + episode.num_frames}
    ep_stats: dict[str, dict[str, np.ndarray]] = {}
    for key in schema.images:
        frames_in = episode.observations[key]
        ep_stats[schema.names[key]] = image_stats(frames_in[_sample_indices(len(frames_in))])
    for key, writer in videos.items():
        name = schema.names[key]
        frames_in = episode.observations[key]
        try:
            v_chunk, v_file, start, stop = writer.append(frames_in)
        except av.error.FFmpegError as exc:  # type: ignore[attr-defined]
            raise ExportError(f"{label(index, episode)}: field 'observations[{key!r}]': the {writer.encoder} "
                              f"encoder failed ({exc})") from exc
        row.update({f"videos/{name}/chunk_index": v_chunk, f"videos/{name}/file_index": v_file,
                    f"videos/{name}/from_timestamp": float(start), f"videos/{name}/to_timestamp": float(stop)})
    for name, array in values.items():
        ep_stats[name] = feature_stats(array)
    for name in schema.features:
        for stat, value in ep_stats[name].items():
            row[f"stats/{name}/{stat}"] = value.tolist()
    row.update({EVTA_SUCCESS: bool(episode.success), EVTA_TARGET: float(episode.target),
                EVTA_FRAME_SKIP: int(episode.frame_skip), EVTA_NAME: episode.name or "",
                EVTA_META: json.dumps(episode.meta, default=str, sort_keys=True),
                EVTA_ACTION_STEPS: len(episode.actions) if schema.actions else 0})
    return row, ep_stats


def _add_v21_rows(jsonl: dict[str, list[str]], row: dict[str, Any], ep_stats: dict[str, dict[str, np.ndarray]],
                  index: int, schema: _Schema) -> None:
    """A v2.1 dataset's ``episodes.jsonl`` and ``episodes_stats.jsonl`` lines of one episode."""
    jsonl["episodes.jsonl"].append(json.dumps({k: v for k, v in row.items() if not k.startswith(
        ("stats/", "data/", "videos/", "dataset_"))}))
    jsonl["episodes_stats.jsonl"].append(json.dumps({"episode_index": index, "stats": {
        name: {k: ep_stats[name][k].tolist() for k in V21_STAT_KEYS} for name in schema.features}}))


def _dataset_info(v21: bool, schema: _Schema, count: int, frames: int, n_tasks: int, videos: int, fps: int,
                  robot_type: str | None, chunks_size: int, data_files_size_in_mb: float,
                  video_files_size_in_mb: float) -> dict[str, Any]:
    """``meta/info.json`` of a v2.1 or v3.0 dataset."""
    if v21:
        return {"codebase_version": "v2.1", "robot_type": robot_type, "total_episodes": count,
                "total_frames": frames, "total_tasks": n_tasks,
                "total_videos": count * videos,
                "total_chunks": (count - 1) // int(chunks_size) + 1, "chunks_size": int(chunks_size),
                "fps": fps, "splits": {"train": f"0:{count}"}, "data_path": DATA_PATH_V21,
                "video_path": VIDEO_PATH_V21 if videos else None, "features": schema.features}
    return {
        "codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": count,
        "total_frames": frames, "total_tasks": n_tasks, "chunks_size": int(chunks_size),
        "data_files_size_in_mb": data_files_size_in_mb, "video_files_size_in_mb": video_files_size_in_mb,
        "fps": fps, "splits": {"train": f"0:{count}"}, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None, "features": schema.features,
    }


def _write_meta(tmp: Path, v21: bool, info: dict[str, Any], tasks: dict[str, int], jsonl: dict[str, list[str]],
                stats: dict[str, list[dict[str, np.ndarray]]]) -> None:
    """The ``meta/`` files besides the episodes table: tasks, info.json, stats.json (and v2.1's jsonl files)."""
    if v21:
        jsonl["tasks.jsonl"] = [json.dumps({"task_index": i, "task": t}) for t, i in tasks.items()]
        (tmp / "meta").mkdir(exist_ok=True)
        for name, lines in jsonl.items():
            (tmp / "meta" / name).write_text("".join(line + "\n" for line in lines))
    else:
        pq = require("pyarrow.parquet")
        pq.write_table(tasks_table(list(tasks)), tmp / "meta" / "tasks.parquet")
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    dataset_stats = {name: aggregate_stats(per) for name, per in stats.items()}
    (tmp / "meta" / "stats.json").write_text(json.dumps(_jsonable(dataset_stats), indent=4) + "\n")


def _chain(first: Episode, rest: Iterable[Episode]) -> Iterable[Episode]:
    yield first
    yield from rest


def _reorder(row: dict[str, Any]) -> dict[str, Any]:
    """Column order of LeRobot's episode rows: references, then stats, then meta/episodes, then evta's."""
    head = [k for k in row if not k.startswith(("stats/", "meta/", "evta/"))]
    tail = [k for k in row if k.startswith("stats/")] + [k for k in row if k.startswith("meta/")] + \
        [k for k in row if k.startswith("evta/")]
    return {k: row[k] for k in head + tail}


def _replace_dir(tmp: Path, root: Path) -> None:
    """Move the finished dataset ``tmp`` to ``root`` (an existing ``root`` is replaced only at the end)."""
    old = None
    if root.exists():
        if root.is_dir() and not any(root.iterdir()):
            root.rmdir()
        else:
            old = root.with_name(f".{root.name}.old-{os.getpid()}")
            os.replace(root, old)
    os.replace(tmp, root)
    if old is not None:
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)


__all__ = ["ExportError", "ExportSummary", "write_lerobot", "video_encoder", "feature_stats", "image_stats",
           "aggregate_stats", "tasks_table"]
