"""The start rule of the reward comparison: group statistics by hand, the rule's verdicts, and a real scan."""

import numpy as np
import pytest

from evta.data.episode import Episode
from evta.rl.starts import CLOSENESS_RESOLUTION, StartRule, StartScan, group_statistics, scan_starts


def _ep(seed: int, success: bool, obj_to_target: float | None = None, closest: float | None = None) -> Episode:
    """An episode ending ``obj_to_target`` from the goal, at its closest ``closest`` (default: the end)."""
    meta = {"seed": seed}
    if obj_to_target is not None:
        meta["obj_to_target"] = obj_to_target
        meta["closest_obj_to_target"] = obj_to_target if closest is None else closest
    return Episode(task="t", observations={"state": np.zeros((3, 2), np.float32)}, success=success,
                   actions=np.zeros((2, 4), np.float32), meta=meta)


def test_group_statistics_by_hand():
    eps = [
        # group 0: all fail, two failures 5 cm apart -> counts for closeness
        _ep(0, False, 0.10), _ep(0, False, 0.15), _ep(0, False, 0.15),
        # group 1: mixed, its two failures only 1 mm apart -> does not count
        _ep(1, True, 0.0), _ep(1, False, 0.200), _ep(1, False, 0.201),
        # group 2: all succeed
        _ep(2, True, 0.0), _ep(2, True, 0.0), _ep(2, True, 0.0),
        # group 3: all fail, a single failure has closeness -> does not count
        _ep(3, False, 0.3), _ep(3, False), _ep(3, False),
    ]
    s = group_statistics(eps)
    assert s["groups"] == 4 and s["episodes"] == 12
    assert s["stochastic_success"] == pytest.approx(4 / 12)
    assert s["mixed_fraction"] == pytest.approx(1 / 4)
    assert s["all_failure_fraction"] == pytest.approx(2 / 4)
    assert s["all_success_fraction"] == pytest.approx(1 / 4)
    assert s["closeness_groups"] == 1
    # the resolution is what decides group 1: at 1 mm it counts
    assert group_statistics(eps, resolution=0.001)["closeness_groups"] == 2
    assert CLOSENESS_RESOLUTION == 0.01


def test_start_rule_verdicts():
    rule = StartRule(success=(0.03, 0.2), all_failure=0.5, closeness_groups=10)
    ok = {"stochastic_success": 0.1, "all_failure_fraction": 0.6, "closeness_groups": 12}
    assert rule.failures(ok) == []
    assert len(rule.failures({**ok, "stochastic_success": 0.25})) == 1
    assert len(rule.failures({**ok, "stochastic_success": 0.02})) == 1
    assert "all-failure" in rule.failures({**ok, "all_failure_fraction": 0.4})[0]
    assert "closeness" in rule.failures({**ok, "closeness_groups": 9})[0]
    assert len(rule.failures({"stochastic_success": 0.5, "all_failure_fraction": 0.0, "closeness_groups": 0})) == 3


@pytest.mark.slow
def test_scan_starts_on_metaworld():
    """A tiny real scan: BC from expert demos, a gate set of real rollouts; the rows say what they measured."""
    scan = StartScan(task="reach-v3", gate_groups=2, group_size=2, bc_epochs=2, eval_episodes=2, max_steps=20)
    rule = StartRule(success=(0.0, 1.0), all_failure=0.0, closeness_groups=0)  # everything passes
    result = scan_starts(scan, counts=(1, 2), rule=rule)
    assert result["chosen"] == 1 and len(result["rows"]) == 1  # stops at the first passing count
    row = result["rows"][0]
    assert row["groups"] == 2 and row["episodes"] == 4 and row["eval_layouts"] == 2
    strict = StartRule(success=(0.5, 0.6), all_failure=1.1, closeness_groups=99)  # nothing passes
    result = scan_starts(scan, counts=(1, 2), rule=strict)
    assert result["chosen"] is None and all(not r["passes"] and r["fails"] for r in result["rows"])


def test_grpo_history_counts_all_failure_groups():
    """Each GRPO iteration reports the fraction of its groups whose rollouts all failed, as its groups were."""
    import torch

    from evta.envs.metaworld import make_env
    from evta.rl.grpo import GRPOConfig, train_grpo
    from evta.rl.policies import GaussianPolicy, PolicyConfig

    torch.manual_seed(0)
    policy = GaussianPolicy(PolicyConfig(obs_dim=39, act_dim=4, init_log_std=0.0))
    env = make_env("reach-v3", cameras=(), max_steps=40)
    seen: list[list[bool]] = []
    _, history = train_grpo(env, policy, lambda ep: np.zeros(len(ep.actions)), GRPOConfig(
        episodes=16, group_size=4, groups=2), on_group=lambda seed, eps: seen.append([e.success for e in eps]))
    env.close()
    expected = [np.mean([not any(g) for g in seen[i:i + 2]]) for i in range(0, len(seen), 2)]
    assert [row["all_failure_fraction"] for row in history] == pytest.approx(expected)
    assert len(history) == 2


def test_failure_ordering_by_hand():
    from evta.rl.starts import failure_ordering

    eps = [_ep(0, False, 0.30), _ep(0, False, 0.20), _ep(0, False, 0.10), _ep(0, True, 0.0),  # ordered: rho 1
           _ep(1, False, 0.10), _ep(1, False, 0.30),                                           # reversed: rho -1
           _ep(2, False, 0.1000), _ep(2, False, 0.1001)]                                       # within 1 cm: skipped
    # returns grow as the object ends closer in group 0, shrink in group 1
    returns = [-3.0, -2.0, -1.0, 0.0, -1.0, -0.5, -2.0, -1.0]
    out = failure_ordering(eps, returns)
    assert out["groups"] == 2 and out["value"] == pytest.approx(0.0)
    assert out["se"] == pytest.approx(1.0)  # groups at +1 and -1: spread sqrt(2) over sqrt(2) groups
    flat = failure_ordering(eps, [-1.0] * len(eps))  # one return for every failure: 0, not missing
    assert flat["value"] == 0.0 and flat["groups"] == 2
    only0 = failure_ordering(eps[:4], returns[:4])
    assert only0["value"] == pytest.approx(1.0)
    assert failure_ordering(eps[6:], returns[6:]) == {"value": None, "groups": 0, "se": None}
    assert failure_ordering(eps[:4], returns[:4])["se"] is None  # one group: no spread to measure


def test_failure_ordering_by_closest_approach_and_by_end():
    """The closest approach is the documented closeness; the end value stays available. A failure that came
    within 2 cm and ended 30 cm away is the closest of its group by the one and the farthest by the other."""
    from evta.rl.grpo import CLOSENESS, closeness_of
    from evta.rl.starts import failure_ordering

    assert CLOSENESS == "closest"
    dropped = _ep(0, False, 0.30, closest=0.02)
    eps = [dropped, _ep(0, False, 0.20, closest=0.15), _ep(0, False, 0.10, closest=0.10)]
    assert closeness_of(dropped) == pytest.approx(-0.02) and closeness_of(dropped, "end") == pytest.approx(-0.30)
    returns = [-1.0, -3.0, -2.0]  # the reward puts the dropped object first
    assert failure_ordering(eps, returns)["value"] == pytest.approx(1.0)
    assert failure_ordering(eps, returns, closeness="end")["value"] == pytest.approx(-0.5)
    # the closeness groups count differing failures under the measure asked for
    flat_end = [_ep(1, False, 0.20, closest=0.05), _ep(1, False, 0.20, closest=0.15)]
    assert group_statistics(flat_end)["closeness_groups"] == 1
    assert group_statistics(flat_end, closeness="end")["closeness_groups"] == 0
    with pytest.raises(ValueError, match="one of"):
        closeness_of(dropped, "final")


def test_closest_asked_of_an_episode_recorded_without_it_names_the_episode():
    from evta.rl.grpo import closeness_of
    from evta.rl.starts import failure_ordering

    old = Episode(task="t", observations={"state": np.zeros((3, 2), np.float32)}, success=False,
                  actions=np.zeros((2, 4), np.float32), meta={"seed": 7, "obj_to_target": 0.2}, name="gate-000007")
    assert closeness_of(old, "end") == pytest.approx(-0.2)
    with pytest.raises(ValueError, match="gate-000007.*closest_obj_to_target"):
        failure_ordering([old, old], [0.0, 0.0])


def test_rollouts_record_the_closest_approach_over_their_steps():
    """On the real simulator: ``closest_obj_to_target`` is the least ``obj_to_target`` the env reported over the
    episode's steps (replayed from the same seed with the stored actions), the end value is the last one."""
    import torch

    from evta.envs.metaworld import make_env
    from evta.rl.grpo import group_rollout
    from evta.rl.policies import GaussianPolicy, PolicyConfig

    torch.manual_seed(0)
    policy = GaussianPolicy(PolicyConfig(obs_dim=39, act_dim=4, init_log_std=0.0))
    env = make_env("pick-place-v3", cameras=(), max_steps=30)
    try:
        episode, _ = group_rollout(env, policy, 123, 0, torch.Generator())
        env.reset(seed=123)
        seen = [float(env.step(a)[4]["obj_to_target"]) for a in episode.actions]
    finally:
        env.close()
    assert len(seen) == 30 and np.ptp(seen) > 0  # the random arm moved the puck, or at least the env's reading
    assert episode.meta["closest_obj_to_target"] == pytest.approx(min(seen), abs=0)
    assert episode.meta["obj_to_target"] == pytest.approx(seen[-1], abs=0)


def test_failures_within_the_resolution_tie_inside_a_group():
    """Five failures never touched the puck (closest approach 30 cm, micrometres apart) and one came within
    5 cm. A reward that gives the near miss the highest return orders the group; how it orders the five
    untouched ones is jitter. Untied, that jitter decides the score; tied, it does not."""
    from evta.eval.metrics import resolution_levels
    from evta.rl.starts import failure_ordering

    untouched = [0.300001, 0.300004, 0.300002, 0.300005, 0.300003]
    eps = [_ep(0, False, 0.3, closest=d) for d in untouched] + [_ep(0, False, 0.3, closest=0.05)]
    returns = [-5.0, -4.0, -3.0, -2.0, -1.0, 0.0]  # the near miss first; the others against their jitter
    tied = failure_ordering(eps, returns)
    untied = failure_ordering(eps, returns, ties=False)
    # tied: ranks of closeness 1,1,1,1,1 (average 3) and 6; the returns' ranks 1..6 -> Pearson of those
    closeness_ranks = np.array([3.0] * 5 + [6.0])
    expected = np.corrcoef(closeness_ranks, np.arange(1, 7))[0, 1]
    assert tied["groups"] == untied["groups"] == 1
    assert tied["value"] == pytest.approx(expected)
    assert untied["value"] < tied["value"]  # the jitter, ordered against the returns, pulls the untied score down
    # levels link gaps below the resolution (transitively) and start a new one at a gap of at least it
    assert resolution_levels([0.10, 0.105, 0.112, 0.13, 0.5], 0.01).tolist() == [0, 0, 0, 1, 2]
    assert resolution_levels([0.3, 0.1, 0.2], 0.0).tolist() == [2, 0, 1]
    with pytest.raises(ValueError, match="resolution"):
        resolution_levels([0.1], -1.0)


def test_lift_is_the_objects_greatest_height_above_its_start_and_the_rule_can_ask_for_it():
    """``lift`` orders failures by the stage they reached (the object lifted or not), wherever they ended; a rule
    asking for failures that differ in lift counts them under that measure, and refuses statistics of another."""
    from evta.rl.grpo import LIFT_HEIGHT, closeness_of
    from evta.rl.starts import failure_ordering

    def lifted(seed: int, heights, end: float) -> Episode:
        state = np.zeros((len(heights), 39), np.float32)
        state[:, LIFT_HEIGHT] = heights
        return Episode(task="t", observations={"state": state}, success=False, actions=np.zeros((len(heights) - 1, 4),
                       np.float32), meta={"seed": seed, "obj_to_target": end, "closest_obj_to_target": end})

    carried = lifted(0, [0.02, 0.10, 0.02], 0.30)  # lifted 8 cm, dropped, ended far
    never = lifted(0, [0.02, 0.021, 0.02], 0.20)  # never lifted, ended nearer
    assert closeness_of(carried, "lift") == pytest.approx(0.08) and closeness_of(never, "lift") == pytest.approx(0.001)
    assert closeness_of(_ep(0, False, 0.1), "lift") is None  # a 2-d state is not MetaWorld's
    returns = [-1.0, -2.0]  # the reward puts the lifted one first
    assert failure_ordering([carried, never], returns, closeness="lift")["value"] == pytest.approx(1.0)
    assert failure_ordering([carried, never], returns)["value"] == pytest.approx(-1.0)  # by the closest approach
    flat = [lifted(1, [0.02, 0.025, 0.02], 0.10), lifted(1, [0.02, 0.02, 0.02], 0.30)]  # 20 cm apart, lifts 5 mm
    rule = StartRule(success=(0.0, 1.0), all_failure=0.0, closeness_groups=2, closeness="lift")
    stats = group_statistics([carried, never, *flat], closeness="lift")
    assert stats["closeness_groups"] == 1 and group_statistics([carried, never, *flat])["closeness_groups"] == 2
    assert rule.failures(stats) == ["groups with failures of differing closeness (lift) 1 < 2"]
    assert "differing closeness (lift)" in rule.describe()
    with pytest.raises(ValueError, match="'closest'.*'lift'"):
        rule.failures(group_statistics([carried, never]))
