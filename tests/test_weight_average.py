"""The running average of the weights: its arithmetic, that it never changes training, and that validation,
the best epoch and the returned model use it."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402

from evta.envs.synthetic import make_dataset  # noqa: E402
from evta.training.averaging import WeightAverage  # noqa: E402
from evta.training.config import TrainConfig  # noqa: E402
from evta.training.source import EpisodeSource  # noqa: E402
from evta.training.trainer import train  # noqa: E402
from evta.training.validation import split_validation, validation_metrics  # noqa: E402


def test_the_average_follows_the_warmed_up_decay():
    torch.manual_seed(0)
    net = nn.Linear(3, 2)
    net.bias.requires_grad_(False)  # frozen parameters are not averaged
    avg = WeightAverage(net, decay=0.5)
    assert set(avg.shadow) == {"weight"}
    expected = net.weight.detach().clone()
    for n in range(6):
        with torch.no_grad():
            net.weight.add_(torch.randn_like(net.weight))
        d = min(0.5, (1 + n) / (10 + n))
        expected = d * expected + (1 - d) * net.weight.detach()
        avg.update(net)
    torch.testing.assert_close(avg.shadow["weight"], expected)
    assert avg.updates == 6


def test_swapped_puts_the_average_in_and_restores_the_weights_even_on_error():
    net = nn.Linear(3, 2)
    avg = WeightAverage(net, decay=0.9)
    with torch.no_grad():
        net.weight.add_(1.0)
    own = net.weight.detach().clone()
    with pytest.raises(RuntimeError), avg.swapped(net):
        torch.testing.assert_close(net.weight.detach(), avg.shadow["weight"])
        raise RuntimeError("inside the block")
    torch.testing.assert_close(net.weight.detach(), own)


def test_copy_to_keeps_the_average_and_a_model_without_its_parameters_is_refused_untouched():
    net = nn.Linear(3, 2)
    avg = WeightAverage(net, decay=0.9)
    with torch.no_grad():
        net.weight.add_(1.0)
    avg.copy_to(net)
    torch.testing.assert_close(net.weight.detach(), avg.shadow["weight"])
    other = nn.Sequential(nn.Linear(3, 2))  # its parameters are "0.weight", "0.bias"
    before = [p.detach().clone() for p in other.parameters()]
    for use in (avg.copy_to, lambda m: avg.swapped(m).__enter__()):
        with pytest.raises(ValueError, match="no parameter"):
            use(other)
    for p, b in zip(other.parameters(), before):
        torch.testing.assert_close(p.detach(), b)


@pytest.mark.parametrize("decay", [0.0, 1.0, -0.1])
def test_a_decay_outside_the_open_interval_is_refused(decay):
    with pytest.raises(ValueError, match="decay"):
        WeightAverage(nn.Linear(2, 2), decay=decay)
    if decay != 0.0:  # 0 is "off" for the training option
        with pytest.raises(ValueError, match="weight_average"):
            TrainConfig(weight_average=decay)


@pytest.fixture(scope="module")
def walks():
    return make_dataset(16, seed=5, max_steps=24)[0]


def config(**over) -> TrainConfig:
    base = dict(method="td", window=3, stride=2, epochs=4, batch_size=8, chunk=4, lr=1e-3, text_encoder="hash",
                d_model=32, n_layers=1, ema_every=2, progress_bar=False, seed=0, anchor_every=0,
                obs_set="privileged", val_fraction=0.25, threads=1)
    base.update(over)
    return TrainConfig(**base)


@pytest.mark.parametrize("method", ["td", "mc"])
def test_averaging_leaves_training_alone_and_the_returned_model_is_the_best_average(walks, method):
    torch.use_deterministic_algorithms(True)
    try:
        plain = train(walks, config(method=method))
        averaged = train(walks, config(method=method, weight_average=0.8))
    finally:
        torch.use_deterministic_algorithms(False)
    plain_h, avg_h = plain.training_log["history"], averaged.training_log["history"]
    # the online weights follow the same path: their validation scores are the plain run's, epoch by epoch
    assert [h["val_score"] for h in plain_h] == [h["online_val_score"] for h in avg_h]
    assert [h["train_loss"] for h in plain_h] == [h["train_loss"] for h in avg_h]
    # the average is a different model, and the epoch is chosen on its score
    assert [h["val_score"] for h in avg_h] != [h["online_val_score"] for h in avg_h]
    best = min(range(len(avg_h)), key=lambda e: avg_h[e]["val_score"])
    assert averaged.training_log["best_epoch"] == best
    # the returned weights are the best epoch's average: they score what was recorded for it
    source, cfg = EpisodeSource(walks), config(method=method, weight_average=0.8)
    _, val_ids = split_validation(source, cfg.val_fraction, cfg.seed, by=cfg.val_split)
    rescored = validation_metrics(averaged, source, val_ids, cfg)["val_score"]
    assert rescored == pytest.approx(averaged.training_log["best_score"], abs=1e-6)


def test_without_validation_the_returned_model_is_the_final_average(walks):
    plain = train(walks, config(val_fraction=0.0, epochs=2))
    averaged = train(walks, config(val_fraction=0.0, epochs=2, weight_average=0.8))
    differs = [k for k, v in plain.state_dict().items() if not torch.equal(v, averaged.state_dict()[k])]
    assert differs  # the average, not the last iterate
