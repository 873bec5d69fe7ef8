"""Stream LeRobot datasets (layouts v2.1 and v3.0) into evta episodes, with pyarrow and PyAV only.

lerobot itself is never imported (it pins a torch this project cannot sit beside). The layouts:

v2.1 (one file per episode)::

    meta/info.json        codebase_version "v2.1", fps, chunks_size, features, data_path, video_path
    meta/episodes.jsonl   {"episode_index", "tasks": [...], "length", ...} one line per episode
    meta/tasks.jsonl      {"task_index", "task"}
    data/chunk-000/episode_000000.parquet
    videos/chunk-000/<video_key>/episode_000000.mp4

v3.0 (several episodes per file, relational metadata)::

    meta/info.json        codebase_version "v3.0", data_path "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                          video_path "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    meta/tasks.parquet    task_index, the task string in the (pandas) index or a "task" column
    meta/episodes/chunk-000/file-000.parquet   episode_index, tasks, length, data/chunk_index, data/file_index,
                          dataset_from_index, dataset_to_index, videos/<key>/{chunk_index,file_index,
                          from_timestamp,to_timestamp}, stats/...
    data/chunk-000/file-000.parquet
    videos/<video_key>/chunk-000/file-000.mp4

Frames: ``index``, ``episode_index``, ``frame_index``, ``timestamp``, ``task_index``, features such as
``observation.images.<cam>`` (dtype ``image``: a parquet struct ``{bytes, path}``; dtype ``video``: frames of
the mp4 at ``from_timestamp + timestamp``), ``observation.state``, ``action``, ``next.done``, ``next.success``.

Observation keys drop the ``observation.images.`` / ``observation.`` prefix (``observation.images.top`` ->
``top``, ``observation.state`` -> ``state``); ``camera_map`` renames them further. The success label comes from
``success_field`` — a per-frame column (success if any frame is true; numbers count as true above 0.5) or
a field of the episode metadata — or ``assume_success`` for demonstration datasets.

Datasets written by evta (:mod:`evta.data.io.lerobot_export`) carry evta's own episode fields in
``meta/episodes``: ``evta/success`` (the outcome, read first by default), ``evta/target`` (the terminal
target), ``evta/frame_skip``, ``evta/name`` and ``evta/meta`` (JSON); they come back exactly, and such an
episode is not cut at its first success (it already ends where it was stored to end).

An evta episode has one task: an episode whose frames carry several ``task_index`` values (or whose
``tasks`` metadata lists several tasks and whose frames have no ``task_index``) is refused, naming the file,
the episode and the field. Every imported episode records the dataset it came from: ``meta["dataset"]``
(the resolved root) and ``meta["dataset_info_sha256"]`` (the sha256 of its ``meta/info.json``).
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from evta.data.episode import Episode, EpisodeError
from evta.data.io import FormatError, require
from evta.data.io.actions import actions_from_rows
from evta.data.schema import Feature

EVTA_SUCCESS, EVTA_TARGET, EVTA_FRAME_SKIP, EVTA_NAME, EVTA_META, EVTA_ACTION_STEPS = (
    "evta/success", "evta/target", "evta/frame_skip", "evta/name", "evta/meta", "evta/action_steps")
# evta's per-dataset settings live under this key inside these features' entries of info.json (see
# evta.data.io.lerobot_export.mark_features); the action feature's entry says how many env steps a row holds.
EVTA_FEATURE_KEY = "evta"
MARKED_FEATURES = ("next.success", "next.done")
DEFAULT_SUCCESS_FIELDS = (EVTA_SUCCESS, "next.success", "success", "is_success", "episode_success")
SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")


def evta_key(feature: str, camera_map: dict[str, str] | None = None) -> str:
    """The evta observation key of a LeRobot feature name (``camera_map`` wins, by full or short name)."""
    camera_map = camera_map or {}
    short = feature
    for prefix in ("observation.images.", "observation."):
        if feature.startswith(prefix):
            short = feature[len(prefix):]
            break
    return camera_map.get(feature, camera_map.get(short, short))


def load_info(root: Path) -> dict[str, Any]:
    path = root / "meta" / "info.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise FormatError(f"{path}: missing; {root} is not a LeRobot dataset") from exc
    except json.JSONDecodeError as exc:
        raise FormatError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(info, dict):
        raise FormatError(f"{path}: expected a JSON object, got {type(info).__name__}")
    for field in ("codebase_version", "features", "data_path", "fps"):
        if field not in info:
            raise FormatError(f"{path}: field {field!r} missing")
    if info["codebase_version"] not in SUPPORTED_VERSIONS:
        raise FormatError(f"{path}: field 'codebase_version': {info['codebase_version']!r} is not one of "
                          f"{SUPPORTED_VERSIONS}")
    fps = info["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise FormatError(f"{path}: field 'fps': expected a positive number, got {fps!r}")
    if not isinstance(info["features"], dict) or \
            not all(isinstance(f, dict) and "dtype" in f for f in info["features"].values()):
        raise FormatError(f"{path}: field 'features': expected {{name: {{'dtype', 'shape', ...}}}}")
    for field in ("data_path", "video_path"):
        if info.get(field) is not None and not isinstance(info[field], str):
            raise FormatError(f"{path}: field {field!r}: expected a path template string, got {info[field]!r}")
    return info


def info_sha256(root: str | Path) -> str:
    """sha256 of a dataset's ``meta/info.json``: with its resolved root, the identity imports record."""
    path = Path(root) / "meta" / "info.json"
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise FormatError(f"{path}: unreadable ({exc})") from exc


def read_parquet(path: Path, what: str = "file") -> Any:
    """A parquet file as a pyarrow table, or a :class:`FormatError` naming the file."""
    pa = require("pyarrow")
    pq = require("pyarrow.parquet")
    if not path.exists():
        raise FormatError(f"{path}: {what} missing")
    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise FormatError(f"{path}: {what} is not a readable parquet file ({exc})") from exc


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    rows = []
    try:
        text = path.read_text()
    except FileNotFoundError as exc:
        raise FormatError(f"{path}: missing") from exc
    for number, line in enumerate(text.splitlines(), start=1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise FormatError(f"{path}: line {number} is not valid JSON ({exc})") from exc
    return rows


def observation_features(info: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Features that become observations: camera images/videos and numeric vectors under ``observation.``."""
    out = {}
    for name, feature in info["features"].items():
        if not name.startswith("observation."):
            continue
        dtype = feature.get("dtype")
        numeric = dtype in ("float32", "float64", "float16", "int64", "int32")
        if dtype in ("image", "video") or (numeric and len(feature.get("shape", [])) == 1):
            out[name] = feature
    return out


# ---------------------------------------------------------------------------------------------- decoding
def decode_video_frames(path: Path, timestamps: np.ndarray, tolerance_s: float, where: str) -> np.ndarray:
    """RGB frames ``uint8 [N, H, W, 3]`` of ``path`` nearest to ``timestamps`` (seconds), each within tolerance."""
    av = require("av")
    timestamps = np.asarray(timestamps, dtype=np.float64)
    if not path.exists():
        raise FormatError(f"{where}: video file {path} is missing")
    first, last = float(timestamps.min()), float(timestamps.max())
    frames: list[np.ndarray] = []
    times: list[float] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if first > tolerance_s:
                # Seek to the keyframe at or before the episode's first frame: a v3 file holds many episodes.
                container.seek(int((first - tolerance_s) / stream.time_base), stream=stream, backward=True,
                               any_frame=False)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t < first - tolerance_s:
                    continue
                if t > last + tolerance_s:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(t)
    except av.error.FFmpegError as exc:  # type: ignore[attr-defined]
        raise FormatError(f"{where}: video file {path} cannot be decoded ({exc})") from exc
    if not frames:
        raise FormatError(f"{where}: video file {path} has no frames between {first:.4f}s and {last:.4f}s")
    have = np.asarray(times)
    nearest = np.abs(have[None, :] - timestamps[:, None]).argmin(axis=1)
    gap = np.abs(have[nearest] - timestamps)
    if (gap > tolerance_s).any():
        bad = int(np.argmax(gap > tolerance_s))
        raise FormatError(f"{where}: video file {path}: no frame within {tolerance_s:.4f}s of timestamp "
                          f"{timestamps[bad]:.4f}s (frame {bad}; nearest decoded frame at {have[nearest[bad]]:.4f}s)")
    return np.stack([frames[j] for j in nearest])


def decode_image_column(values: list[Any], root: Path, where: str) -> np.ndarray:
    """Images stored in parquet (HF ``Image`` feature: a struct ``{bytes, path}``) -> ``uint8 [N, H, W, 3]``."""
    from PIL import Image

    out = []
    for i, item in enumerate(values):
        data = item.get("bytes") if isinstance(item, dict) else item
        if data is None and isinstance(item, dict) and item.get("path"):
            try:
                data = (root / item["path"]).read_bytes()
            except OSError as exc:
                raise FormatError(f"{where}: frame {i}: image file {item['path']!r} unreadable ({exc})") from exc
        if not isinstance(data, (bytes, bytearray)):
            raise FormatError(f"{where}: frame {i}: image is neither encoded bytes nor a path")
        try:
            out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.uint8))
        except Exception as exc:  # PIL raises several unrelated types for corrupt data
            raise FormatError(f"{where}: frame {i}: image bytes cannot be decoded ({exc})") from exc
    return np.stack(out)


def numeric_column(table: Any, name: str, where: str) -> np.ndarray:
    """A numeric (list or scalar) parquet column -> ``float32 [N, D]``."""
    import pyarrow as pa
    import pyarrow.compute as pc

    column = table.column(name).combine_chunks()
    if column.null_count:
        raise FormatError(f"{where}: field {name!r} has {column.null_count} null rows")
    if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) or \
            pa.types.is_large_list(column.type):
        lengths = np.asarray(pc.list_value_length(column).to_numpy(zero_copy_only=False))
        if len(column) and (lengths != lengths[0]).any():
            bad = int(np.argmax(lengths != lengths[0]))
            raise FormatError(f"{where}: field {name!r}: rows have different lengths (frame 0 has {lengths[0]}, "
                              f"frame {bad} has {lengths[bad]})")
        flat = column.flatten()
        if flat.null_count:
            raise FormatError(f"{where}: field {name!r} has null entries inside its rows")
        values = flat.to_numpy(zero_copy_only=False).reshape(len(column), -1)
    else:
        values = column.to_numpy(zero_copy_only=False).reshape(len(column), 1)
    try:
        return np.asarray(values, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{where}: field {name!r}: expected numbers, got parquet type {column.type}") from exc


def _flags(table: Any, name: str, where: str) -> np.ndarray:
    values = table.column(name).to_numpy(zero_copy_only=False)
    if values.dtype == object:
        if any(v is None for v in values):
            raise FormatError(f"{where}: field {name!r} has null rows")
        values = values.astype(np.float64)
    if values.dtype == bool:
        return values
    return np.asarray(values, dtype=np.float64) > 0.5


# ---------------------------------------------------------------------------------------------- reader
class LeRobotReader:
    """Iterate a LeRobot dataset as evta episodes, one at a time.

    ``success_field``: a per-frame column or episode-metadata field holding the outcome (default: the
    first of ``evta/success``, ``next.success``, ``success``, ``is_success``, ``episode_success`` that exists).
    ``assume_success``: every episode is a success (demonstrations). ``truncate_at_success``: end an episode
    at its first successful frame, as the protocol requires. ``keys``: only these evta keys.
    """

    def __init__(self, root: str | Path, success_field: str | None = None, assume_success: bool = False,
                 camera_map: dict[str, str] | None = None, truncate_at_success: bool = True,
                 episodes: list[int] | None = None, keys: list[str] | None = None,
                 video_tolerance_s: float | None = None):
        self.root = Path(root)
        self.info_path = self.root / "meta" / "info.json"
        self.info = load_info(self.root)
        self.info_sha256 = info_sha256(self.root)
        self.version = self.info["codebase_version"]
        self.fps = float(self.info["fps"])
        self.success_field = success_field
        self.assume_success = assume_success
        self.camera_map = dict(camera_map or {})
        self.truncate_at_success = truncate_at_success
        self.only = set(episodes) if episodes is not None else None
        self.tolerance = video_tolerance_s if video_tolerance_s is not None else 0.5 / self.fps
        self.features = observation_features(self.info)
        if keys is not None:
            self.features = {k: v for k, v in self.features.items() if evta_key(k, self.camera_map) in keys}
        if not self.features:
            raise FormatError(f"{self.info_path}: field 'features' has no observation "
                              "features (observation.images.* / observation.state)")
        if any(f["dtype"] == "video" for f in self.features.values()) and not self.info.get("video_path"):
            raise FormatError(f"{self.info_path}: field 'video_path' missing but features have dtype 'video'")
        self._table_path: Path | None = None
        self._table: Any = None
        self.evta_marker = evta_marker(self.info, self.info_path)
        self.action_steps_per_frame = action_steps_per_frame(self.info, self.info_path)
        self._warned_lost = False

    # -------------------------------------------------------------- metadata
    def _path(self, field: str, **values: Any) -> Path:
        """Fill the info.json path template ``field`` (data_path / video_path)."""
        template = self.info[field]
        try:
            return self.root / template.format(**values)
        except (KeyError, IndexError, ValueError) as exc:
            raise FormatError(f"{self.info_path}: field {field!r}: template {template!r} cannot be filled with "
                              f"{sorted(values)} (codebase_version {self.version}; {exc!r})") from exc

    def tasks(self) -> dict[int, str]:
        if self.version.startswith("v2"):
            path = self.root / "meta" / "tasks.jsonl"
            out = {}
            for number, r in enumerate(_read_jsonl(path), start=1):
                if not isinstance(r, dict) or "task_index" not in r or "task" not in r:
                    raise FormatError(f"{path}: line {number}: fields 'task_index' and 'task' required, got {r!r}")
                out[_as_int(r["task_index"], f"{path}: line {number}: field 'task_index'")] = str(r["task"])
            return out
        path = self.root / "meta" / "tasks.parquet"
        table = read_parquet(path, "task table")
        names = table.column_names
        task_col = "task" if "task" in names else None
        if task_col is None:
            # pandas writes the task-string index as a column named in the schema's pandas metadata.
            meta = table.schema.metadata or {}
            try:
                pandas_meta = json.loads(meta.get(b"pandas", b"{}"))
            except json.JSONDecodeError:
                pandas_meta = {}
            index_cols = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
            task_col = next((c for c in index_cols if c in names), None)
            if task_col is None and "__index_level_0__" in names:
                task_col = "__index_level_0__"
        if task_col is None or "task_index" not in names:
            raise FormatError(f"{path}: needs columns 'task_index' and the task string (a 'task' column or the "
                              f"pandas index); found {names}")
        indices = table.column("task_index").to_pylist()
        if any(i is None for i in indices):
            raise FormatError(f"{path}: field 'task_index' has null rows")
        return dict(zip((_as_int(i, f"{path}: field 'task_index'") for i in indices),
                        (str(t) for t in table.column(task_col).to_pylist())))

    def episode_rows(self) -> Iterator[dict[str, Any]]:
        if self.version.startswith("v2"):
            path = self.root / "meta" / "episodes.jsonl"
            rows = _read_jsonl(path)
            for number, row in enumerate(rows, start=1):
                if not isinstance(row, dict) or row.get("episode_index") is None:
                    raise FormatError(f"{path}: line {number}: field 'episode_index' missing")
                row["episode_index"] = _as_int(row["episode_index"], f"{path}: line {number}: field 'episode_index'")
                row["_meta_file"] = str(path)
            yield from sorted(rows, key=lambda r: r["episode_index"])
            return
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FormatError(f"{self.root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet episode metadata")
        for path in files:
            table = read_parquet(path, "episode metadata")
            if "episode_index" not in table.column_names:
                raise FormatError(f"{path}: field 'episode_index' missing (columns: {table.column_names})")
            columns = [c for c in table.column_names if not c.startswith("stats/")]
            for number, row in enumerate(table.select(columns).to_pylist()):
                if row["episode_index"] is None:
                    raise FormatError(f"{path}: row {number}: field 'episode_index' is null")
                row["episode_index"] = _as_int(row["episode_index"], f"{path}: row {number}: field 'episode_index'")
                row["_meta_file"] = str(path)
                yield row

    def __len__(self) -> int:
        return sum(1 for r in self.episode_rows() if self.only is None or int(r["episode_index"]) in self.only)

    # -------------------------------------------------------------- frames
    def _data_table(self, path: Path) -> Any:
        if self._table_path != path:
            self._table = read_parquet(path, "data file")
            self._table_path = path
        return self._table

    def _frames(self, row: dict[str, Any]) -> tuple[Path, Any]:
        import pyarrow.compute as pc

        index = int(row["episode_index"])
        if self.version.startswith("v2"):
            chunk = index // int(self.info.get("chunks_size", 1000))
            path = self._path("data_path", episode_chunk=chunk, episode_index=index)
        else:
            refs = {}
            for field in ("data/chunk_index", "data/file_index"):
                if row.get(field) is None:
                    raise FormatError(f"{row['_meta_file']}: episode {index}: field {field!r} missing")
                refs[field] = _as_int(row[field], f"{row['_meta_file']}: episode {index}: field {field!r}")
            path = self._path("data_path", chunk_index=refs["data/chunk_index"],
                              file_index=refs["data/file_index"])
        table = self._data_table(path)
        for field in ("episode_index", "frame_index"):
            if field not in table.column_names:
                raise FormatError(f"{path}: episode {index}: column {field!r} missing")
        table = table.filter(pc.equal(table.column("episode_index"), index))
        if table.num_rows == 0:
            raise FormatError(f"{path}: episode {index}: no frames with this episode_index")
        table = table.sort_by("frame_index")
        return path, table

    def _video(self, key: str, row: dict[str, Any], table: Any, where: str) -> np.ndarray:
        index = int(row["episode_index"])
        if self.version.startswith("v2"):
            chunk = index // int(self.info.get("chunks_size", 1000))
            path = self._path("video_path", episode_chunk=chunk, video_key=key, episode_index=index)
            start = 0.0
        else:
            fields = [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
            for field in fields:
                if row.get(field) is None:
                    raise FormatError(f"{row['_meta_file']}: episode {index}: field {field!r} missing")
            meta_where = f"{row['_meta_file']}: episode {index}"
            path = self._path("video_path", video_key=key,
                              chunk_index=_as_int(row[fields[0]], f"{meta_where}: field {fields[0]!r}"),
                              file_index=_as_int(row[fields[1]], f"{meta_where}: field {fields[1]!r}"))
            try:
                start = float(row[fields[2]])
            except (TypeError, ValueError) as exc:
                raise FormatError(f"{meta_where}: field {fields[2]!r}: expected seconds, got "
                                  f"{row[fields[2]]!r}") from exc
        if "timestamp" in table.column_names:
            ts = numeric_column(table, "timestamp", where)[:, 0].astype(np.float64)
        else:
            ts = table.column("frame_index").to_numpy(zero_copy_only=False).astype(np.float64) / self.fps
        return decode_video_frames(path, start + ts, self.tolerance, f"{where}: field {key!r}")

    def _success(self, row: dict[str, Any], table: Any, where: str,
                 meta_where: str) -> tuple[bool, int | None, str | None]:
        """(success, first successful frame or None, the field it came from)."""
        if self.assume_success:
            return True, None, None
        names = [self.success_field] if self.success_field else list(DEFAULT_SUCCESS_FIELDS)
        for name in names:
            if name in table.column_names:
                flags = _flags(table, name, where)
                if not flags.any():
                    return False, None, name
                first = int(np.argmax(flags))
                # next.* columns describe the observation after the frame's action: the next frame.
                return True, first + 1 if name.startswith("next.") else first, name
            if row.get(name) is not None:
                value = row[name]
                if isinstance(value, (bool, np.bool_)) or (isinstance(value, (int, float)) and value in (0, 1)):
                    return bool(value), None, name
                raise FormatError(f"{meta_where}: episode {row['episode_index']}: field {name!r} must be a "
                                  f"boolean (or 0/1), got {value!r}")
        meta_fields = sorted(k for k in row if not k.startswith("_"))
        raise FormatError(
            f"{where}: no success label: field {'/'.join(names)!r} is neither a column of the data file "
            f"(columns: {table.column_names}) nor a field of the episode metadata {meta_where} "
            f"(fields: {meta_fields}); pass success_field (--success-field NAME) or assume_success "
            "(--assume-success) for demonstrations")

    def _task(self, row: dict[str, Any], table: Any, tasks: dict[int, str], where: str, meta_where: str) -> str:
        """The episode's one task; several (per frame or in its metadata) are refused."""
        import pyarrow.compute as pc

        index = row["episode_index"]
        if "task_index" in table.column_names:
            column = table.column("task_index")
            if column.null_count:
                raise FormatError(f"{where}: field 'task_index' has {column.null_count} null rows")
            values = sorted({_as_int(v, f"{where}: field 'task_index'") for v in pc.unique(column).to_pylist()})
            for value in values:
                if value not in tasks:
                    raise FormatError(f"{where}: field 'task_index': {value} is not in the tasks table")
            if len(values) > 1:
                listed = ", ".join(f"{v}: {tasks[v]!r}" for v in values)
                raise FormatError(f"{where}: field 'task_index': the frames carry {len(values)} different tasks "
                                  f"({listed}), but an evta episode has one task string. Split the episode where "
                                  "its task changes, or import the other episodes only (episodes=[...])")
            return tasks[values[0]]
        listed = row.get("tasks")
        if isinstance(listed, str):
            listed = [listed]
        if listed:
            distinct = list(dict.fromkeys(str(t) for t in listed))
            if len(distinct) > 1:
                raise FormatError(f"{meta_where}: episode {index}: field 'tasks' lists {len(distinct)} different "
                                  f"tasks {distinct} and {where} has no 'task_index' column saying which frame "
                                  "has which; an evta episode has one task string")
            return distinct[0]
        raise FormatError(f"{where}: no task: neither a 'task_index' column nor a 'tasks' metadata field")

    def _evta_fields(self, row: dict[str, Any], success_from: str | None,
                     meta_where: str) -> tuple[float | None, int, str | None, dict[str, Any]]:
        """evta's own episode fields (datasets evta wrote): target, frame_skip, name, meta."""
        where = f"{meta_where}: episode {row['episode_index']}"
        target = None
        if success_from == EVTA_SUCCESS and row.get(EVTA_TARGET) is not None:
            value = row[EVTA_TARGET]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise FormatError(f"{where}: field {EVTA_TARGET!r}: expected a number in [0, 1], got {value!r}")
            target = float(value)
        frame_skip = 1
        if self.evta_marker is not None and row.get(EVTA_FRAME_SKIP) is None:
            frame_skip = self._lost_fields(row, where)
        elif row.get(EVTA_FRAME_SKIP) is not None:
            frame_skip = _as_int(row[EVTA_FRAME_SKIP], f"{where}: field {EVTA_FRAME_SKIP!r}")
            if frame_skip < 1:
                raise FormatError(f"{where}: field {EVTA_FRAME_SKIP!r}: must be >= 1, got {frame_skip}")
        name = row.get(EVTA_NAME) or None
        meta: dict[str, Any] = {}
        if row.get(EVTA_META):
            try:
                meta = json.loads(row[EVTA_META])
            except (TypeError, json.JSONDecodeError) as exc:
                raise FormatError(f"{where}: field {EVTA_META!r} is not valid JSON ({exc})") from exc
            if not isinstance(meta, dict):
                raise FormatError(f"{where}: field {EVTA_META!r}: expected a JSON object, got "
                                  f"{type(meta).__name__}")
        return target, frame_skip, name, meta

    def _lost_fields(self, row: dict[str, Any], where: str) -> int:
        """An evta-written dataset whose episode rows lost evta's columns (lerobot's dataset tools rewrite
        meta/episodes with their own columns only): the frame skip from info.json's features, or a refusal;
        one warning per dataset saying what could not be restored."""
        frame_skip = self.evta_marker.get("frame_skip")
        missing = [f for f in self.evta_marker.get("episode_fields", [EVTA_FRAME_SKIP]) if row.get(f) is None]
        if frame_skip is None:
            raise FormatError(f"{where}: field {EVTA_FRAME_SKIP!r} is missing, and {self.info_path} (features "
                              f"{'/'.join(MARKED_FEATURES)}: {EVTA_FEATURE_KEY!r}) says evta wrote this dataset "
                              "with episodes of different frame skips: the frame skip of each episode is lost "
                              "(a LeRobot dataset tool rewrote meta/episodes without evta's columns). Re-export "
                              "the episodes from their evta store, or edit them there")
        if not self._warned_lost:
            self._warned_lost = True
            warnings.warn(f"{self.root}: written by evta, but meta/episodes lacks {missing} (a LeRobot dataset "
                          f"tool rewrote it without evta's columns): frame_skip {frame_skip} restored from "
                          f"{self.info_path} features, terminal targets from the 'next.reward' column; episode "
                          "names and evta metadata are lost, and a short last gap of env-step actions keeps "
                          "its zero padding", stacklevel=3)
        return int(frame_skip)

    def _episode(self, row: dict[str, Any], tasks: dict[int, str]) -> Episode:
        index = int(row["episode_index"])
        meta_where = row.get("_meta_file") or str(self.root / "meta" / "episodes.jsonl")
        path, table = self._frames(row)
        where = f"{path} episode {index}"
        if row.get("length") is not None:
            length = _as_int(row["length"], f"{meta_where}: episode {index}: field 'length'")
            if length != table.num_rows:
                raise FormatError(f"{meta_where}: episode {index}: field 'length' says {row['length']} frames but "
                                  f"{path} holds {table.num_rows}")
        task = self._task(row, table, tasks, where, meta_where)
        success, first, success_from = self._success(row, table, where, meta_where)
        target, frame_skip, name, exported_meta = self._evta_fields(row, success_from, meta_where)
        if target is None and self.evta_marker is not None and row.get(EVTA_TARGET) is None and \
                self.evta_marker.get("target") in table.column_names and success_from in ("next.success", None):
            column = table.column(self.evta_marker["target"])
            if column.null_count:
                raise FormatError(f"{where}: field {self.evta_marker['target']!r} has {column.null_count} null rows")
            target = float(column[-1].as_py())     # the terminal target z, on the last frame
        observations: dict[str, np.ndarray] = {}
        schema: dict[str, Feature] = {}
        for feature_name, feature in self.features.items():
            key = evta_key(feature_name, self.camera_map)
            if feature["dtype"] == "video":
                observations[key] = self._video(feature_name, row, table, where)
            elif feature_name not in table.column_names:
                raise FormatError(f"{where}: feature {feature_name!r} is declared in info.json but is not a column")
            elif feature["dtype"] == "image":
                observations[key] = decode_image_column(table.column(feature_name).to_pylist(), self.root,
                                                        f"{where}: field {feature_name!r}")
            else:
                observations[key] = numeric_column(table, feature_name, where)
            declared = declared_feature(observations[key], feature["dtype"] in ("video", "image"))
            if declared is not None:
                schema[key] = declared
        actions = None
        if "action" in table.column_names and table.num_rows > 1:
            # One row per stored frame (each the actions of the env steps to the next frame); the episode
            # keeps the actions between its T+1 observations, without the padding.
            steps = row.get(EVTA_ACTION_STEPS)
            steps = None if steps is None else _as_int(steps, f"{meta_where}: episode {index}: field "
                                                              f"{EVTA_ACTION_STEPS!r}")
            try:
                actions = actions_from_rows(numeric_column(table, "action", where), self.action_steps_per_frame,
                                            steps)
            except ValueError as exc:
                raise FormatError(f"{where}: field 'action': {exc} ({self.info_path} features.action."
                                  f"{EVTA_FEATURE_KEY}.env_steps_per_frame)") from exc
        if success and first is not None and self.truncate_at_success:
            stop = min(first, table.num_rows - 1) + 1
            observations = {k: v[:stop] for k, v in observations.items()}
            actions = actions[:stop - 1] if actions is not None else None
        meta = {**exported_meta, "source": "lerobot", "lerobot_version": self.version, "episode_index": index,
                "fps": self.fps, "dataset": str(self.root.resolve()), "dataset_info_sha256": self.info_sha256}
        try:
            return Episode(task=task, observations=observations, success=success, target=target, actions=actions,
                           meta=meta, frame_skip=frame_skip, name=name or f"{self.root.name}/episode_{index:06d}",
                           schema=schema)
        except EpisodeError as exc:
            raise FormatError(f"{where}: {exc}") from exc

    def __iter__(self) -> Iterator[Episode]:
        tasks = self.tasks()
        for row in self.episode_rows():
            if self.only is not None and int(row["episode_index"]) not in self.only:
                continue
            yield self._episode(row, tasks)


def declared_feature(frames: np.ndarray, pixels: bool) -> Feature | None:
    """What a LeRobot feature's decoded frames are: an ``image``/``video`` feature an RGB camera image, any
    other a state vector. None where the frames have a rank neither kind has (validation names the key)."""
    if pixels and frames.ndim == 4:
        return Feature.image(max(frames.shape[1], 1), max(frames.shape[2], 1))
    if not pixels and frames.ndim == 2:
        return Feature.vector(max(frames.shape[1], 1))
    return None


def evta_marker(info: dict[str, Any], info_path: Path) -> dict[str, Any] | None:
    """evta's per-dataset settings recorded in ``info.json``'s features, or None (not written by evta)."""
    for name in MARKED_FEATURES:
        marker = info["features"].get(name, {}).get(EVTA_FEATURE_KEY)
        if marker is None:
            continue
        frame_skip = marker.get("frame_skip") if isinstance(marker, dict) else "?"
        if frame_skip is not None and (isinstance(frame_skip, bool) or not isinstance(frame_skip, int)
                                       or frame_skip < 1):
            raise FormatError(f"{info_path}: field 'features.{name}.{EVTA_FEATURE_KEY}.frame_skip': expected a "
                              f"positive integer or null, got {frame_skip!r}")
        return marker
    return None


def action_steps_per_frame(info: dict[str, Any], info_path: Path) -> int:
    """How many env steps' actions one ``action`` row holds (1 unless evta wrote action chunks)."""
    marker = info["features"].get("action", {}).get(EVTA_FEATURE_KEY) or {}
    steps = marker.get("env_steps_per_frame", 1) if isinstance(marker, dict) else None
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise FormatError(f"{info_path}: field 'features.action.{EVTA_FEATURE_KEY}.env_steps_per_frame': expected "
                          f"a positive integer, got {steps!r}")
    return steps


def _as_int(value: Any, where: str) -> int:
    """An integer field (ints, or floats and strings holding one), or a FormatError naming ``where``."""
    if isinstance(value, bool):
        raise FormatError(f"{where}: expected an integer, got {value!r}")
    try:
        number = float(value)
        if number.is_integer():
            return int(number)
    except (TypeError, ValueError, OverflowError):
        pass
    raise FormatError(f"{where}: expected an integer, got {value!r}")


def read_lerobot(root: str | Path, **options: Any) -> Iterator[Episode]:
    """Stream episodes of a LeRobot dataset (v2.1 or v3.0); options as :class:`LeRobotReader`."""
    yield from LeRobotReader(root, **options)
