"""Learning tests on the random walk, whose success probability is known in closed form."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from evta.envs.synthetic import make_dataset
from evta.training.config import TrainConfig
from evta.training.trainer import train


@pytest.fixture(scope="module")
def walks():
    torch.set_num_threads(1)
    return make_dataset(300, seed=0), make_dataset(80, seed=1)


def _mae(model, episodes, truths):
    return float(np.concatenate([np.abs(model.predict(e) - t) for e, t in zip(episodes, truths)]).mean())


def _cfg(method, **kw):
    # the random walk's state holds its time feature (its success probability depends on it): privileged
    # walks are ~22 steps long: anchors every 2 env steps (not the MetaWorld default of 16) give each
    # walk ~11 tuples an epoch
    settings = dict(method=method, epochs=30, lr=1e-3, text_encoder="hash", d_model=32, n_layers=1,
                    progress_bar=False, obs_set="privileged", anchor_every=2)
    settings.update(kw)
    return TrainConfig(**settings)


def test_td_recovers_the_true_success_probability(walks):
    (train_eps, _), (test_eps, test_truth) = walks
    model = train(train_eps, _cfg("td"))
    mae = _mae(model, test_eps, test_truth)
    # a constant predictor at the base rate is far off; TD from terminal labels alone gets within a few hundredths
    base = float(np.mean([e.success for e in train_eps]))
    baseline = float(np.concatenate([np.abs(base - t) for t in test_truth]).mean())
    assert baseline > 0.15
    assert mae < 0.05, f"TD mean absolute error {mae:.3f}"


# The early-stopping recipe for TD (README): a 15 % validation split, patience counted in optimizer steps, the
# targets' propagation floor, a running average of the weights. No epoch count: the floor sets the budget.
TD_RECIPE = dict(val_fraction=0.15, patience_steps=500, min_steps=-1, weight_average=0.995)


@pytest.mark.slow
def test_td_with_the_early_stopping_recipe_recovers_the_closed_form_probability(walks):
    """Theorem 2's setting: a Markov state (window 1), labels only at the end. Epoch patience on the validation
    Brier stops TD after ~150 steps at a mean error of ~0.10 (the curve flattens before the targets have
    travelled back from the terminal frame); with the recipe the same data reach the true probability within
    0.02 on the mean over three training seeds (measured 0.018, 0.012, 0.022: the validation Brier of 45
    walks cannot rank models this close, so where past the floor it stops varies with the seed)."""
    (train_eps, _), (test_eps, test_truth) = walks
    longest = max(e.num_frames - 1 for e in train_eps)  # env steps of the longest walk
    errors = []
    for seed in (0, 1, 2):
        cfg = TrainConfig(method="td", lr=1e-3, text_encoder="hash", d_model=32, n_layers=1, progress_bar=False,
                          obs_set="privileged", window=1, seed=seed, **TD_RECIPE)
        model = train(train_eps, cfg)
        log = model.training_log
        assert log["min_steps"] == math.ceil(longest / cfg.stride) * math.ceil(cfg.ema_every / cfg.ema_alpha)
        assert log["best_step"] >= log["min_steps"] and log["stopped_early"]
        assert log["step"] - log["best_step"] >= cfg.patience_steps
        assert log["epoch_cap"] > cfg.epochs  # the floor, not the default epoch count, set the budget
        errors.append(_mae(model, test_eps, test_truth))
    assert max(errors) < 0.03 and np.mean(errors) < 0.02, f"TD mean absolute errors {np.round(errors, 4)}"


def test_mc_regression_also_learns_on_markov_data(walks):
    (train_eps, _), (test_eps, test_truth) = walks
    model = train(train_eps, _cfg("mc", epochs=10))
    assert _mae(model, test_eps, test_truth) < 0.06


def test_progress_method_trains_on_successes_only(walks):
    (train_eps, _), _ = walks
    model = train(train_eps, _cfg("progress", epochs=3))
    assert model.training_log["train_episodes"] == sum(e.success for e in train_eps)
    ep = next(e for e in train_eps if e.success and e.num_frames > 10)
    p = model.predict(ep)
    assert p[-1] > p[0]


def test_early_stopping_uses_a_validation_split_of_the_training_data(walks, tmp_path):
    (train_eps, _), _ = walks
    model = train(train_eps, _cfg("td", epochs=2, val_fraction=0.2, out_dir=str(tmp_path)))
    log = model.training_log
    assert log["val_episodes"] > 0 and log["train_episodes"] + log["val_episodes"] == len(train_eps)
    assert [h["epoch"] for h in log["history"]] == [0, 1]
    assert log["best_epoch"] in (0, 1)
    assert (tmp_path / "model" / "model.safetensors").exists()
    assert (tmp_path / "train_log.json").exists()


def test_a_run_that_reached_its_epoch_cap_continues_exactly_with_a_larger_one(walks, tmp_path):
    from evta.models.base import CheckpointError

    (train_eps, _), _ = walks
    data = train_eps[:30]
    run = lambda out, epochs: train(data, _cfg("td", epochs=epochs, val_fraction=0.2, out_dir=str(out)))  # noqa: E731
    capped = run(tmp_path / "run", 2)
    assert [h["epoch"] for h in capped.training_log["history"]] == [0, 1]
    extended = run(tmp_path / "run", 4)  # resumes from the capped run's checkpoint
    fresh = run(tmp_path / "fresh", 4)
    assert [h["epoch"] for h in extended.training_log["history"]] == [0, 1, 2, 3]
    assert extended.training_log["history"] == fresh.training_log["history"]
    for (name, a), (_, b) in zip(extended.state_dict().items(), fresh.state_dict().items()):
        assert torch.equal(a, b), name
    with pytest.raises(CheckpointError, match="trained 4 epochs, more than epochs=3"):
        run(tmp_path / "run", 3)


def test_a_finished_run_is_reused_only_where_a_new_run_would_train_the_same():
    cfg = _cfg("td", epochs=30, val_fraction=0.2, patience=5)
    capped = {"config": dataclasses.asdict(cfg), "epoch": 30}
    stopped = {"config": dataclasses.asdict(cfg), "epoch": 25, "stopped_early": True}
    assert cfg.reproduces(capped) and cfg.reproduces(stopped)
    longer = dataclasses.replace(cfg, epochs=45)
    assert not longer.reproduces(capped)  # it would train on: continue from the checkpoint instead
    assert longer.reproduces(stopped)  # patience ended it before either cap
    assert not dataclasses.replace(cfg, epochs=20).reproduces(stopped)
    assert not dataclasses.replace(cfg, lr=1e-2).reproduces(capped)


def test_the_target_network_is_updated_every_k_optimizer_steps(walks, monkeypatch):
    """θ⁻ ← α·θ + (1−α)·θ⁻ after every K-th optimizer step and at no other: the calls are recorded with the
    number of optimizer steps taken so far, and the first update moves θ⁻ exactly by that rule."""
    from evta.models.base import SuccessModel

    (train_eps, _), _ = walks
    steps, calls = [0], []
    adam_step = torch.optim.AdamW.step
    ema_update = SuccessModel.ema_update

    def counted_step(self, *args, **kwargs):
        steps[0] += 1
        return adam_step(self, *args, **kwargs)

    def recorded_update(self, target, alpha):
        before = [p.detach().clone() for p in target.parameters()]
        ema_update(self, target, alpha)
        if not calls:
            for b, p_t, p in zip(before, target.parameters(), self.parameters()):
                torch.testing.assert_close(p_t, alpha * p.detach() + (1 - alpha) * b)
            assert any(not torch.equal(b, p) for b, p in zip(before, self.parameters()))  # θ moved from θ⁻
        calls.append((steps[0], alpha))

    monkeypatch.setattr(torch.optim.AdamW, "step", counted_step)
    monkeypatch.setattr(SuccessModel, "ema_update", recorded_update)
    model = train(train_eps[:40], _cfg("td", epochs=3, ema_every=3, ema_alpha=0.25))
    total = model.training_log["step"]
    assert total == steps[0] and total >= 9
    assert calls == [(k, 0.25) for k in range(3, total + 1, 3)]
