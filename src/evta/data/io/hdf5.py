"""HDF5 rollouts: the paper's released layout (read and write) and LIBERO / robomimic demonstrations (read).

The paper's layout (one file per task in the release, any number of files here)::

    traj_<i>/                      one group per rollout, i = 0, 1, ...
        obs_main_images   (T, H, W, 3) uint8   third-person camera (float in [0, 1] is accepted on read)
        obs_wrist_images  (T, H, W, 3) uint8   wrist camera
        rewards           (T,) float           terminal target z at index -1, other entries unused
        dones             (T,) bool
        actions           (T, A)
        attrs: success (bool), task_prompt (str), task_index (int)

Generalised both ways: an image dataset ``obs_<name>_images`` is observation ``<name>`` and any other
``obs_<name>`` a state vector, so ``main``/``wrist`` are the default evta keys. The writer records each
dataset's evta key in an ``evta_key`` attribute and the reader restores it, so a store round-trips with
its own key names; ``camera_map`` overrides either way. The layout stores one action per observation; an
:class:`Episode` keeps the ``T-1`` actions between its ``T`` observations, and the writer pads the last row
with zeros.

The paper authors' loader reads ``obs_main_images`` and ``obs_wrist_images`` of every group and takes
consecutive frames as consecutive env steps. The writer therefore refuses (before any file is in place) an
episode without a camera for either name, or stored every ``frame_skip > 1`` steps — that loader would
raise ``KeyError`` on the first and read the second's windows over ``frame_skip`` times the time — unless
``allow_incompatible=True`` (``evta export --allow-incompatible``): such files are for evta's own reader,
which reads the ``frame_skip`` attribute and any set of cameras. They keep the layout's shapes: ``actions``
has one row per frame, which for an episode stored every ``k`` env steps holds the ``k`` env steps'
actions to the next frame, flattened (``(T, k*A)``; attributes ``env_steps_per_row`` = k and
``env_steps``, the number of real actions; :mod:`evta.data.io.actions`).

LIBERO / robomimic demonstrations::

    data/                          attrs: env_args (JSON), problem_info (JSON, LIBERO: language_instruction)
        demo_<i>/                  attrs: num_samples
            obs/<agentview_rgb | eye_in_hand_rgb | agentview_image | robot0_eye_in_hand_image | ...>
            next_obs/...           (robomimic) the observation after each action
            actions (N, A), dones (N,), rewards (N,)

Demonstrations are successes. LIBERO renders images upside down and its demos store them that way;
``flip="auto"`` rotates them by 180° (as LIBERO policies do) when the file carries ``problem_info``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from evta.data.episode import Episode, EpisodeError
from evta.data.io import FormatError, require
from evta.data.io.actions import action_rows, actions_from_rows, steps_per_row
from evta.data.schema import Feature, SchemaError

PAPER_CAMERAS = ("main", "wrist")
ROBOMIMIC_CAMERA_MAP = {
    "agentview_rgb": "main", "eye_in_hand_rgb": "wrist",                  # LIBERO
    "agentview_image": "main", "robot0_eye_in_hand_image": "wrist",      # robomimic / robosuite
}
# evta keys that collectors use for the third-person and wrist views, in order of preference.
MAIN_CANDIDATES = ("main", "corner", "agentview", "image", "top", "front")
WRIST_CANDIDATES = ("wrist", "gripperPOV", "eye_in_hand", "wrist_image", "hand")


def hdf5_files(path: str | os.PathLike) -> list[Path]:
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or directory")
    files = sorted(p for p in path.rglob("*") if p.suffix in (".hdf5", ".h5"))
    if not files:
        raise FormatError(f"{path}: no .hdf5/.h5 files found")
    return files


def frames_to_uint8(frames: np.ndarray) -> np.ndarray:
    """Stored frames (uint8, or float in [0, 1] / [0, 255]) as uint8."""
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames
    if np.issubdtype(frames.dtype, np.floating):
        if float(frames.max(initial=0.0)) <= 1.0:
            frames = frames * 255.0
        return np.clip(np.rint(frames), 0, 255).astype(np.uint8)
    return np.clip(frames, 0, 255).astype(np.uint8)


def _numbered(keys: Iterable[str], prefix: str, where: str) -> list[str]:
    out = []
    for key in keys:
        if key.startswith(prefix):
            suffix = key[len(prefix):]
            if not suffix.isdigit():
                raise FormatError(f"{where}: group {key!r} does not end in an integer index")
            out.append(key)
    return sorted(out, key=lambda k: int(k[len(prefix):]))


def _attr_str(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
        return value.decode() if isinstance(value, bytes) else str(value)
    return str(value)


def task_from_filename(path: Path, suffixes: tuple[str, ...] = ("_data", "_demo")) -> str:
    stem = path.stem
    for suffix in suffixes:
        if stem.endswith(suffix):
            stem = stem[: -len(suffix)]
    return stem.replace("_", " ")


def _episode(where: str, **fields: Any) -> Episode:
    try:
        return Episode(**fields)
    except EpisodeError as exc:
        raise FormatError(f"{where}: {exc}") from exc


# ---------------------------------------------------------------------------------------------- paper layout
def read_paper_hdf5(path: str | os.PathLike, camera_map: dict[str, str] | None = None,
                    keys: list[str] | None = None) -> Iterator[Episode]:
    """Stream the ``traj_<i>`` rollouts of one file or of every .hdf5 under a directory."""
    h5py = require("h5py")
    camera_map = camera_map or {}
    for file in hdf5_files(path):
        with h5py.File(file, "r") as handle:
            groups = _numbered(handle.keys(), "traj_", str(file))
            if not groups:
                raise FormatError(f"{file}: no traj_<i> groups (is this the paper's rollout layout?)")
            for name in groups:
                yield _paper_episode(file, name, handle[name], camera_map, keys)


def _paper_episode(file: Path, name: str, group: Any, camera_map: dict[str, str],
                   keys: list[str] | None) -> Episode:
    where = f"{file} {name}"
    observations: dict[str, np.ndarray] = {}
    schema: dict[str, Feature] = {}
    for dataset_name in sorted(group.keys()):
        if not dataset_name.startswith("obs_"):
            continue
        dataset = group[dataset_name]
        layout_key = dataset_name[4:]
        is_image = layout_key.endswith("_images") and dataset.ndim == 4
        if is_image:
            layout_key = layout_key[: -len("_images")]
        stored_key = _attr_str(dataset.attrs["evta_key"]) if "evta_key" in dataset.attrs else layout_key
        key = camera_map.get(layout_key, camera_map.get(stored_key, stored_key))
        if keys is not None and key not in keys:
            continue
        observations[key], schema[key] = _paper_observation(f"{where} {dataset_name}", dataset, is_image)
    if not observations:
        raise FormatError(f"{where}: no obs_* datasets (expected obs_main_images, obs_wrist_images)")
    attrs = group.attrs
    task = next((_attr_str(attrs[a]) for a in ("task_prompt", "task_description") if a in attrs), None)
    task = task or task_from_filename(file)
    target = None
    if "rewards" in group:
        rewards = np.asarray(group["rewards"][()], dtype=np.float64).reshape(-1)
        if rewards.size == 0:
            raise FormatError(f"{where}: field 'rewards' is empty")
        target = float(rewards[-1])
    if "success" in attrs:
        success = bool(np.asarray(attrs["success"]).item())
    elif target is not None:
        success = target > 0.5
    else:
        raise FormatError(f"{where}: no outcome: neither a 'success' attribute nor a 'rewards' dataset")
    if success and target is not None and target != 1.0:
        raise FormatError(f"{where}: field 'rewards': a successful rollout has terminal target 1.0 at index -1, "
                          f"got {target}")
    length = next(iter(observations.values())).shape[0]
    actions = None
    if "actions" in group:
        actions = np.asarray(group["actions"][()], dtype=np.float32)
        actions = actions.reshape(len(actions), -1)
        per_row = int(np.asarray(group["actions"].attrs.get("env_steps_per_row", 1)).item())
        if len(actions) == length:
            # One row per observation in the layout (the last leads nowhere stored); evta's frame-skip files
            # hold each gap's env-step actions in one row.
            steps = group["actions"].attrs.get("env_steps")
            try:
                actions = actions_from_rows(actions, per_row, None if steps is None else int(steps))
            except ValueError as exc:
                raise FormatError(f"{where}: field 'actions': {exc} (attribute 'env_steps_per_row')") from exc
        elif len(actions) != length - 1 or per_row != 1:
            raise FormatError(f"{where}: field 'actions' has {len(actions)} rows for {length} observations")
    meta: dict[str, Any] = {"source": "hdf5", "file": str(file), "traj_key": name}
    if "task_index" in attrs:
        meta["task_index"] = int(np.asarray(attrs["task_index"]).item())
    if "evta_meta" in attrs:
        try:
            meta = {**json.loads(_attr_str(attrs["evta_meta"])), **meta}
        except json.JSONDecodeError as exc:
            raise FormatError(f"{where}: attribute 'evta_meta' is not valid JSON ({exc})") from exc
    frame_skip = int(np.asarray(attrs["frame_skip"]).item()) if "frame_skip" in attrs else 1
    episode_name = _attr_str(attrs["name"]) if "name" in attrs else f"{file.stem}/{name}"
    return _episode(where, task=task, observations=observations, success=success, target=target,
                    actions=actions, meta=meta, frame_skip=frame_skip, name=episode_name, schema=schema)


def _paper_observation(where: str, dataset: Any, is_image: bool) -> tuple[np.ndarray, Feature]:
    """One ``obs_*`` dataset's frames and their declaration: the ``evta_feature`` attribute evta's exporter
    writes (frames kept as stored), else an ``*_images`` dataset is a camera image (as uint8) and any other
    a state vector (as float32)."""
    data = dataset[()]
    if "evta_feature" in dataset.attrs:
        try:
            feature = Feature.from_dict(json.loads(_attr_str(dataset.attrs["evta_feature"])))
        except (json.JSONDecodeError, SchemaError, TypeError) as exc:
            raise FormatError(f"{where}: attribute 'evta_feature' is not a valid feature declaration ({exc})") from exc
        if feature.is_pixels:
            return np.asarray(data), feature
        return np.asarray(data, dtype=np.float32).reshape(len(data), -1), feature
    if is_image:  # RGB, as the layout has it (an array of another shape fails validation, naming the key)
        data = frames_to_uint8(data)
        return data, Feature.image(max(data.shape[1], 1), max(data.shape[2], 1))
    data = np.asarray(data, dtype=np.float32).reshape(len(data), -1)
    return data, Feature.vector(max(data.shape[1], 1))


def default_export_map(keys: Iterable[str]) -> dict[str, str]:
    """evta key -> layout name: the preferred third-person key becomes ``main``, the wrist key ``wrist``."""
    keys = list(keys)
    out = {}
    main = next((k for k in MAIN_CANDIDATES if k in keys), None)
    wrist = next((k for k in WRIST_CANDIDATES if k in keys), None)
    if main is not None:
        out[main] = "main"
    if wrist is not None:
        out[wrist] = "wrist"
    return out


class IncompatibleExport(ValueError):
    """An episode the paper authors' HDF5 loader would fail on or misread. The message says why and how to
    write it anyway."""


def paper_loader_problems(episode: Episode, mapping: dict[str, str]) -> list[str]:
    """Why the paper authors' loader would fail on or misread ``episode`` written with ``mapping`` (evta key
    -> layout name); empty when it reads it as evta does."""
    images = episode.pixel_keys
    written = [f"obs_{mapping.get(k, k)}_images" for k in images]
    problems = []
    missing = [f"obs_{name}_images" for name in PAPER_CAMERAS if f"obs_{name}_images" not in written]
    if missing:
        problems.append(f"no camera is written as {' or '.join(missing)} (the authors' loader reads "
                        "obs_main_images and obs_wrist_images and raises KeyError without either; this episode's "
                        f"cameras {images} are written as {written}; name them with key_map / --camera-map "
                        "EVTA=main EVTA=wrist)")
    if episode.frame_skip != 1:
        problems.append(f"frame_skip {episode.frame_skip}: one frame every {episode.frame_skip} env steps, but the "
                        "authors' loader takes consecutive frames as consecutive steps, so its windows would span "
                        f"{episode.frame_skip}x the time (the frame_skip attribute is evta's alone)")
    return problems


def write_paper_hdf5(episodes: Iterable[Episode], path: str | os.PathLike, key_map: dict[str, str] | None = None,
                     compression: str | None = "gzip", allow_incompatible: bool = False) -> int:
    """Write episodes as ``traj_<i>`` groups of one file (atomically: a temp file renamed into place).

    ``key_map``: evta key -> layout name (``corner -> main`` writes ``obs_main_images``); by default the
    preferred third-person and wrist keys (see :func:`default_export_map`). Returns the episode count.
    Raises :class:`IncompatibleExport` (and leaves no file) for an episode the paper authors' loader would
    fail on or misread (:func:`paper_loader_problems`), unless ``allow_incompatible``.
    """
    h5py = require("h5py")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    task_index: dict[str, int] = {}
    count = 0
    try:
        with h5py.File(tmp, "w") as handle:
            for count, episode in enumerate(episodes, start=1):  # noqa: B007 - count is the result
                mapping = key_map if key_map is not None else default_export_map(episode.observations)
                problems = [] if allow_incompatible else paper_loader_problems(episode, mapping)
                if problems:
                    raise IncompatibleExport(
                        f"episode {count - 1} ({episode.name or episode.task!r}): the paper authors' loader would "
                        f"misread {path.name}: " + "; ".join(problems) + ". No file was written (an existing "
                        "one is left as it was). To write it anyway, for evta's own reader, pass "
                        "allow_incompatible=True (evta export --allow-incompatible)")
                group = handle.create_group(f"traj_{count - 1}")
                used: dict[str, str] = {}
                for key, value in sorted(episode.observations.items()):
                    layout = mapping.get(key, key)
                    image = episode.schema[key].is_pixels
                    dataset_name = f"obs_{layout}_images" if image else f"obs_{layout}"
                    if dataset_name in used:
                        raise ValueError(f"episode {episode.name!r}: observations {used[dataset_name]!r} and "
                                         f"{key!r} both map to HDF5 dataset {dataset_name!r}")
                    used[dataset_name] = key
                    chunks = (1, *value.shape[1:]) if image else None
                    dataset = group.create_dataset(dataset_name, data=value, chunks=chunks,
                                                   compression=compression if image else None)
                    dataset.attrs["evta_key"] = key
                    if episode.schema[key].kind == "depth":  # the layout knows only RGB images and vectors
                        dataset.attrs["evta_feature"] = json.dumps(episode.schema[key].to_dict())
                length = episode.num_frames
                rewards = np.zeros(length, dtype=np.float32)
                rewards[-1] = episode.target
                dones = np.zeros(length, dtype=bool)
                dones[-1] = True
                group.create_dataset("rewards", data=rewards)
                group.create_dataset("dones", data=dones)
                if episode.actions is not None:
                    per_row = steps_per_row(episode)
                    if per_row is None:
                        raise ValueError(f"episode {count - 1} ({episode.name or episode.task!r}): field 'actions': "
                                         f"{len(episode.actions)} actions for {length} frames stored every "
                                         f"{episode.frame_skip} env steps fill neither one row per frame nor one "
                                         "action per env step; no file was written")
                    actions = group.create_dataset("actions", data=action_rows(episode, per_row))
                    if per_row != 1:
                        actions.attrs["env_steps_per_row"] = per_row
                        actions.attrs["env_steps"] = len(episode.actions)
                group.attrs["success"] = bool(episode.success)
                group.attrs["task_prompt"] = episode.task
                group.attrs["task_index"] = task_index.setdefault(episode.task, len(task_index))
                if episode.frame_skip != 1:
                    group.attrs["frame_skip"] = int(episode.frame_skip)
                if episode.name:
                    group.attrs["name"] = episode.name
                group.attrs["evta_meta"] = json.dumps(episode.meta, default=str)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return count


# ---------------------------------------------------------------------------------------------- LIBERO / robomimic
def read_robomimic(path: str | os.PathLike, camera_map: dict[str, str] | None = None, flip: bool | str = "auto",
                   task: str | None = None, keys: list[str] | None = None,
                   truncate_at_success: bool = True) -> Iterator[Episode]:
    """Stream ``data/demo_<i>`` demonstrations (all successes) of one file or every .hdf5 under a directory.

    ``camera_map`` extends :data:`ROBOMIMIC_CAMERA_MAP` (obs name -> evta key). ``task`` overrides the
    language instruction (LIBERO: ``problem_info['language_instruction']``; otherwise the file name).
    """
    h5py = require("h5py")
    mapping = {**ROBOMIMIC_CAMERA_MAP, **(camera_map or {})}
    for file in hdf5_files(path):
        with h5py.File(file, "r") as handle:
            if "data" not in handle:
                raise FormatError(f"{file}: no 'data' group (is this a LIBERO/robomimic demo file?)")
            data = handle["data"]
            problem_info = _json_attr(data, "problem_info", file)
            env_args = _json_attr(data, "env_args", file)
            instruction = task or (problem_info or {}).get("language_instruction") or task_from_filename(file)
            do_flip = (problem_info is not None) if flip == "auto" else bool(flip)
            demos = _numbered(data.keys(), "demo_", f"{file} data")
            if not demos:
                raise FormatError(f"{file}: group 'data' has no demo_<i> groups")
            for name in demos:
                yield _robomimic_episode(file, name, data[name], mapping, keys, do_flip, instruction,
                                         env_args, truncate_at_success)


def _json_attr(group: Any, name: str, file: Path) -> dict[str, Any] | None:
    if name not in group.attrs:
        return None
    try:
        value = json.loads(_attr_str(group.attrs[name]))
    except json.JSONDecodeError as exc:
        raise FormatError(f"{file}: attribute data.{name} is not valid JSON ({exc})") from exc
    return value if isinstance(value, dict) else None


def _robomimic_episode(file: Path, name: str, demo: Any, mapping: dict[str, str], keys: list[str] | None,
                       flip: bool, task: str, env_args: dict[str, Any] | None,
                       truncate_at_success: bool) -> Episode:
    where = f"{file} data/{name}"
    if "obs" not in demo:
        raise FormatError(f"{where}: field 'obs' missing")
    if "actions" not in demo:
        raise FormatError(f"{where}: field 'actions' missing")
    actions = np.asarray(demo["actions"][()], dtype=np.float32)
    actions = actions.reshape(len(actions), -1)
    observations: dict[str, np.ndarray] = {}
    schema: dict[str, Feature] = {}
    for obs_name in sorted(demo["obs"].keys()):
        key = mapping.get(obs_name, obs_name)
        if keys is not None and key not in keys:
            continue
        value = np.asarray(demo["obs"][obs_name][()])
        if "next_obs" in demo and obs_name in demo["next_obs"]:
            # robomimic stores the observation after each action: its last one closes the episode.
            value = np.concatenate([value, np.asarray(demo["next_obs"][obs_name][-1:])])
        if value.ndim == 4 and value.shape[-1] == 3:
            value = frames_to_uint8(value)
            if flip:
                value = value[:, ::-1, ::-1].copy()
            schema[key] = Feature.image(max(value.shape[1], 1), max(value.shape[2], 1))
        elif value.ndim in (1, 2) and np.issubdtype(value.dtype, np.number):
            value = value.astype(np.float32).reshape(len(value), -1)
            schema[key] = Feature.vector(max(value.shape[1], 1))
        else:
            continue  # depth maps, segmentation and the like are not observations evta models read
        observations[key] = value
    if not observations:
        raise FormatError(f"{where}: field 'obs' has no camera or state arrays")
    length = next(iter(observations.values())).shape[0]
    if len(actions) == length:
        actions = actions[:-1]
    elif len(actions) != length - 1:
        raise FormatError(f"{where}: field 'actions' has {len(actions)} rows for {length} observations")
    if truncate_at_success and "rewards" in demo:
        rewards = np.asarray(demo["rewards"][()], dtype=np.float64).reshape(-1)
        hits = np.flatnonzero(rewards > 0.5)
        if hits.size:
            stop = min(int(hits[0]) + 1, length - 1)  # reward j is earned by the observation after action j
            observations = {k: v[:stop + 1] for k, v in observations.items()}
            actions = actions[:stop]
    meta: dict[str, Any] = {"source": "robomimic", "file": str(file), "demo_key": name, "flipped": flip}
    if env_args and "env_name" in env_args:
        meta["env_name"] = env_args["env_name"]
    return _episode(where, task=task, observations=observations, success=True, actions=actions, meta=meta,
                    name=f"{file.stem}/{name}", schema=schema)
