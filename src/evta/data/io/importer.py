""":func:`import_dataset` (``evta import``): read a LeRobot dataset or HDF5 rollouts/demos and append them to an
episode store.

Importing is idempotent: each episode records its ``origin`` (format, resolved file or dataset root, and the
episode's key there) in its provenance, and an episode whose origin the store already holds is skipped with
a message, so importing a dataset twice adds each episode once. LeRobot episodes also record the dataset's
identity in their metadata: ``dataset`` (its resolved root) and ``dataset_info_sha256`` (the sha256 of its
``meta/info.json``); re-importing a dataset whose ``info.json`` changed since says so.

An import is all or nothing: episodes are first written to a staging store beside ``--out``
(``.<name>.import-<pid>``), and only once every episode has been read does that store become ``--out`` (a
rename, when ``--out`` does not exist yet) or get appended to it. A failed import leaves ``--out`` as it was
(no store is created, no episode added) and removes the staging store.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from evta.config import opt, required, same_as
from evta.data.collect import CollectConfig
from evta.data.episode import Episode
from evta.data.io import parse_key_map

FORMATS = ("lerobot", "hdf5", "robomimic")
STORE_MARKER = "evta-store.json"


@dataclasses.dataclass
class ImportConfig:
    """Every option of ``evta import``."""

    src: str = required("dataset root (LeRobot), or an .hdf5 file / a directory of them", positional=True)
    format: str = required("lerobot: LeRobot v2.1/v3.0; hdf5: the paper's traj_<i> rollouts; robomimic: "
                           "LIBERO/robomimic data/demo_<i> demonstrations (all successes)", choices=list(FORMATS))
    out: str = required("episode store to append to (created if absent)")
    success_field: str | None = opt(None, "lerobot: per-frame column or episode-metadata field holding the outcome "
                                          "(default: evta/success, next.success, success, is_success, "
                                          "episode_success)")
    assume_success: bool = opt(False, "lerobot: every episode is a success (demonstration datasets)")
    camera_map: list[str] = opt([], "rename observation keys, e.g. top=corner main=corner agentview_rgb=main",
                                metavar="SRC=DST")
    keys: list[str] | None = opt(None, "import only these evta observation keys (default: all)")
    truncate: bool = opt(True, "end each episode at its first success, as the protocol does (--no-truncate: keep "
                               "the frames after it)")
    flip: str = opt("auto", "robomimic: rotate images 180 degrees (auto: yes for LIBERO files)",
                    choices=["auto", "yes", "no"])
    task: str | None = opt(None, "robomimic: task string overriding the file's instruction")
    limit: int | None = opt(None, "stop after adding this many episodes")
    round: int | None = same_as(CollectConfig, "round")


@dataclasses.dataclass
class ImportSummary:
    """What :func:`import_dataset` did."""

    added: int  # episodes appended to the store
    successes: int  # of them, successes
    skipped: int  # episodes whose origin the store already held
    total: int  # episodes the store holds now (0: no store, the source was empty)
    note: str | None = None  # e.g. that a LeRobot dataset's info.json changed since its first import


def episodes_from(cfg: ImportConfig) -> Iterator[Episode]:
    camera_map = parse_key_map(cfg.camera_map)
    truncate = cfg.truncate
    if cfg.format == "lerobot":
        from evta.data.io.lerobot import read_lerobot
        return read_lerobot(cfg.src, success_field=cfg.success_field, assume_success=cfg.assume_success,
                            camera_map=camera_map, truncate_at_success=truncate, keys=cfg.keys)
    if cfg.format == "hdf5":
        from evta.data.io.hdf5 import read_paper_hdf5
        return read_paper_hdf5(cfg.src, camera_map=camera_map, keys=cfg.keys)
    from evta.data.io.hdf5 import read_robomimic
    flip = {"auto": "auto", "yes": True, "no": False}[cfg.flip]
    return read_robomimic(cfg.src, camera_map=camera_map, flip=flip, task=cfg.task, keys=cfg.keys,
                          truncate_at_success=truncate)


def origin(cfg: ImportConfig, episode: Episode) -> str:
    """Where an imported episode came from: ``<format>:<file or dataset root>#<episode key>``."""
    meta = episode.meta
    if cfg.format == "lerobot":
        return f"lerobot:{Path(cfg.src).resolve()}#episode_{int(meta['episode_index'])}"
    key = meta.get("traj_key") if cfg.format == "hdf5" else meta.get("demo_key")
    return f"{cfg.format}:{Path(meta['file']).resolve()}#{key}"


def _origins(store: Any) -> dict[str, int]:
    """origin -> index of the stored episode that has it."""
    out: dict[str, int] = {}
    for i, record in enumerate(store.records if store is not None else []):
        key = (record.get("provenance") or {}).get("origin")
        if key is not None:
            out.setdefault(key, i)
    return out


def _remove_dead_staging(out: Path) -> None:
    """Remove staging stores beside ``out`` left by imports that were killed (their process is gone)."""
    if not out.parent.is_dir():
        return
    for path in out.parent.glob(f".{out.name}.import-*"):
        try:
            os.kill(int(path.name.rsplit("-", 1)[1]), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except (ValueError, PermissionError):  # not our naming, or a live process of another user
            continue


def _changed_dataset_note(cfg: ImportConfig, target: Any, index: int, episode: Episode) -> str | None:
    """A note when a skipped LeRobot episode was imported from a different ``info.json`` than today's."""
    if cfg.format != "lerobot":
        return None
    try:
        before = target[index].meta.get("dataset_info_sha256")
    except Exception:  # noqa: BLE001 - a note only; the skip itself stands
        return None
    now = episode.meta.get("dataset_info_sha256")
    if before and now and before != now:
        return (f"note: {Path(cfg.src) / 'meta' / 'info.json'} changed since its episodes were first imported "
                f"(sha256 {before[:12]}… then, {now[:12]}… now); the episodes already in {cfg.out} were kept as "
                "they were and only new episode indices were added. To import the changed dataset afresh, "
                "import it into a new store")
    return None


def _merge(stage: Any, target: Any) -> tuple[int, int]:
    """Append the staged episodes to ``target`` (skipping origins it gained meanwhile): (added, skipped)."""
    target.refresh()
    have = set(_origins(target))
    added = skipped = 0
    for i, record in enumerate(stage.records):
        provenance = dict(record.get("provenance") or {})
        if provenance.get("origin") in have:
            skipped += 1
            continue
        target.append(stage[i], **{k: v for k, v in provenance.items() if k != "task" and v is not None})
        added += 1
    return added, skipped


def import_dataset(cfg: ImportConfig) -> ImportSummary:
    """Append the episodes of ``cfg.src`` that ``cfg.out`` does not hold yet, all or nothing (module docstring)."""
    from evta.data.store import EpisodeStore, StoreError

    out = Path(cfg.out).resolve()
    target = None
    if (out / STORE_MARKER).exists():
        target = EpisodeStore(out, create=False)
    elif out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise StoreError(f"{out}: exists and is not an evta episode store (no {STORE_MARKER}); refusing to "
                         "import into it")
    seen = _origins(target)
    episodes = iter(episodes_from(cfg))
    first = next(episodes, None)  # read before anything is written: a source that fails at once leaves nothing
    if first is None:
        return ImportSummary(added=0, successes=0, skipped=0, total=len(target) if target is not None else 0)
    _remove_dead_staging(out)
    missing_parents = []  # directories above --out that this import creates, deepest first
    parent = out.parent
    while not parent.exists():
        missing_parents.append(parent)
        parent = parent.parent
    staging = out.with_name(f".{out.name}.import-{os.getpid()}")
    added = successes = skipped = 0
    note = None
    try:
        if staging.exists():
            shutil.rmtree(staging)
        stage = EpisodeStore(staging)
        staged: set[str] = set()
        for episode in itertools.chain([first], episodes):
            key = origin(cfg, episode)
            if key in seen or key in staged:
                if key in seen and note is None and not skipped:
                    note = _changed_dataset_note(cfg, target, seen[key], episode)
                skipped += 1
                continue
            stage.append(episode, source=f"import:{cfg.format}", round=cfg.round, origin=key)
            staged.add(key)
            added += 1
            successes += episode.success
            if cfg.limit is not None and added >= cfg.limit:
                break
        # Every episode has been read: now, and only now, --out changes.
        if added and target is None:
            try:
                os.replace(staging, out)  # a new store appears whole (an empty --out directory is replaced)
            except OSError:
                if not (out / STORE_MARKER).exists():
                    raise
                target = EpisodeStore(out, create=False)  # another import created it meanwhile
        if added and target is not None:
            added, raced = _merge(stage, target)
            skipped += raced
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        _remove_empty(missing_parents)
        raise
    shutil.rmtree(staging, ignore_errors=True)
    if not (out / STORE_MARKER).exists():
        _remove_empty(missing_parents)
    total = len(EpisodeStore(out, create=False)) if (out / STORE_MARKER).exists() else 0
    return ImportSummary(added=added, successes=successes, skipped=skipped, total=total, note=note)


def _remove_empty(directories: list[Path]) -> None:
    """Remove these directories (deepest first) while they are empty."""
    for path in directories:
        try:
            path.rmdir()
        except OSError:
            break
