"""Stored timing says nothing of the outcome (DESIGN.md, "Stored timing"): real MetaWorld, state only.

A success that comes between two stored steps runs on to the next one, so every gap is ``frame_skip``
for successes and failures alike, and the previous-step block of MetaWorld's state
(``state[18:36]`` = the previous step's ``state[0:18]``) never lines up with the previous stored frame
for one outcome only.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (metaworld does)

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytest.importorskip("mujoco")

from evta.data.collect import COLLECTION_VERSION, collect, episode_seed  # noqa: E402
from evta.data.episode import Episode  # noqa: E402
from evta.envs.metaworld import MetaWorldEnv  # noqa: E402
from evta.envs.policies import ExpertPolicy, NoisyExpertPolicy, load_schedule, rollout  # noqa: E402
from evta.eval.leakage import (  # noqa: E402
    cross_validated_auc,
    previous_block_matches,
    stored_the_old_way,
    timing_features,
)


# ---------------------------------------------------------------------- the helpers, by hand
def metaworld_like_states(steps: int) -> np.ndarray:
    """``[steps+1, 39]`` states whose previous-step block repeats the previous step's current block."""
    states = np.zeros((steps + 1, 39), dtype=np.float32)
    for t in range(steps + 1):
        states[t, 0:18] = t + np.arange(18) / 100
        states[t, 18:36] = states[t - 1, 0:18] if t else states[0, 0:18]
    return states


def test_timing_features_by_hand():
    states = metaworld_like_states(5)
    # A success at step 5 stored the old way at k=2: steps 0, 2, 4, 5 (a one-step last gap).
    assert timing_features([0, 2, 4, 5], states[[0, 2, 4, 5]], 2) == [1.0, 0.0, 1.0, 1.0]
    # Run on to step 6: the gap is k and the previous block no longer lines up.
    states = metaworld_like_states(6)
    assert timing_features([0, 2, 4, 6], states[[0, 2, 4, 6]], 2) == [2.0, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="39-d state"):
        previous_block_matches(states[:2, :20])


def test_stored_the_old_way_by_hand():
    full = Episode(task="t", observations={"state": metaworld_like_states(5)}, success=True,
                   actions=np.zeros((5, 4), dtype=np.float32))
    steps, states = stored_the_old_way(full, 2)
    assert steps == [0, 2, 4, 5]
    np.testing.assert_array_equal(states, full.observations["state"][[0, 2, 4, 5]])
    assert stored_the_old_way(full, 5)[0] == [0, 5]
    skipped = Episode(task="t", observations={"state": metaworld_like_states(2)}, success=True, frame_skip=2)
    with pytest.raises(ValueError, match="frame_skip=1"):
        stored_the_old_way(skipped, 2)


def test_cross_validated_auc_by_hand():
    outcomes = np.array([True, False] * 10)
    assert cross_validated_auc(outcomes[:, None].astype(float), outcomes) == 1.0  # the label itself
    assert cross_validated_auc(-outcomes[:, None].astype(float), outcomes) == 1.0  # its sign is learned
    with pytest.raises(ValueError, match="needs >= 5 episodes of each outcome"):
        cross_validated_auc(np.zeros((8, 1)), np.array([True] * 4 + [False] * 4))


# ---------------------------------------------------------------------- the feature itself
@pytest.mark.metaworld
def test_the_equality_feature_sees_a_one_step_gap_and_nothing_else():
    env = MetaWorldEnv("drawer-close-v3", cameras=(), max_steps=120, seed=0)
    every_step = rollout(env, ExpertPolicy("drawer-close-v3"), seed=0)
    states = every_step.observations["state"]
    # Every pair of consecutive steps matches (MetaWorld's state carries the previous step's positions) ...
    assert all(previous_block_matches(states[: t + 1]) for t in range(1, len(states)))
    # ... and pairs two steps apart do not.
    assert not any(previous_block_matches(states[t - 2: t + 1: 2]) for t in range(2, len(states)))
    every_other = rollout(env, ExpertPolicy("drawer-close-v3"), seed=0, frame_skip=2)
    assert not previous_block_matches(every_other.observations["state"])
    env.close()


# ---------------------------------------------------------------------- gaps
@pytest.mark.metaworld
@pytest.mark.parametrize("frame_skip", [1, 2, 3])
def test_gaps_are_the_same_for_successes_and_failures(tmp_path, frame_skip):
    tasks = ["reach-v3", "drawer-close-v3"]  # calibrated caps 90 and 120: multiples of 1, 2 and 3
    store = collect(tmp_path / "store", tasks, policy="noisy", episodes_per_task=8, seed=5, workers=1,
                    frame_skip=frame_skip, cameras=(), progress=False)
    caps = {t: load_schedule()[t]["max_steps"] for t in tasks}
    gaps = {True: set(), False: set()}
    ran_on = 0
    for record, ep in zip(store.records, store):
        steps, first = ep.meta["frame_steps"], ep.meta["success_step"]
        gaps[ep.success].update(np.diff(steps).tolist())
        assert steps[0] == 0 and steps[-1] == ep.meta["steps"] == len(ep.actions)
        assert steps[-1] % frame_skip == 0 and ep.num_frames == len(steps)
        if ep.success:  # ended on the first stored step at or after the first success
            assert first <= steps[-1] < first + frame_skip
            ran_on += steps[-1] > first
        else:
            assert first is None and steps[-1] == caps[record["provenance"]["task"]]
        assert ep.meta["collection_version"] == COLLECTION_VERSION
        np.testing.assert_array_equal(ep.observations["proprio"], ep.observations["state"][:, :4])
    assert gaps[True] == gaps[False] == {frame_skip}  # both outcomes occurred, with the same gaps
    if frame_skip > 1:
        assert ran_on > 0  # the run-on was exercised


# ---------------------------------------------------------------------- no classifier finds the outcome
TASKS = ["reach-v3", "button-press-v3", "drawer-close-v3", "coffee-push-v3"]  # ~10 s for 240 episodes


@pytest.mark.metaworld
def test_timing_features_cannot_tell_the_outcome():
    frame_skip, per_task = 2, 60
    features, outcomes = [], []
    for task in TASKS:
        env = MetaWorldEnv(task, cameras=(), max_steps=load_schedule()[task]["max_steps"], seed=0)
        policy = NoisyExpertPolicy.calibrated(task)
        wins = 0
        for i in range(per_task):
            ep = rollout(env, policy, seed=episode_seed(0, task, i, namespace="timing-leak"), frame_skip=frame_skip)
            features.append(timing_features(ep.meta["frame_steps"], ep.observations["state"], frame_skip))
            outcomes.append(ep.success)
            wins += ep.success
        env.close()
        assert 0 < wins < per_task, (task, wins)  # mixed outcomes in every task
    outcomes = np.array(outcomes)
    assert len(outcomes) >= 200 and 0.2 < outcomes.mean() < 0.8
    auc = cross_validated_auc(np.array(features), outcomes)
    print(f"timing-only AUC on {len(outcomes)} episodes (frame_skip {frame_skip}): {auc:.3f}")
    assert auc <= 0.6


@pytest.mark.metaworld
def test_the_classifier_finds_the_leak_in_frames_stored_the_old_way():
    """Positive control: the same features and classifier see the outcome when a success could end on a
    short last gap (the storing before the run-on), so the test above would catch it coming back."""
    frame_skip, features, outcomes = 2, [], []
    for task in TASKS[:2]:
        env = MetaWorldEnv(task, cameras=(), max_steps=load_schedule()[task]["max_steps"], seed=0)
        policy = NoisyExpertPolicy.calibrated(task)
        for i in range(60):
            full = rollout(env, policy, seed=episode_seed(0, task, i, namespace="timing-leak"))
            steps, states = stored_the_old_way(full, frame_skip)
            features.append(timing_features(steps, states, frame_skip))
            outcomes.append(full.success)
        env.close()
    auc = cross_validated_auc(np.array(features), np.array(outcomes))
    # Every success whose first success came on an odd step is found (the others look like failures):
    # 0.71 on these 120 episodes, well above the 0.6 the test above allows.
    assert auc > 0.65, auc


# ---------------------------------------------------------------------- caps that would bring it back
def test_caps_not_a_multiple_of_the_frame_skip_are_refused(tmp_path):
    env = MetaWorldEnv("reach-v3", cameras=(), max_steps=91, seed=0)
    with pytest.raises(ValueError, match=r"reach-v3.*max_steps=91 is not a multiple of frame_skip=2"):
        rollout(env, ExpertPolicy("reach-v3"), seed=0, frame_skip=2)
    rollout(env, ExpertPolicy("reach-v3"), seed=0, frame_skip=1)  # every cap is a multiple of 1
    env.close()
    with pytest.raises(ValueError, match=r"task reach-v3: the episode cap 91 \(given as max_steps\)"):
        collect(tmp_path / "a", ["reach-v3"], policy="expert", episodes_per_task=1, workers=1, frame_skip=2,
                cameras=(), max_steps=91, progress=False)
    # button-press-v3's calibrated cap is 100: fine for a frame skip of 2, not of 3.
    with pytest.raises(ValueError, match=r"task button-press-v3: the episode cap 100 \(from the noise schedule\)"):
        collect(tmp_path / "b", ["button-press-v3"], episodes_per_task=1, workers=1, frame_skip=3, cameras=(),
                progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # refused before any store is made

    from evta.envs.calibrate import calibrate, calibrate_task

    with pytest.raises(ValueError, match=r"reach-v3.*--max-steps 91 is not a multiple of --frame-skip 2"):
        calibrate_task("reach-v3", max_steps=91, frame_skip=2)
    with pytest.raises(ValueError, match="multiple"):
        calibrate(["reach-v3"], out=tmp_path / "s.json", max_steps=90, frame_skip=4)
    assert not (tmp_path / "s.json").exists()
