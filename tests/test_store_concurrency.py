"""Several processes appending to one store at once, SIGKILLed at random moments: nothing that returned is lost.

Each writer is a fork of the test process that appends small deterministic episodes (tagged with its writer
number as ``policy`` and a sequence number as ``seed``) and, after each append returns, writes one line
``<id> <seq>`` to its own log (one ``write``). The test kills a writer with SIGKILL a random number of
appends after it (re)started, at a random moment within an append, and starts a fresh one on the same store
until every writer slot has logged its quota and at least 20 kills have landed. All writers start together on
a store that does not exist yet.
Then, on disk:

* every logged append is there under its id, reads, verifies its checksum and equals its regeneration;
* no file name is claimed twice, ids are contiguous, every indexed episode reads (nothing partial visible),
  and no (writer, seq) is stored twice;
* a last append cleans up: no temporary or orphaned file is left.
"""

from __future__ import annotations

import os
import random
import signal
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from evta.data.episode import Episode
from evta.data.store import EpisodeStore, open_store

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork (POSIX)")


def make_episode(writer: int, seq: int) -> Episode:
    """2-5 frames of one 6x6 camera and a 2-d state, a pure function of (writer, seq)."""
    rng = np.random.default_rng([writer, seq])
    frames = int(rng.integers(2, 6))
    success = bool(seq % 2)
    return Episode(task=f"writer {writer}", success=success, target=1.0 if success else 0.0,
                   observations={"cam": rng.integers(0, 256, (frames, 6, 6, 3), dtype=np.uint8),
                                 "state": rng.standard_normal((frames, 2)).astype(np.float32)})


def _writer(path: Path, writer: int, first_seq: int, count: int, log: Path) -> None:
    """In the forked child: ``count`` appends, one log line after each returned."""
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    store = EpisodeStore(path)
    for seq in range(first_seq, first_seq + count):
        n = store.append(make_episode(writer, seq), source="concurrency-test", policy=f"writer{writer}", seed=seq)
        os.write(fd, f"{n} {seq}\n".encode())


def _spawn(path: Path, writer: int, first_seq: int, count: int, log: Path) -> int:
    pid = os.fork()
    if pid == 0:  # the child never returns into pytest
        code = 0
        try:
            _writer(path, writer, first_seq, count, log)
        except BaseException:
            traceback.print_exc()
            sys.stderr.flush()
            code = 1
        os._exit(code)
    return pid


def _logged(log: Path) -> list[tuple[int, int]]:
    if not log.exists():
        return []
    text = log.read_text()
    return [(int(a), int(b)) for a, b in (line.split() for line in text.splitlines())]


def run_writers(tmp_path: Path, writers: int, per_writer: int, seed: int, min_kills: int = 20) -> tuple[dict, int]:
    """Run ``writers`` slots to at least ``per_writer`` logged appends each, killing them; returns (logs, kills).

    How many appends a kill costs depends on how fast this process gets scheduled (on a loaded machine a
    writer runs on longer before the signal lands), so a slot that reaches its quota before ``min_kills``
    SIGKILLs have landed in all is given more appends, until they have."""
    rng = random.Random(seed)
    path = tmp_path / "store"
    slots = []
    for w in range(writers):
        log = tmp_path / f"writer{w}.log"
        slots.append({"writer": w, "log": log, "pid": _spawn(path, w, 0, per_writer, log), "next_seq": 0,
                      "quota": per_writer, "started_at": 0, "kill_after": rng.randint(1, 12), "done": False})
    kills = 0
    deadline = time.monotonic() + 120
    while not all(s["done"] for s in slots):
        assert time.monotonic() < deadline, "writers did not finish in 120 s"
        for slot in slots:
            if slot["done"]:
                continue
            pid, status = os.waitpid(slot["pid"], os.WNOHANG)
            logged = _logged(slot["log"])
            if pid:  # ended on its own: it must have finished its quota
                assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0, \
                    f"writer {slot['writer']} failed (status {status}); see its traceback above"
                assert len(logged) == slot["quota"], (slot["writer"], len(logged))
                _done_or_extend(slot, path, logged, kills >= min_kills, per_writer // 4, rng)
                continue
            if len(logged) - slot["started_at"] < slot["kill_after"]:
                continue
            time.sleep(rng.uniform(0.0, 0.012))  # land somewhere inside one of the next appends
            os.kill(slot["pid"], signal.SIGKILL)
            _, status = os.waitpid(slot["pid"], 0)
            logged = _logged(slot["log"])
            if os.WIFSIGNALED(status):
                kills += 1
            elif len(logged) != slot["quota"]:  # ended on its own (just before the signal) short of its quota
                raise AssertionError(f"writer {slot['writer']} failed (status {status})")
            remaining = slot["quota"] - len(logged)
            if remaining == 0:  # finished just before the signal, or killed after its last logged append
                _done_or_extend(slot, path, logged, kills >= min_kills, per_writer // 4, rng)
                continue
            # The append in flight at the kill may have committed without its log line: skip its seq.
            seq = (logged[-1][1] if logged else slot["next_seq"] - 1) + 2
            slot.update(next_seq=seq, started_at=len(logged), kill_after=rng.randint(1, 12),
                        pid=_spawn(path, slot["writer"], seq, remaining, slot["log"]))
        time.sleep(0.002)
    return {s["writer"]: _logged(s["log"]) for s in slots}, kills


def _done_or_extend(slot: dict, path: Path, logged: list[tuple[int, int]], enough_kills: bool, extra: int,
                    rng: random.Random) -> None:
    """A slot that has logged its quota is done once enough kills have landed; until then it gets ``extra``
    more appends, in a fresh writer."""
    if enough_kills:
        slot["done"] = True
        return
    seq = (logged[-1][1] if logged else slot["next_seq"] - 1) + 1
    slot["quota"] += extra
    slot.update(next_seq=seq, started_at=len(logged), kill_after=rng.randint(1, 12),
                pid=_spawn(path, slot["writer"], seq, extra, slot["log"]))


def check_store(path: Path, logs: dict[int, list[tuple[int, int]]]) -> None:
    store = open_store(path)
    records = store.records
    assert [r["id"] for r in records] == list(range(len(records)))
    files = Counter(r["file"] for r in records)
    assert max(files.values()) == 1, f"file names claimed twice: {[f for f, c in files.items() if c > 1]}"
    tags = Counter((r["provenance"]["policy"], r["provenance"]["seed"]) for r in records)
    assert max(tags.values()) == 1, f"episodes stored twice: {[t for t, c in tags.items() if c > 1][:5]}"
    corrupt = []
    for i, record in enumerate(records):  # every indexed episode reads and verifies: nothing partial visible
        try:
            episode = store[i]
        except Exception as exc:  # noqa: BLE001 - counted and reported below
            corrupt.append((i, str(exc)))
            continue
        writer, seq = int(record["provenance"]["policy"][len("writer"):]), record["provenance"]["seed"]
        want = make_episode(writer, seq)
        for key, value in want.observations.items():
            if not np.array_equal(episode.observations[key], value):
                corrupt.append((i, f"{key} differs from writer {writer} seq {seq}"))
    lost = []
    for writer, logged in logs.items():
        for n, seq in logged:
            prov = records[n]["provenance"] if n < len(records) else {}
            if prov.get("policy") != f"writer{writer}" or prov.get("seed") != seq:
                lost.append((writer, seq, n))
    returned = sum(len(v) for v in logs.values())
    assert not corrupt and not lost, f"{returned} returned appends: {len(lost)} lost {lost[:5]}, " \
                                     f"{len(corrupt)} corrupt {corrupt[:5]}"
    assert len(records) >= returned


@pytest.mark.parametrize("writers,per_writer", [(2, 200), (4, 100)])
def test_concurrent_writers_with_sigkills_lose_nothing(tmp_path, writers, per_writer):
    logs, kills = run_writers(tmp_path, writers, per_writer, seed=writers)
    assert all(len(v) >= per_writer for v in logs.values())
    assert kills >= 20, f"only {kills} SIGKILLs landed"
    path = tmp_path / "store"
    check_store(path, logs)
    # the writers really interleaved: the index switches writer many times
    order = [r["provenance"]["policy"] for r in open_store(path).records]
    assert sum(a != b for a, b in zip(order, order[1:])) >= 20
    store = EpisodeStore(path)  # after the last crash, one more append repairs and leaves nothing behind
    n = store.append(make_episode(99, 0), policy="writer99", seed=0)
    episodes = sorted(p.name for p in (path / "episodes").iterdir())
    assert episodes == sorted(r["file"] for r in store.records), "temporary or orphaned files left behind"
    check_store(path, {**logs, 99: [(n, 0)]})


def test_two_store_objects_in_one_process_share_the_lock(tmp_path):
    """Two handles on one store (the same process, separate lock descriptors) interleave without collisions."""
    first, second = EpisodeStore(tmp_path / "s"), EpisodeStore(tmp_path / "s")
    ids = []
    for seq in range(6):
        handle = first if seq % 2 else second
        ids.append((handle.append(make_episode(seq % 2, seq), policy=f"writer{seq % 2}", seed=seq), seq))
    assert [n for n, _ in ids] == list(range(6))
    check_store(tmp_path / "s", {w: [(n, s) for n, s in ids if s % 2 == w] for w in (0, 1)})
