"""Crash safety: writers SIGKILLed at random moments never lose a committed episode or break a checkpoint.

A "zygote" process imports numpy, torch and evta once and forks one writer per round, so each of the
~110 kills costs milliseconds instead of a fresh interpreter start. A writer prints ``done <n>`` to
stdout (one ``write`` per line, after the append or save returned); the test kills it with SIGKILL after
a random delay, then checks on disk that:

* store: every episode whose append returned is readable and equal to its regeneration from its seed,
  no partial episode is visible (every indexed episode reads and verifies), ids are contiguous, and the
  next writer appends after the crash;
* ``RewardModel.save_pretrained`` and ``training.save_checkpoint``: the directory / file always loads
  and equals one complete saved version, never older than the last save that returned.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from evta.data.episode import Episode  # noqa: E402
from evta.data.store import EpisodeStore, StoreError, open_store  # noqa: E402

TASK = "crash test"
STORE_KILLS = 50
CHECKPOINT_KILLS = 30


# ---------------------------------------------------------------------------------------------- shared
def make_episode(seed: int) -> Episode:
    """Small deterministic episode: one 8x8 camera, a 3-d state, actions; 2-6 observations."""
    rng = np.random.default_rng(seed)
    frames = int(rng.integers(2, 7))
    success = bool(seed % 3 == 0)
    return Episode(task=f"{TASK} {seed % 4}",
                   observations={"cam": rng.integers(0, 256, (frames, 8, 8, 3), dtype=np.uint8),
                                 "state": rng.standard_normal((frames, 3)).astype(np.float32)},
                   success=success, target=1.0 if success else float(rng.uniform(0.0, 0.9)),
                   actions=rng.standard_normal((frames - 1, 2)).astype(np.float32))


def model_config():
    from evta.models.reward_model import ModelConfig

    return ModelConfig(obs_spec={"state": {"kind": "vector", "shape": [3]}}, window=3, stride=1,
                       text_encoder="hash", d_model=16, n_layers=1, n_heads=2)


def versioned_weights(model, version: int) -> None:
    """Overwrite every parameter with values that identify ``version``."""
    gen = torch.Generator().manual_seed(version)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=gen))


def reference_state(version: int) -> dict:
    from evta.models.reward_model import RewardModel

    torch.manual_seed(0)
    model = RewardModel(model_config())
    versioned_weights(model, version)
    return model.state_dict()


# Runs inside the forked writer. Everything it needs comes from this module (imported by the zygote).
def writer_store(path: str, first_seed: int) -> None:
    store = EpisodeStore(path)
    os.write(1, b"ready\n")
    seed = first_seed
    while True:
        n = store.append(make_episode(seed), source="crash-test", seed=seed)
        os.write(1, f"done {n} {seed}\n".encode())
        seed += 1


def writer_model(path: str, first_version: int) -> None:
    from evta.models.reward_model import RewardModel

    torch.manual_seed(0)
    model = RewardModel(model_config())
    os.write(1, b"ready\n")
    version = first_version
    while True:
        versioned_weights(model, version)
        model.save_pretrained(path)
        os.write(1, f"done {version}\n".encode())
        version += 1


def _train_objects():
    from evta.models.reward_model import RewardModel
    from evta.training.config import TrainConfig

    cfg = TrainConfig(method="td", window=3, stride=1, text_encoder="hash", d_model=16, n_layers=1,
                      progress_bar=False)
    torch.manual_seed(0)
    model = RewardModel(model_config())
    target = model.make_target()
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    return cfg, model, target, optimizer


def writer_checkpoint(path: str, first_version: int) -> None:
    from evta.training.checkpoint import save_checkpoint

    cfg, model, target, optimizer = _train_objects()
    for p in model.parameters():  # give AdamW a state (exp_avg, exp_avg_sq, step) to save
        p.grad = torch.ones_like(p)
    optimizer.step()
    os.write(1, b"ready\n")
    version = first_version
    while True:
        versioned_weights(model, version)
        progress = {"step": version, "epoch": 0, "batch_in_epoch": version, "best_score": None,
                    "best_epoch": None, "history": []}
        save_checkpoint(Path(path), model, target, optimizer, None, progress, cfg)
        os.write(1, f"done {version}\n".encode())
        version += 1


ZYGOTE = textwrap.dedent("""
    import os, sys
    sys.path.insert(0, {tests!r})
    import numpy, torch, safetensors.torch, evta.data.store, evta.training.trainer, evta.models.reward_model  # noqa
    import test_crash_safety as t
    torch.set_num_threads(1)
    t._train_objects()  # the first optimizer pulls in torch._dynamo (seconds): pay it once, before forking
    for line in sys.stdin:
        cmd, *args = line.split()
        if cmd == "fork":
            kind, path, first = args
            pid = os.fork()
            if pid == 0:
                try:
                    getattr(t, "writer_" + kind)(path, int(first))
                finally:
                    os._exit(3)
            os.write(1, f"pid {{pid}}\\n".encode())
        elif cmd == "reap":
            _, status = os.waitpid(int(args[0]), 0)
            os.write(1, f"reaped {{status}}\\n".encode())
""")


class Zygote:
    def __init__(self, tmp: Path):
        script = tmp / "zygote.py"
        script.write_text(ZYGOTE.format(tests=str(Path(__file__).parent)))
        self.proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, bufsize=1)

    def _line(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            raise AssertionError(f"zygote died (exit {self.proc.poll()})")
        return line.strip()

    def round(self, kind: str, path: Path, first: int, rng: random.Random, max_delay: float) -> list[str]:
        """Fork a writer, SIGKILL it after a random delay; return every line it printed."""
        self.proc.stdin.write(f"fork {kind} {path} {first}\n")
        lines = []
        pid = None
        while pid is None:
            line = self._line()
            if line.startswith("pid "):
                pid = int(line.split()[1])
            else:
                lines.append(line)
        while "ready" not in lines:
            lines.append(self._line())
        time.sleep(rng.uniform(0.0, max_delay))
        os.kill(pid, signal.SIGKILL)
        self.proc.stdin.write(f"reap {pid}\n")
        while True:
            line = self._line()
            if line.startswith("reaped "):
                status = int(line.split()[1])
                assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, \
                    f"writer ended on its own (status {status}): {lines[-3:]}"
                return lines
            lines.append(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def zygote(tmp_path_factory):
    z = Zygote(tmp_path_factory.mktemp("zygote"))
    yield z
    z.close()


def _done(lines: list[str]) -> list[list[int]]:
    return [[int(x) for x in line.split()[1:]] for line in lines if line.startswith("done ")]


def assert_episode_equal(got: Episode, want: Episode, where: str) -> None:
    assert got.task == want.task and got.success == want.success and got.target == want.target, where
    assert sorted(got.observations) == sorted(want.observations), where
    for k, v in want.observations.items():
        assert got.observations[k].dtype == v.dtype and np.array_equal(got.observations[k], v), f"{where}: {k}"
    assert np.array_equal(got.actions, want.actions), where


# ---------------------------------------------------------------------------------------------- store
def test_store_survives_sigkill_during_appends(zygote, tmp_path):
    rng = random.Random(1234)
    path = tmp_path / "store"
    committed: dict[int, int] = {}  # id -> seed, for every append that returned
    appended_total = 0
    for kill in range(STORE_KILLS):
        done = _done(zygote.round("store", path, 10_000 * (kill + 1), rng, max_delay=0.15))
        for n, seed in done:
            committed[n] = seed
        appended_total += len(done)

        store = open_store(path)
        n = len(store)
        # Every returned append is there; at most the one append in flight when killed became visible too.
        assert max(committed, default=-1) < n <= len(committed) + 1, (kill, n, len(committed))
        assert [r["id"] for r in store.records] == list(range(n))
        for i in range(n):  # nothing partial is visible: every indexed episode reads, verifies, and is intact
            seed = store.records[i]["provenance"]["seed"]
            if i in committed:
                assert committed[i] == seed
            else:
                committed[i] = seed  # committed before the kill, print lost: must survive from now on
            assert_episode_equal(store[i], make_episode(seed), f"kill {kill}, episode {i}")
    # Sanity, not timing: kills must land among appends (a starved machine gives fewer per round).
    assert appended_total >= 10, "the writers were killed before appending anything: raise max_delay"

    store = EpisodeStore(path)  # after the last crash, an in-process append works and cleans up
    n = store.append(make_episode(7), seed=7)
    assert n == len(committed)
    files = sorted(p.name for p in (path / "episodes").iterdir())
    assert files == sorted(r["file"] for r in store.records), "orphaned or temporary files were left behind"
    assert_episode_equal(open_store(path)[n], make_episode(7), "after crashes")


def test_store_repairs_torn_tail_and_orphans(tmp_path):
    """What a power loss can leave (SIGKILL cannot tear one write): a torn index line, an orphan, a temp."""
    path = tmp_path / "store"
    store = EpisodeStore(path)
    for seed in range(3):
        store.append(make_episode(seed), seed=seed)
    before = (path / "index.jsonl").read_bytes()
    with open(path / "index.jsonl", "ab") as fh:
        fh.write(b'{"id": 3, "file": "000003.npz", "sha')
    (path / "episodes" / "000003.npz").write_bytes(b"half an episode")
    (path / "episodes" / ".000004.npz.tmp-999").write_bytes(b"temp")

    reader = open_store(path)
    assert len(reader) == 3
    for i in range(3):
        assert_episode_equal(reader[i], make_episode(i), f"episode {i}")
    assert (path / "index.jsonl").read_bytes().startswith(before)  # reading never repairs (never writes)

    writer = EpisodeStore(path)
    assert writer.append(make_episode(10), seed=10) == 3
    assert (path / "index.jsonl").read_bytes().startswith(before)
    assert sorted(p.name for p in (path / "episodes").iterdir()) == [f"{i:06d}.npz" for i in range(4)]
    assert_episode_equal(open_store(path)[3], make_episode(10), "episode after repair")


def test_store_append_rereads_the_index_only_when_it_changed(tmp_path, monkeypatch):
    """Appending many episodes does not re-read the index each time, yet two writers on one store still
    see each other's episodes (ids stay contiguous, nothing is overwritten)."""
    path = tmp_path / "store"
    first, second = EpisodeStore(path), EpisodeStore(path)
    reads = []
    original = EpisodeStore._load_index
    monkeypatch.setattr(EpisodeStore, "_load_index", lambda self: (reads.append(self), original(self))[1])
    assert first.extend([make_episode(s) for s in range(4)]) == [0, 1, 2, 3]
    assert reads == []  # the index only grew by first's own writes
    assert second.append(make_episode(4)) == 4  # second re-reads: the index changed under it
    assert first.append(make_episode(5)) == 5  # and so does first
    assert reads == [second, first]
    reader = open_store(path)
    assert [r["id"] for r in reader.records] == list(range(6))
    for i in range(6):
        assert_episode_equal(reader[i], make_episode(i), f"episode {i}")


def test_store_subset_is_a_read_only_view(tmp_path):
    store = EpisodeStore(tmp_path / "store")
    store.extend([make_episode(s) for s in range(4)])
    view = store.subset([3, 1])
    assert len(view) == 2 and [r["id"] for r in view.records] == [3, 1]
    assert view.record(0) == view.records[0] and view.record(1)["id"] == 1 and store.record(2) == store.records[2]
    with pytest.raises(IndexError, match="no episode 2 .the store has 2"):
        view.record(2)
    assert_episode_equal(view[0], make_episode(3), "view episode 0")
    with pytest.raises(StoreError, match="read-only subset"):
        view.append(make_episode(9))
    with pytest.raises(IndexError, match="outside 0..3"):
        store.subset([4])
    assert len(open_store(tmp_path / "store")) == 4 and len(store) == 4


def test_store_creation_killed_before_marker(tmp_path):
    """A writer killed between creating ``episodes/`` and writing the marker leaves a directory that must
    still become a store (not 'holds files that are not an evta store')."""
    path = tmp_path / "store"
    (path / "episodes").mkdir(parents=True)
    (path / ".evta-store.json.tmp-123").write_bytes(b'{"form')
    store = EpisodeStore(path)
    assert store.append(make_episode(1), seed=1) == 0
    assert len(open_store(path)) == 1


# ---------------------------------------------------------------------------------------------- checkpoints
def _temp_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if ".tmp-" in p.name)


def _check_version(state: dict, last_done: int, where: str) -> int:
    """The loaded weights are a complete version, the last returned save or the one in flight."""
    for version in (last_done + 1, last_done):
        ref = reference_state(version)
        if all(torch.equal(state[k], ref[k]) for k in ref):
            return version
    raise AssertionError(f"{where}: loaded weights are neither version {last_done} nor {last_done + 1}")


def test_save_pretrained_survives_sigkill(zygote, tmp_path):
    import json

    from evta.models.reward_model import RewardModel

    rng = random.Random(99)
    path = tmp_path / "model"
    first = RewardModel(model_config())
    versioned_weights(first, 0)
    first.save_pretrained(path)
    last_done, saves = 0, 0
    for kill in range(CHECKPOINT_KILLS):
        done = _done(zygote.round("model", path, last_done + 1, rng, max_delay=0.2))
        saves += len(done)
        if done:
            last_done = done[-1][0]
        loaded = RewardModel.from_pretrained(path)
        last_done = _check_version(loaded.state_dict(), last_done, f"kill {kill}")
        json.loads((path / "config.json").read_text())  # the readable copy is never torn either
    assert saves >= 10, "writers were killed before saving anything: raise max_delay"
    first.save_pretrained(path)  # the next good save clears what killed saves left behind
    assert _temp_files(path) == []


def test_save_checkpoint_survives_sigkill(zygote, tmp_path):
    from evta.training.checkpoint import load_checkpoint, save_checkpoint

    rng = random.Random(7)
    path = tmp_path / "checkpoint.safetensors"
    cfg, model, target, optimizer = _train_objects()
    versioned_weights(model, 0)
    save_checkpoint(path, model, target, optimizer, None, {"step": 0, "epoch": 0, "batch_in_epoch": 0,
                                                            "best_score": None, "best_epoch": None,
                                                            "history": []}, cfg)
    last_done, saves = 0, 0
    for kill in range(CHECKPOINT_KILLS):
        done = _done(zygote.round("checkpoint", path, last_done + 1, rng, max_delay=0.2))
        saves += len(done)
        if done:
            last_done = done[-1][0]
        cfg, model, target, optimizer = _train_objects()
        progress, best = load_checkpoint(path, model, target, optimizer, cfg)
        version = _check_version(model.state_dict(), last_done, f"kill {kill}")
        assert progress["step"] == version and progress["batch_in_epoch"] == version
        if version > 0:
            assert optimizer.state_dict()["state"], "optimizer state missing from a complete checkpoint"
        last_done = version
    assert saves >= 10, "writers were killed before saving anything: raise max_delay"
    save_checkpoint(path, model, target, optimizer, None, progress, cfg)
    assert _temp_files(tmp_path) == []
