"""Offline rewards: relabel every episode of a store with ``r = p̂ − 1`` (anchored at success).

``evta relabel --model DIR --store STORE --out rewards.jsonl``

Output format (JSONL, one JSON object per line, readable without evta):

* line 1, the header: ``{"format": "evta-rewards", "version": 1, "store": ..., "model": ...,
  "protocol": {"window", "stride", "observation_keys"}, "reward": "p - 1"}``
* then one line per episode, in store order: ``{"id", "task", "success", "num_steps",
  "success_probability": [T+1 floats, p̂ at every observation], "reward": [T floats, step rewards]}``

Streaming: one episode is read, scored and written at a time (``store[i]`` reads one file). Crash-safe
and resumable: every line is appended and fsynced; a rerun with the same model and store cuts a torn
last line, skips the episodes already written and continues, so killing it loses at most one episode's
work. A different model or store for an existing file is refused (``overwrite=True`` starts afresh).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import opt, required, same_as
from evta.data.episode import Episode
from evta.data.store import EpisodeStore, open_store
from evta.eval.score import ScoreConfig

FORMAT = "evta-rewards"
VERSION = 1

RewardFn = Callable[[Episode], tuple[np.ndarray | None, np.ndarray]]


def _read_lines(path: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]], int]:
    """Header, complete episode lines, and the byte length of the complete part of the file."""
    data = path.read_bytes()
    header, rows, good = None, [], 0
    pos = 0
    while pos < len(data):
        end = data.find(b"\n", pos)
        if end < 0:
            break  # torn last line (no newline): not committed
        try:
            obj = json.loads(data[pos:end])
        except json.JSONDecodeError:
            break
        if header is None:
            header = obj
        else:
            rows.append(obj)
        pos = good = end + 1
    return header, rows, good


def _append(fd: int, obj: dict[str, Any]) -> None:
    os.write(fd, (json.dumps(obj) + "\n").encode())
    os.fsync(fd)


def relabel_with(store: EpisodeStore | str | os.PathLike, out_path: str | os.PathLike, reward_fn: RewardFn,
                 header: dict[str, Any], overwrite: bool = False, progress: bool = False) -> Path:
    """Write ``reward_fn(episode) -> (p̂ or None, rewards)`` for every episode, streaming and resumable."""
    store = open_store(store) if not isinstance(store, EpisodeStore) else store
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": FORMAT, "version": VERSION, "store": str(Path(store.root).resolve()), **header}
    done: set[int] = set()
    if out.exists() and not overwrite:
        old, rows, good = _read_lines(out)
        if old is not None:
            if old.get("format") != FORMAT:
                raise ValueError(f"{out}: exists and is not an evta rewards file (pass overwrite to replace it)")
            mismatch = {k: (old.get(k), v) for k, v in header.items() if old.get(k) != v}
            if mismatch:
                raise ValueError(f"{out}: written for another run ({mismatch}); pass overwrite or another --out")
            with open(out, "r+b") as fh:  # drop a torn last line before appending
                fh.truncate(good)
            done = {int(r["id"]) for r in rows}
        else:
            out.unlink()
    elif out.exists():
        out.unlink()
    fd = os.open(out, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        if os.fstat(fd).st_size == 0:
            _append(fd, header)
        records = store.records
        todo = [i for i in range(len(store)) if int(records[i]["id"]) not in done]
        iterator = todo
        if progress:
            from evta.progress import progress_bar
            iterator = progress_bar(todo, desc="relabel", unit="ep")
        for i in iterator:
            episode = store[i]
            p, rewards = reward_fn(episode)
            _append(fd, {"id": int(records[i]["id"]), "task": episode.task, "success": episode.success,
                         "num_steps": int(len(rewards)),
                         "success_probability": None if p is None else [round(float(x), 7) for x in p],
                         "reward": [round(float(x), 7) for x in rewards]})
    finally:
        os.close(fd)
    return out


def relabel(model: Any, store: EpisodeStore | str | os.PathLike, out_path: str | os.PathLike,
            batch_size: int = 256, overwrite: bool = False, model_name: str | None = None,
            progress: bool = False) -> Path:
    """Per-step rewards ``p̂ − 1`` of ``model`` for every episode of ``store``, written to ``out_path``."""
    from evta.rl.reward import episode_rewards

    header = {"model": model_name or type(model).__name__,
              "protocol": {"window": int(model.window), "stride": int(model.stride),
                           "observation_keys": list(model.observation_keys)},
              "reward": "p - 1"}
    return relabel_with(store, out_path, lambda ep: episode_rewards(model, ep, batch_size), header,
                        overwrite=overwrite, progress=progress)


def read_rewards(path: str | os.PathLike) -> Iterator[dict[str, Any]]:
    """Episode lines of a rewards file (lists as numpy arrays), one at a time; the header is skipped."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no rewards file")
    with open(path, "rb") as fh:
        first = fh.readline()
        try:
            head = json.loads(first)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: line 1 is not a JSON header") from exc
        if head.get("format") != FORMAT:
            raise ValueError(f"{path}: not an evta rewards file (format {head.get('format')!r})")
        for number, line in enumerate(fh, start=2):
            if not line.endswith(b"\n"):
                return  # a torn last line from a killed writer
            row = json.loads(line)
            row["reward"] = np.asarray(row["reward"], np.float32)
            if row.get("success_probability") is not None:
                row["success_probability"] = np.asarray(row["success_probability"], np.float32)
            if len(row["reward"]) != row["num_steps"]:
                raise ValueError(f"{path}: line {number} (episode {row.get('id')}): field 'reward' has "
                                 f"{len(row['reward'])} values, num_steps says {row['num_steps']}")
            yield row


def load_rewards(path: str | os.PathLike) -> dict[int, np.ndarray]:
    """``{episode id: step rewards [T]}``."""
    return {int(r["id"]): r["reward"] for r in read_rewards(path)}


# ---------------------------------------------------------------------- CLI
@dataclasses.dataclass
class RelabelConfig:
    """Every option of ``evta relabel``."""

    model: str = same_as(ScoreConfig, "model", help="reward model directory written by save_pretrained / evta "
                                                    "train / evta train-dist (either backbone)")
    store: str = required("episode store to relabel")
    out: str = required("rewards file to write (JSONL, resumable)")
    batch_size: int = opt(256, "windows per scoring batch")
    overwrite: bool = opt(False, "start afresh instead of resuming")
