"""train_accelerate: 2 CPU processes (gloo) follow a 1-process run with the same global batch."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("accelerate")
torch = pytest.importorskip("torch")

from evta.data.episode import Episode  # noqa: E402
from evta.data.store import EpisodeStore  # noqa: E402

SRC = Path(__file__).resolve().parents[1] / "src"


def episodes(n=6, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        frames = int(rng.integers(6, 12))
        state = np.cumsum(rng.normal(size=(frames, 4)), axis=0).astype(np.float32)
        out.append(Episode(task="reach the goal" if i % 2 else "push the puck", observations={"state": state},
                           success=bool(i % 3), name=f"ep{i}"))
    return out


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


TRAIN_ARGS = ["--method", "td", "--window", "3", "--stride", "2", "--epochs", "2", "--batch-size", "8",
              "--chunk", "2", "--anchor-every", "0", "--lr", "0.01", "--ema-every", "1", "--ema-alpha", "0.5",
              "--text-encoder", "hash",
              "--threads", "1", "--no-progress-bar", "--obs-set", "privileged"]  # state-only episodes


def launch(nproc, store, init, out, extra=()):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc), "--master_port",
           str(free_port()), "-m", "evta.cli", "train-dist", "--store", str(store), "--init", str(init), "--out",
           str(out), "--cpu", *TRAIN_ARGS, *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": f"{SRC}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out / "model"


def small_model(eps):
    from evta.models.reward_model import ModelConfig, RewardModel

    torch.manual_seed(0)
    return RewardModel(ModelConfig(obs_spec=eps[0].spec(), window=3, stride=2, text_encoder="hash", d_model=16,
                                   n_layers=1, n_heads=2))


def assert_same_model(one, two, eps, atol=1e-3):
    """Predictions equal to 1e-5; parameters loosely, and the attention key biases not at all: their exact
    gradient is zero (a bias added to every key shifts all of a query's logits alike), so Adam rescales
    float noise to full-size steps; they do not change any output."""
    for ep in eps:
        assert np.allclose(one.predict(ep), two.predict(ep), atol=1e-5)
    for k, v in one.state_dict().items():
        w = two.state_dict()[k]
        if k.endswith("self_attn.in_proj_bias"):  # [query; key; value] biases: leave out the key third
            d = v.shape[0] // 3
            v, w = torch.cat([v[:d], v[2 * d:]]), torch.cat([w[:d], w[2 * d:]])
        assert torch.allclose(v, w, atol=atol), k


def test_two_processes_match_one_process(tmp_path):
    from evta.models.reward_model import RewardModel

    eps = episodes()
    store = EpisodeStore(tmp_path / "store")
    for i, ep in enumerate(eps):
        store.append(ep, source="test", policy="random", round=0, seed=i)
    small_model(eps).save_pretrained(tmp_path / "init")

    from evta.training.config import TrainConfig
    from evta.training.distributed import AccelerateConfig, train_accelerate

    torch.set_num_threads(1)
    cfg = TrainConfig(method="td", window=3, stride=2, epochs=2, batch_size=8, chunk=2, anchor_every=0, lr=0.01, ema_every=1,
                      ema_alpha=0.5, text_encoder="hash", progress_bar=False, obs_set="privileged")
    one = train_accelerate(store, cfg, model=RewardModel.from_pretrained(tmp_path / "init"),
                           acc=AccelerateConfig(cpu=True))
    two = RewardModel.from_pretrained(launch(2, tmp_path / "store", tmp_path / "init", tmp_path / "two",
                                             extra=["--grad-accum", "2"]))
    init = RewardModel.from_pretrained(tmp_path / "init")
    for ep in eps:
        assert np.abs(one.predict(ep) - init.predict(ep)).max() > 1e-2  # training moved the predictions ...
    assert_same_model(one, two, eps)  # ... and both runs moved them the same way


def test_micro_batches_sum_to_the_global_batch_and_train_dist_validates_and_resumes(tmp_path):
    """One loop: in one process, 3 micro-batches per step give the 1-micro-batch model; validation and early
    stopping run under the accelerate settings too, and a paused run resumes to the uninterrupted result."""
    from evta.training.config import TrainConfig
    from evta.training.distributed import AccelerateConfig, split_step, train_accelerate
    from evta.training.trainer import train

    torch.set_num_threads(1)
    eps = episodes(8, seed=1)
    cfg = TrainConfig(method="td", window=3, stride=2, epochs=3, batch_size=12, chunk=2, lr=0.01, ema_every=1,
                      ema_alpha=0.5, text_encoder="hash", progress_bar=False, obs_set="privileged",
                      val_fraction=0.25)
    plain = train(eps, cfg, model=small_model(eps))
    accum = train_accelerate(eps, cfg, model=small_model(eps), acc=AccelerateConfig(cpu=True, grad_accum=3))
    assert_same_model(plain, accum, eps)
    log = accum.training_log
    assert log["processes"] == 1 and log["accelerate"]["grad_accum"] == 3 and log["val_episodes"] > 0
    assert [h["epoch"] for h in log["history"]] == [0, 1, 2] and all("val_score" in h for h in log["history"])

    import dataclasses

    out = tmp_path / "run"
    paused = train_accelerate(eps, dataclasses.replace(cfg, out_dir=str(out), max_steps=2), model=small_model(eps),
                              acc=AccelerateConfig(cpu=True, grad_accum=3))
    assert paused.training_log["paused"] and not (out / "model").exists()
    resumed = train_accelerate(eps, dataclasses.replace(cfg, out_dir=str(out)), model=small_model(eps),
                               acc=AccelerateConfig(cpu=True, grad_accum=3))
    assert (out / "model").exists() and not resumed.training_log["paused"]
    for k, v in accum.state_dict().items():
        assert torch.allclose(v, resumed.state_dict()[k], atol=1e-6), k

    # the split covers every chunk once, whatever the world size and accumulation
    chunks = [(i, 0) for i in range(7)]
    parts = split_step(chunks, world=2, accum=3)
    flat = sorted(c for micro in parts for rank in micro for c in rank)
    assert flat == chunks and len(parts) == 3


def test_the_paper_preset_builds_its_config_with_the_cameras_set(tmp_path):
    import argparse

    from evta.cli.train_dist import _explicit_train_fields, add_arguments, main
    from evta.training.presets import PAPER_PRESET

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--store", "s", "--out", "o", "--preset", "paper", "--epochs", "2"])
    cfg = PAPER_PRESET.train_config(**_explicit_train_fields(args), out_dir=args.out)
    assert cfg.obs_set == "cameras" == PAPER_PRESET.model_config().obs_set  # the paper's model sees images only
    assert (cfg.epochs, cfg.lr, cfg.chunk, cfg.grad_clip) == (2, 1e-5, 1, 0.5)
    # an explicit flag wins over the preset even when it equals the flag's own default
    args = parser.parse_args(["--store", "s", "--out", "o", "--preset", "paper", "--chunk", "8", "--grad-clip", "1.0",
                              "--lr", "3e-4", "--no-progress-bar"])
    cfg = PAPER_PRESET.train_config(**_explicit_train_fields(args), out_dir=args.out)
    assert (cfg.chunk, cfg.grad_clip, cfg.lr, cfg.progress_bar) == (8, 1.0, 3e-4, False)
    assert cfg.epochs == PAPER_PRESET.train["epochs"] and cfg.ema_every == PAPER_PRESET.train["ema_every"]
    # a model of another set is refused before any training, naming both sets
    eps = episodes(2)
    store = EpisodeStore(tmp_path / "store")
    for i, ep in enumerate(eps):
        store.append(ep, source="test", seed=i)
    small_model(eps).save_pretrained(tmp_path / "init")
    with pytest.raises(ValueError, match=r"reads obs_set 'privileged' but the config asks obs_set 'cameras'"):
        main(["--store", str(tmp_path / "store"), "--out", str(tmp_path / "out"), "--preset", "paper",
              "--init", str(tmp_path / "init"), "--window", "3", "--cpu", "--no-progress-bar"])


def test_every_config_field_is_a_flag_and_an_explicit_default_beats_the_preset(monkeypatch):
    import argparse
    import dataclasses

    from evta.cli import train_dist as distributed
    from evta.cli.train_dist import add_arguments
    from evta.training.config import AccelerateConfig, TrainConfig
    from evta.training.presets import PAPER_PRESET

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    dests = {a.dest for a in parser._actions}
    assert set(TrainConfig().to_dict()) - {"out_dir"} <= dests  # out_dir is --out
    assert {f.name for f in dataclasses.fields(AccelerateConfig)} <= dests
    # through run(): what the training loop receives, with no data, model or training
    seen = {}
    monkeypatch.setattr(distributed, "open_store", lambda path: [])
    monkeypatch.setattr(distributed, "load_model", lambda path, expect=None: "model")
    import types

    def fake_train(episodes, cfg, model=None, acc=None):
        seen.update(cfg=cfg, acc=acc)
        return types.SimpleNamespace(training_log={"paused": False, "processes": 1})

    monkeypatch.setattr(distributed, "train", fake_train)
    defaults = TrainConfig()
    assert (defaults.chunk, defaults.grad_clip, defaults.lr) == (8, 1.0, 3e-4)  # each the preset changes
    assert {"chunk", "grad_clip", "lr"} <= set(PAPER_PRESET.train)
    distributed.main(["--store", "s", "--out", "o", "--preset", "paper", "--init", "i", "--chunk", "8",
                      "--grad-clip", "1.0", "--lr", "3e-4", "--grad-accum", "2"])
    cfg, acc = seen["cfg"], seen["acc"]
    assert (cfg.chunk, cfg.grad_clip, cfg.lr, cfg.out_dir) == (8, 1.0, 3e-4, "o")
    assert (cfg.epochs, cfg.obs_set, cfg.ema_every) == (5, "cameras", 16)  # the rest from the preset
    assert acc.grad_accum == 2
    distributed.main(["--store", "s", "--out", "o", "--preset", "paper", "--init", "i"])
    assert (seen["cfg"].chunk, seen["cfg"].grad_clip, seen["cfg"].lr) == (1, 0.5, 1e-5)
    assert seen["acc"] == PAPER_PRESET.accelerate_config()
