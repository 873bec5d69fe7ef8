"""Exact resume: a training run stopped or SIGKILLed mid-epoch and resumed ends with bit-identical weights.

Deterministic CPU settings (one thread, ``torch.use_deterministic_algorithms``) make an uninterrupted run
reproducible to the bit, so any state a checkpoint forgets (optimizer moments, EMA target, data position,
RNG, normalisers, best weights) shows up as a difference.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from evta.data.episode import Episode  # noqa: E402
from evta.envs.synthetic import make_dataset  # noqa: E402
from evta.models.base import CheckpointError  # noqa: E402
from evta.training.config import TrainConfig  # noqa: E402
from evta.training.trainer import train  # noqa: E402


@pytest.fixture(autouse=True)
def deterministic():
    threads, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(det)
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def walks() -> list[Episode]:
    return make_dataset(12, seed=3, max_steps=24)[0]


@pytest.fixture(scope="module")
def image_episodes() -> list[Episode]:
    rng = np.random.default_rng(0)
    out = []
    for i in range(6):
        frames = 7 + i % 3
        success = i % 2 == 0
        out.append(Episode(task="tiny image task" if i < 3 else "another image task",
                           observations={"left": rng.integers(0, 256, (frames, 16, 16, 3), dtype=np.uint8),
                                         "right": rng.integers(0, 256, (frames, 16, 16, 3), dtype=np.uint8),
                                         "state": rng.standard_normal((frames, 3)).astype(np.float32)},
                           success=success, target=1.0 if success else 0.3, name=f"img{i}"))
    return out


def config(out: Path | None, **over) -> TrainConfig:
    base = dict(method="td", window=3, stride=2, epochs=2, batch_size=8, chunk=4, lr=1e-3, text_encoder="hash",
                d_model=32, n_layers=1, checkpoint_every=3, ema_every=2, progress_bar=False, seed=0,
                anchor_every=0,  # every stored frame, in chunks: epochs of several steps to stop inside
                obs_set="privileged",  # the walks' state (with its time feature) and the images' state vector
                out_dir=str(out) if out else None)
    base.update(over)
    return TrainConfig(**base)


def state_of(model) -> dict:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def assert_identical(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"weights differ after resume: {different[:5]}"


def checkpoint_progress(out: Path) -> dict:
    import json

    from safetensors import safe_open

    with safe_open(str(out / "checkpoint.safetensors"), framework="pt") as fh:
        return json.loads(fh.metadata()["evta-train"])["progress"]


def run_interrupted(episodes, out: Path, stops: list[int], **over):
    """Stop at each of ``stops`` (total optimizer steps), then run to the end, all in one out_dir."""
    for stop in stops:
        train(episodes, config(out, max_steps=stop, **over))
        progress = checkpoint_progress(out)
        assert progress["step"] <= stop and not (out / "model").exists()
    return train(episodes, config(out, **over))


@pytest.mark.parametrize("method", ["td", "mc", "progress"])
def test_resume_mid_epoch_is_bit_identical(walks, tmp_path, method):
    over = {"method": method, "include_failures": method == "progress"}  # few walks succeed
    full = train(walks, config(tmp_path / "full", **over))
    # 7 and 17 are not multiples of checkpoint_every: the resumed run redoes the steps after the last
    # checkpoint, so the replay itself must be exact too.
    resumed = run_interrupted(walks, tmp_path / "resumed", [7, 17], **over)
    progress = checkpoint_progress(tmp_path / "resumed")
    assert progress["epoch"] == 2 and progress["step"] == full.training_log["step"]
    assert_identical(state_of(full), state_of(resumed))
    assert (tmp_path / "full/model/model.safetensors").read_bytes() == \
        (tmp_path / "resumed/model/model.safetensors").read_bytes()


def test_resume_mid_epoch_checkpoint_is_mid_epoch(walks, tmp_path):
    train(walks, config(tmp_path, max_steps=7))  # a pause writes its checkpoint where it stopped
    progress = checkpoint_progress(tmp_path)
    assert progress == {**progress, "step": 7, "epoch": 0, "batch_in_epoch": 7}


def test_resume_with_validation_and_best_weights(walks, tmp_path):
    over = dict(val_fraction=0.25, epochs=3)
    full = train(walks, config(tmp_path / "full", **over))
    resumed = run_interrupted(walks, tmp_path / "resumed", [4, 20], **over)
    assert full.training_log["best_epoch"] == resumed.training_log["best_epoch"]
    assert full.training_log["history"] == resumed.training_log["history"]
    assert_identical(state_of(full), state_of(resumed))


def test_resume_image_conv_path_is_bit_identical(image_episodes, tmp_path):
    over = dict(checkpoint_every=2, batch_size=4, chunk=2)
    full = train(image_episodes, config(tmp_path / "full", **over))
    assert full.conv is not None
    resumed = run_interrupted(image_episodes, tmp_path / "resumed", [5], **over)
    assert_identical(state_of(full), state_of(resumed))


KILLED_TRAINER = textwrap.dedent("""
    import os, sys
    import torch
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    import evta.training.trainer as training
    from evta.envs.synthetic import make_dataset
    sys.path.insert(0, {tests!r})
    from test_resume import config

    save = training.save_checkpoint
    def reporting_save(path, model, target, optimizer, best, progress, cfg, **kw):
        save(path, model, target, optimizer, best, progress, cfg, **kw)
        os.write(1, f"saved {{progress['step']}} {{progress['epoch']}} {{progress['batch_in_epoch']}}\\n".encode())
    training.save_checkpoint = reporting_save
    walks = make_dataset(12, seed=3, max_steps=24)[0]
    training.train(walks, config(__import__("pathlib").Path({out!r}), epochs=3))
    os.write(1, b"finished\\n")
""")


def test_resume_after_sigkill_mid_epoch(walks, tmp_path):
    out = tmp_path / "killed"
    script = tmp_path / "trainer.py"
    script.write_text(KILLED_TRAINER.format(tests=str(Path(__file__).parent), out=str(out)))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    seen = []
    for line in proc.stdout:
        seen.append(line.strip())
        _, step, epoch, batch = (line.split() + ["0"] * 4)[:4]
        if line.startswith("saved") and int(epoch) == 1 and int(batch) > 0:
            os.kill(proc.pid, signal.SIGKILL)  # mid second epoch; the trainer keeps going until the signal lands
            break
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"trainer was not killed mid-run: {seen[-3:]}"
    assert not (out / "model").exists()

    resumed = train(walks, config(out, epochs=3))
    full = train(walks, config(tmp_path / "full", epochs=3))
    assert_identical(state_of(full), state_of(resumed))


@pytest.mark.parametrize("change", [{"lr": 5e-4}, {"method": "mc"}, {"window": 4}, {"seed": 1}, {"chunk": 2},
                                    {"conv_channels": (16, 32)}])
def test_resume_with_a_different_config_is_refused(walks, tmp_path, change):
    train(walks, config(tmp_path, max_steps=4))
    before = (tmp_path / "checkpoint.safetensors").read_bytes()
    field = next(iter(change))
    with pytest.raises(CheckpointError, match=rf"checkpoint\.safetensors.*different training config.*'{field}'") as err:
        train(walks, config(tmp_path, **change))
    named = [k for k in ("lr", "method", "window", "seed", "chunk", "conv_channels") if f"'{k}'" in str(err.value)]
    assert named == [field]  # only the field that changed (a tuple read back from JSON as a list is the same)
    assert (tmp_path / "checkpoint.safetensors").read_bytes() == before


def test_resume_on_other_data_is_refused(walks, tmp_path):
    """Same config, different episodes (one dropped; one relabelled; a store with another episode set):
    the checkpoint's step and epoch position would mean something else, so resuming is refused."""
    from evta.data.store import EpisodeStore

    train(walks, config(tmp_path / "list", max_steps=4))
    with pytest.raises(CheckpointError, match="other training data"):
        train(walks[:-1], config(tmp_path / "list"))
    relabelled = [*walks[:-1], dataclasses.replace(walks[-1], target=0.3, success=False)]
    with pytest.raises(CheckpointError, match="other training data"):
        train(relabelled, config(tmp_path / "list"))
    store = EpisodeStore(tmp_path / "store")
    store.extend(walks)
    train(store.subset(range(len(walks) - 1)), config(tmp_path / "stored", max_steps=4))
    before = (tmp_path / "stored" / "checkpoint.safetensors").read_bytes()
    with pytest.raises(CheckpointError, match=rf"episodes:fingerprint {len(walks) - 1}:.*now {len(walks)}:"):
        train(store, config(tmp_path / "stored"))
    assert (tmp_path / "stored" / "checkpoint.safetensors").read_bytes() == before
    train(store.subset(range(len(walks) - 1)), config(tmp_path / "stored"))  # the same data resumes


def test_resume_from_a_corrupted_checkpoint_is_refused(walks, tmp_path):
    train(walks, config(tmp_path, max_steps=4))
    path = tmp_path / "checkpoint.safetensors"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="checkpoint.safetensors: unreadable training checkpoint"):
        train(walks, config(tmp_path))


def test_settings_outside_the_resume_key_may_change(walks, tmp_path):
    """Threads, checkpoint interval and step limits are not part of the run's identity."""
    full = train(walks, config(tmp_path / "full"))
    train(walks, config(tmp_path / "resumed", max_steps=5))
    resumed = train(walks, dataclasses.replace(config(tmp_path / "resumed"), checkpoint_every=5))
    assert_identical(state_of(full), state_of(resumed))


def test_target_network_is_deterministic_with_dropout():
    from evta.models.reward_model import ModelConfig, RewardModel

    torch.manual_seed(0)
    model = RewardModel(ModelConfig(obs_spec={"state": {"kind": "vector", "shape": [2]}}, window=3, stride=1,
                                    text_encoder="hash", d_model=16, n_layers=1, n_heads=2, dropout=0.5)).train()
    target = model.make_target()
    ep = make_dataset(1, seed=0, max_steps=10)[0][0]
    from evta.data.windows import window_indices

    idx = window_indices(np.arange(ep.num_frames), 3, 1)
    with torch.no_grad():
        first = target.score_windows(ep.task, ep.observations, idx)
        second = target.score_windows(ep.task, ep.observations, idx)
    assert torch.equal(first, second)


def test_resume_with_sampled_anchors_and_long_windows_is_bit_identical(walks, tmp_path):
    # the default anchoring (every k env steps from a phase drawn per epoch) with both window lengths
    over = {"anchor_every": 2, "batch_size": 4, "context": "all", "long_windows": 0.5}
    full = train(walks, config(tmp_path / "full", **over))
    assert full.training_log["step"] > 17
    resumed = run_interrupted(walks, tmp_path / "resumed", [7, 17], **over)
    assert_identical(state_of(full), state_of(resumed))


def test_the_conv_encoders_size_is_a_training_option_kept_in_the_checkpoint(image_episodes, tmp_path):
    from evta.models.factory import load_model
    from evta.models.reward_model import CONV_CHANNELS

    model = train(image_episodes, config(tmp_path, epochs=1, conv_channels=(8, 16, 24)))
    convs = [m for m in model.conv.conv if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [8, 16, 24]
    loaded = load_model(tmp_path / "model")
    assert loaded.config.conv_channels == (8, 16, 24)
    assert_identical(state_of(model), state_of(loaded))
    # a run logged before the size was an option trained the default encoder, and is recognised as such
    old = {k: v for k, v in dataclasses.asdict(config(None)).items() if k != "conv_channels"}
    assert config(None).conv_channels == CONV_CHANNELS and config(None).same_run(old)
    assert not config(None, conv_channels=(8, 16, 24)).same_run(old)
    with pytest.raises(ValueError, match="conv_channels"):
        config(None, conv_channels=(8, 0))


def test_resume_with_weight_average_is_bit_identical(walks, tmp_path):
    """The running average of the weights is checkpointed with its update count: a paused run resumes it."""
    over = dict(val_fraction=0.25, epochs=3, weight_average=0.9)
    full = train(walks, config(tmp_path / "full", **over))
    resumed = run_interrupted(walks, tmp_path / "resumed", [5, 16], **over)
    assert full.training_log["history"] == resumed.training_log["history"]
    assert "online_val_score" in full.training_log["history"][0]
    assert_identical(state_of(full), state_of(resumed))
