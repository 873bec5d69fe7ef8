"""evta.eval.quality.reward_quality: terminal metrics of a model and the within-group ranking GRPO sees, for a
model's own reward and for any episode return (the RL table's gate), on hand-computed cases."""

from __future__ import annotations

import types

import numpy as np
import pytest

from evta.eval.quality import reward_quality


class Model:
    stride = 1

    def predict(self, ep):
        return np.asarray(ep.meta["p"])


def ep(group, success, last, seed=None, closeness=None, end=None):
    """``closeness``: how close it came (−closest obj_to_target); ``end``: −obj_to_target at the end (default:
    the same)."""
    closest = 1.0 - last if closeness is None else -closeness
    meta = {"group": group, "p": [0.5, 0.5, last], "closest_obj_to_target": closest,
            "obj_to_target": closest if end is None else -end}
    if seed is not None:
        meta = {k: v for k, v in meta.items() if k != "group"} | {"seed": seed}
    return types.SimpleNamespace(task="t", success=success, target=float(success), num_frames=3, frame_skip=1,
                                 meta=meta)


def test_a_models_terminal_and_within_group_metrics():
    # layout 1 ranks its success above its failure by the terminal p̂, layout 2 the other way round
    q = reward_quality([ep(1, True, 0.9), ep(1, False, 0.2), ep(2, True, 0.3), ep(2, False, 0.6)], Model())
    assert q["n"] == 4 and q["n_success"] == 2
    assert q["group_tau_a"] == pytest.approx(0.0) and q["group_tau_a_groups"] == 2 and q["groups"] == 2
    # returns under p̂ − 1 (success step anchored at 0): −0.5 / −1.3 and −0.5 / −0.9, so both layouts rank right
    assert q["group_tau_a_return"] == pytest.approx(1.0)
    assert q["mse"] == pytest.approx(np.mean([0.01, 0.04, 0.49, 0.36]))
    # pooled over layouts, successes 0.9, 0.3 against failures 0.2, 0.6: 3 concordant, 1 discordant pair
    assert q["tau_a"] == pytest.approx(0.5)
    # steps of p̂: 0 then last − 0.5 in each episode (+0.4, −0.3, +0.1, −0.2), mean 0
    assert q["residual"] == pytest.approx(0.0)


def test_an_episode_return_alone_and_closeness_among_failures():
    # no model: the gate of a baseline reward reads only its returns; groups by the layout seed
    episodes = [ep(None, True, 0.9, seed=1), ep(None, False, 0.2, seed=1, closeness=-0.5),
                ep(None, False, 0.1, seed=1, closeness=-0.1)]
    returns = {id(e): r for e, r in zip(episodes, [0.0, -3.0, -1.0])}  # the nearer failure has the larger return
    q = reward_quality(episodes, episode_return=lambda e: returns[id(e)], group_of=lambda e: e.meta["seed"])
    assert "mse" not in q and q["group_tau_a"] == pytest.approx(1.0) == q["group_tau_a_return"]
    assert q["group_closeness_spearman"] == pytest.approx(1.0) and q["group_closeness_groups"] == 1
    # without groups there are no within-group keys; without a model or a return, a clear error
    assert "group_tau_a" not in reward_quality(episodes, episode_return=lambda e: returns[id(e)])
    with pytest.raises(ValueError, match="needs a model or an episode_return"):
        reward_quality(episodes)
    assert reward_quality([], Model()) == {"n": 0}


def test_closeness_measure_closest_approach_or_end():
    """The closest approach orders these failures with the terminal p̂, their end values against it."""
    episodes = [ep(1, False, 0.2, closeness=-0.5, end=-0.1), ep(1, False, 0.1, closeness=-0.6, end=-0.05)]
    assert reward_quality(episodes, Model())["group_closeness_spearman"] == pytest.approx(1.0)
    assert reward_quality(episodes, Model(), closeness="end")["group_closeness_spearman"] == pytest.approx(-1.0)
    with pytest.raises(ValueError, match="one of"):
        reward_quality(episodes, Model(), closeness="final")
    # an episode recorded before the closest approach was kept: no closest-approach metrics, counted as missing
    old = ep(1, False, 0.3)
    del old.meta["closest_obj_to_target"]
    q = reward_quality([*episodes, old], Model())
    assert q["closeness_missing"] == 1 and "group_closeness_spearman" not in q
    assert reward_quality([*episodes, old], Model(), closeness="end")["group_closeness_groups"] == 1
