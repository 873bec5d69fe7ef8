"""An append-only, crash-safe, streaming episode store on disk.

Layout of a store directory::

    evta-store.json          format marker {"format": "evta-store", "version": 1}
    index.jsonl              one JSON line per completed episode (the commit record), with the episode's
                             declared observation schema (``schema``, :mod:`evta.data.schema`)
    episodes/000000.npz      one compressed npz per episode (no pickles)
    .evta-store.lock         the writers' lock (empty)

An append writes the npz to a temporary name, fsyncs it, renames it into place, then appends one
line to ``index.jsonl`` and fsyncs that. An episode is visible only once its index line is complete
and its file's checksum matches, so a writer killed at any moment leaves every previously completed
episode readable and no half-written one visible. Before its next append a writer cuts a torn last
index line and removes orphaned files.

Several processes may append to one store at once: each append — re-reading the index if another
writer grew it, repair, claiming the next file name, writing and fsyncing the file, appending and
fsyncing the index line — runs holding an exclusive ``fcntl.flock`` on ``.evta-store.lock``, as does
creating the store. Writers create temporary and not-yet-indexed files only while holding the lock, so
the repair (also under the lock) only ever removes what a killed writer left. The kernel drops a
killed writer's lock. ``flock`` is POSIX (Linux, macOS); on network file systems it is only as good as
their lock support. Readers take no lock: they see an episode once its index line is complete.
"""

from __future__ import annotations

import contextlib
import copy
import fcntl
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Collection, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evta.data.episode import Episode, EpisodeError
from evta.data.schema import ObservationSchema, SchemaError

FORMAT = "evta-store"
VERSION = 1
PROVENANCE_FIELDS = ("source", "policy", "round", "seed", "task", "collection_version", "origin", "layouts")
"""Meta fields every index record carries under ``provenance`` (None where the episode has none; records
written before a field joined lack it). ``origin``: the source episode an imported one was read from;
``layouts``: how a MetaWorld collection drew object/goal layouts (``mt1`` or ``fresh``)."""
LOCK_NAME = ".evta-store.lock"


class StoreError(RuntimeError):
    """A store that cannot be read or written as asked. The message names the file and episode."""


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def store_lock(root: Path) -> Iterator[None]:
    """Hold the exclusive writers' lock of the store at ``root`` (blocks until it is free)."""
    fd = os.open(Path(root) / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the only descriptor releases the lock


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves either the old file or the new one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    _remove_dead_temps(path)


def _remove_dead_temps(path: Path) -> None:
    """Delete temporaries of ``path`` left by writers that were killed mid-write (their pid is gone)."""
    for stale in path.parent.glob(f".{path.name}.tmp-*"):
        try:
            os.kill(int(stale.name.rsplit("-", 1)[1]), 0)
        except ProcessLookupError:
            stale.unlink(missing_ok=True)
        except (ValueError, PermissionError):  # not our naming, or a live process of another user
            continue


def episode_to_bytes(episode: Episode) -> bytes:
    arrays: dict[str, np.ndarray] = {f"obs/{k}": v for k, v in episode.observations.items()}
    if episode.actions is not None:
        arrays["actions"] = episode.actions
    header = {"task": episode.task, "success": episode.success, "target": episode.target,
              "frame_skip": episode.frame_skip, "name": episode.name, "meta": episode.meta,
              "schema": episode.schema.to_dict()}
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def episode_from_bytes(data: bytes, where: str, keys: Collection[str] | None = None) -> Episode:
    """The episode in ``data``; with ``keys``, only those observations are decompressed (the others are
    left out of the returned episode), e.g. the state vector without the camera images."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            header = json.loads(npz["header"].tobytes().decode())
            obs = {k[len("obs/"):]: npz[k] for k in npz.files
                   if k.startswith("obs/") and (keys is None or k[len("obs/"):] in keys)}
            actions = npz["actions"] if "actions" in npz.files else None
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, json.JSONDecodeError) as exc:
        raise StoreError(f"{where}: not a readable evta episode file ({type(exc).__name__}: {exc})") from exc
    try:
        # files written before schemas were recorded have none: every key is inferred from its rank
        schema = ObservationSchema.from_dict(header["schema"], "schema") if header.get("schema") else None
        return Episode(task=header["task"], observations=obs, success=header["success"],
                       target=header["target"], actions=actions, meta=header.get("meta") or {},
                       frame_skip=int(header.get("frame_skip", 1)), name=header.get("name"), schema=schema)
    except (EpisodeError, SchemaError, KeyError) as exc:
        raise StoreError(f"{where}: invalid episode: {exc}") from exc


class EpisodeStore:
    """Append-only episode store. ``len``, indexing and iteration stream one episode at a time."""

    def __init__(self, root: str | os.PathLike, create: bool = True, verify: bool = True):
        self.root = Path(root)
        self.verify = verify
        marker = self.root / "evta-store.json"
        if not marker.exists():
            if not create:
                raise StoreError(f"{self.root}: not an evta episode store (no evta-store.json)")
            self._create(marker)
        try:
            info = json.loads(marker.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise StoreError(f"{marker}: unreadable store marker ({exc})") from exc
        if info.get("format") != FORMAT or info.get("version") != VERSION:
            raise StoreError(f"{marker}: unsupported store format {info!r} (this evta reads "
                             f"{FORMAT} version {VERSION})")
        self._records: list[dict[str, Any]] = []
        self._read_only = False  # True on subsets (see subset)
        self._load_index()

    def _create(self, marker: Path) -> None:
        """Make ``root`` a store, under the writers' lock: writers starting together create it once."""
        self.root.mkdir(parents=True, exist_ok=True)
        self._refuse_foreign_files(marker)  # before the lock file is made: a foreign directory stays untouched
        with store_lock(self.root):
            if marker.exists():  # another writer created it while this one waited
                return
            self._refuse_foreign_files(marker)
            (self.root / "episodes").mkdir(exist_ok=True)
            write_atomic(marker, json.dumps({"format": FORMAT, "version": VERSION}).encode())  # fsyncs root
            _fsync_dir(self.root.parent)

    def _refuse_foreign_files(self, marker: Path) -> None:
        if marker.exists():
            return
        # A creation killed between mkdir and the marker leaves only an empty episodes/: that is ours.
        leftover = [p for p in self.root.iterdir() if not p.name.startswith(".")]
        if any(not (p.name == "episodes" and p.is_dir() and not any(p.iterdir())) for p in leftover):
            raise StoreError(f"{self.root}: directory exists and holds files that are not an evta store; "
                             "refusing to write into it")

    # ------------------------------------------------------------------ index
    @property
    def index_path(self) -> Path:
        return self.root / "index.jsonl"

    def _load_index(self) -> None:
        self._records = []
        self._torn_tail = 0
        self._index_size = 0  # bytes of the index this object has read (or written) so far
        self._repaired = False
        if not self.index_path.exists():
            return
        raw = self.index_path.read_bytes()
        self._index_size = len(raw)
        lines = raw.split(b"\n")
        complete, tail = lines[:-1], lines[-1]
        self._torn_tail = len(tail)  # bytes of a line whose newline never made it to disk
        for number, line in enumerate(complete, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
                record["file"], record["sha256"]  # noqa: B018 - required fields
            except (json.JSONDecodeError, KeyError, TypeError) as exc:
                raise StoreError(f"{self.index_path}: line {number} is corrupted ({exc}); the store index "
                                 "cannot be trusted") from exc
            self._records.append(record)

    def _repair_for_append(self) -> None:
        """Cut a torn index tail and remove files no committed record points to. Runs under the writers'
        lock: no live writer has a temporary or unindexed file then, so everything removed is a dead one's."""
        if self._torn_tail:
            size = self.index_path.stat().st_size
            with open(self.index_path, "r+b") as fh:
                fh.truncate(size - self._torn_tail)
                fh.flush()
                os.fsync(fh.fileno())
            self._index_size -= self._torn_tail
            self._torn_tail = 0
        known = {r["file"] for r in self._records}
        for path in (self.root / "episodes").iterdir():
            if path.name not in known:
                path.unlink()
        self._repaired = True

    def _sync_for_append(self) -> None:
        """Before writing, under the lock: re-read the index only if it changed on disk since this object
        last read or wrote it (another process appended, or a crash tore its tail), and repair once after
        each read. Appending many episodes thus costs one ``stat`` each, not a re-read of the whole index
        (the index only grows, and only a torn tail is ever cut, so an unchanged size is unchanged content)."""
        size = self.index_path.stat().st_size if self.index_path.exists() else 0
        if size != self._index_size:
            self._load_index()
        if not self._repaired:
            self._repair_for_append()

    # ------------------------------------------------------------------ writing
    def append(self, episode: Episode, **provenance: Any) -> int:
        """Store one episode durably; returns its index. Provenance (:data:`PROVENANCE_FIELDS`): source,
        policy, round, seed, task, collection_version, origin, layouts; any other keyword goes to the episode's meta only.
        Safe with other processes appending to the same store (see the module docstring)."""
        self._refuse_if_read_only("appended to")
        with store_lock(self.root):
            return self._append_locked(episode, provenance)

    def _append_locked(self, episode: Episode, provenance: dict[str, Any]) -> int:
        self._sync_for_append()
        number = len(self._records)
        name = f"{number:06d}.npz"
        meta = dict(episode.meta)
        meta.update({k: v for k, v in provenance.items() if v is not None})
        meta.setdefault("task", episode.task)
        meta["episode_id"] = number
        stored = Episode(task=episode.task, observations=episode.observations, success=episode.success,
                         target=episode.target, actions=episode.actions, meta=meta,
                         frame_skip=episode.frame_skip, name=episode.name or f"{self.root.name}/{number}",
                         schema=episode.schema)
        data = episode_to_bytes(stored)
        write_atomic(self.root / "episodes" / name, data)
        record = {"id": number, "file": name, "sha256": hashlib.sha256(data).hexdigest(),
                  "num_frames": stored.num_frames, "task": stored.task, "success": stored.success,
                  "target": stored.target, "frame_skip": stored.frame_skip,
                  "provenance": {k: meta.get(k) for k in PROVENANCE_FIELDS}, "spec": stored.spec(),
                  "schema": stored.schema.to_dict()}
        line = (json.dumps(record) + "\n").encode()
        created = not self.index_path.exists()
        fd = os.open(self.index_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            if os.write(fd, line) != len(line):
                raise StoreError(f"{self.index_path}: short write appending episode {number}")
            os.fsync(fd)
        finally:
            os.close(fd)
        if created:  # the new index's directory entry must reach the disk too
            _fsync_dir(self.root)
        self._records.append(record)
        self._index_size += len(line)
        return number

    def extend(self, episodes, **provenance: Any) -> list[int]:
        return [self.append(ep, **provenance) for ep in episodes]

    # ------------------------------------------------------------------ reading
    def __len__(self) -> int:
        return len(self._records)

    def refresh(self) -> None:
        """Re-read the index (episodes another process appended become visible)."""
        self._refuse_if_read_only("refreshed")
        self._load_index()

    def subset(self, ids: Sequence[int]) -> EpisodeStore:
        """A read-only view of the episodes ``ids`` (in that order): same files and checks, only those index
        records, so it streams like a store wherever one is taken (``train``, ``relabel``)."""
        view = copy.copy(self)
        try:
            view._records = [self._records[i] for i in ids]
        except IndexError:
            raise IndexError(f"{self.root}: subset asks for episodes outside 0..{len(self) - 1}") from None
        view._read_only = True
        return view

    def _refuse_if_read_only(self, action: str) -> None:
        if self._read_only:
            raise StoreError(f"{self.root}: a read-only subset of the store cannot be {action}")

    @property
    def records(self) -> list[dict[str, Any]]:
        """Index records (no frames): id, task, success, target, num_frames, provenance, spec."""
        return list(self._records)

    def record(self, index: int) -> dict[str, Any]:
        """Episode ``index``'s index record (as in :attr:`records`, without copying the whole list)."""
        try:
            return self._records[index]
        except IndexError:
            raise IndexError(f"{self.root}: no episode {index} (the store has {len(self)})") from None

    def schema(self, index: int = 0) -> ObservationSchema:
        """The declared observation schema of episode ``index`` (from the index, no frames read); a record
        written before schemas were recorded gets the one its ``spec`` implies (kinds as inferred then)."""
        record = self.record(index)
        where = f"{self.index_path} (episode {record['id']})"
        try:
            if record.get("schema"):
                return ObservationSchema.from_dict(record["schema"], where)
            return ObservationSchema.from_spec(record["spec"], where)
        except SchemaError as exc:
            raise StoreError(str(exc)) from exc

    def lengths(self) -> np.ndarray:
        return np.array([r["num_frames"] for r in self._records], dtype=np.int64)

    def __getitem__(self, index: int) -> Episode:
        return self.read(index)

    def read(self, index: int, keys: Collection[str] | None = None) -> Episode:
        """Episode ``index``; with ``keys``, only those observations are decoded (the file is still read
        whole and checked against its checksum), so reading the state vector skips the images."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.root}: episode {index} out of range (store holds {len(self)})")
        record = self._records[index]
        if keys is not None:
            missing = sorted(set(keys) - set(record["spec"]))
            if missing or not keys:
                raise KeyError(f"{self.root / 'episodes' / record['file']} (episode {record['id']}): no stored "
                               f"observation {missing or '(none asked for)'}; it stores {sorted(record['spec'])}")
        path = self.root / "episodes" / record["file"]
        where = f"{path} (episode {record['id']})"
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise StoreError(f"{where}: missing or unreadable ({exc})") from exc
        if self.verify and hashlib.sha256(data).hexdigest() != record["sha256"]:
            raise StoreError(f"{where}: checksum mismatch, the file is truncated or corrupted")
        return episode_from_bytes(data, where, keys)

    def __iter__(self) -> Iterator[Episode]:
        for i in range(len(self)):
            yield self[i]

    def select(self, **match: Any) -> list[int]:
        """Indices whose record/provenance matches, e.g. ``select(round=2, task="push")``."""
        out = []
        for i, r in enumerate(self._records):
            fields = {**r.get("provenance", {}), "task": r["task"], "success": r["success"]}
            if all(fields.get(k) == v for k, v in match.items()):
                out.append(i)
        return out


def open_store(path: str | os.PathLike) -> EpisodeStore:
    """Open an existing store for reading (never creates one)."""
    return EpisodeStore(path, create=False)


def copy_with_targets(src: EpisodeStore, dst: str | os.PathLike, targets: dict[int, float]) -> EpisodeStore:
    """Write a new store with the same episodes and per-episode targets replaced (others unchanged)."""
    out = EpisodeStore(dst)
    for i in range(len(out), len(src)):
        ep = src[i]
        prov = src.record(i).get("provenance", {})
        if i in targets:
            ep = ep.with_target(targets[i])
        out.append(ep, **{k: v for k, v in prov.items() if k != "task"})
    return out
