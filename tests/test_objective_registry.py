"""The one objective interface: the registry and what the loop takes from an objective's declared properties,
and a toy objective added as one file plus one registration line, trained through ``evta train`` and through
the benchmark's training and evaluation steps on random-walk data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from evta.data.store import EpisodeStore
from evta.envs.synthetic import make_dataset
from evta.training.batching import build_batch, epoch_chunks
from evta.training.config import TrainConfig
from evta.training.objectives import OBJECTIVES, get_objective, objective_names, register_objective
from evta.training.source import EpisodeSource

SMALL = dict(text_encoder="hash", d_model=16, n_layers=1, obs_set="privileged", anchor_every=2, epochs=1,
             progress_bar=False)


@pytest.fixture
def toy():
    """The toy objective registered for one test (and removed afterwards)."""
    from toy_objective import ToyObjective

    register_objective("toy")(ToyObjective)  # the one registration line
    yield ToyObjective
    OBJECTIVES.pop("toy")


@pytest.fixture(scope="module")
def walks():
    torch.set_num_threads(1)
    return make_dataset(12, seed=5, max_steps=24)[0]


def _store(path, episodes):
    store = EpisodeStore(path)
    for i, ep in enumerate(episodes):
        store.append(ep, source="synthetic", task=ep.task, seed=i)
    return store


def test_registered_objectives_and_what_they_declare():
    assert objective_names() == ("td", "mc", "progress")
    td, mc, progress = (get_objective(n) for n in objective_names())
    assert (td.uses_target_network, mc.uses_target_network, progress.uses_target_network) == (True, False, False)
    assert (td.reward_kind, mc.reward_kind, progress.reward_kind) == ("evta", "mc", "progress")
    assert progress.needs_demos and not progress.reports_outcome and "ema_every" in td.options
    with pytest.raises(ValueError, match="TrainConfig.method: unknown 'sac'"):
        TrainConfig(method="sac")
    with pytest.raises(ValueError, match="already registered"):
        register_objective("td")(get_objective("mc"))


def test_a_batch_carries_the_objectives_labels_and_next_windows_only_with_a_target_network(walks, toy):
    source = EpisodeSource(walks)
    chunks = epoch_chunks(source, list(range(len(walks))), 4, 0, 0, stride=2)[:6]
    for method, has_next in (("td", True), ("mc", False), ("toy", False)):
        cfg = TrainConfig(method=method, **SMALL)
        batch = build_batch(source, chunks, cfg, ["state"])
        assert (batch.next_local is not None) == has_next, method
        if method == "toy":
            z = np.concatenate([[walks[c.episode].target] * len(c.anchors) for c in chunks])
            np.testing.assert_allclose(batch.label.numpy(), 0.25 + 0.5 * z, rtol=1e-6)


def test_the_toy_objective_trains_through_evta_train(walks, toy, tmp_path):
    from evta.cli import main

    _store(tmp_path / "store", walks)
    out = tmp_path / "toy"
    argv = ["train", "--store", str(tmp_path / "store"), "--out", str(out), "--method", "toy", "--epochs", "1",
            "--text-encoder", "hash", "--d-model", "16", "--n-layers", "1", "--obs-set", "privileged",
            "--anchor-every", "2", "--val-fraction", "0.25", "--threads", "1", "--no-progress-bar"]
    assert main(argv) == 0
    log = json.loads((out / "train_log.json").read_text())
    assert log["config"]["method"] == "toy" and (out / "model" / "model.safetensors").exists()
    # validation scored against the toy's target, without the outcome metrics it declares it does not report
    assert set(log["history"][-1]) >= {"val_score", "train_loss"} and "val_tau_a" not in log["history"][-1]


def test_the_toy_objective_trains_and_is_evaluated_through_the_benchmark(walks, toy, tmp_path):
    from evta.pipelines import benchmark
    from evta.pipelines.benchmark import METHODS, BenchmarkConfig, BenchmarkMethod, register_method

    register_method("toy", BenchmarkMethod("toy_result", "toy objective", "toy", "train_rollouts"))  # the one line
    try:
        paths = {"train_rollouts": _store(tmp_path / "train", walks[:8]).root,
                 "eval_demos": _store(tmp_path / "demos", [e for e in walks[8:] if e.success] or walks[8:9]).root,
                 "eval_rollouts": _store(tmp_path / "rollouts", walks[8:]).root}
        cfg = BenchmarkConfig(tasks=["push-v3"], methods=["td", "toy"], epochs=1, d_model=16, n_layers=1,
                              text_encoder="hash", obs_set="privileged", anchor_every=2, threads=1, jobs=1,
                              val_fraction=0.25, progress_bar=False, every=2)
        assert benchmark.training_order(["toy", "mc", "td"]) == ["td", "mc", "toy"]  # no cost: last
        tcfg = benchmark.train_config(cfg, "toy", 0, tmp_path / "runs" / "toy")
        assert tcfg.method == "toy" and tcfg.epochs == 1 and tcfg.ema_every == TrainConfig().ema_every
        timings = benchmark.Timings(tmp_path / "timings.json")
        model = benchmark.train_method(cfg, "toy", 0, paths, tmp_path / "runs", timings)
        assert json.loads((tmp_path / "runs" / "toy" / "train_log.json").read_text())["config"]["method"] == "toy"
        results = benchmark.evaluate_method(cfg, "toy", 0, model, paths, tmp_path / "runs", timings)
        assert "voc" in results["average"]
        assert benchmark.label_of("toy_result") == "toy objective"
        # the toy is no goal method and no baseline: the goal lines name only eVTA (TD)
        assert benchmark.goal_lines({"toy_result": results}) == ["eVTA (TD) was not run: no goal check."]
    finally:
        METHODS.pop("toy")
