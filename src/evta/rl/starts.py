"""Few-shot start policies for the reward comparison, and the written rule that accepts one.

A learned dense reward can only matter to group-relative RL where the sparse outcome gives little to
learn from: groups whose rollouts all fail. What the dense reward then passes on is how it orders those
failures, so a start is only useful if its failures differ in how close they came. :class:`StartRule`
writes that down; :func:`scan_starts` clones a BC start from 1, 2, 3, … expert demos and measures each
on a gate set (``groups`` fresh layouts × ``group_size`` stochastic rollouts at the RL's exploration σ)
until one passes.

Closeness of an episode is how close it came (:func:`evta.rl.grpo.closeness_of`, :data:`evta.rl.grpo.CLOSENESS`:
MetaWorld's ``obj_to_target``, the object's distance to its goal, at its least over the episode, negated; an
episode succeeds at its first step within the success radius, so this is by how much a failure missed). Every
function here also takes ``closeness="end"``: the distance at the episode's end. Two failures *differ* in
closeness when their closeness is at least :data:`CLOSENESS_RESOLUTION` apart (1 cm): objects that the
policy never touched still jitter by micrometres, and ordering those is ordering noise.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Hashable, Sequence
from typing import Any

import numpy as np

from evta.data.episode import Episode
from evta.rl.grpo import CLOSENESS

CLOSENESS_RESOLUTION = 0.01
"""Least difference of closeness (metres of ``obj_to_target``) that counts two failures as differing."""


def _seed_group(episode: Episode) -> Hashable:
    return int(episode.meta["seed"])


def group_statistics(episodes: Sequence[Episode], group_of: Callable[[Episode], Hashable] = _seed_group,
                     resolution: float = CLOSENESS_RESOLUTION, closeness: str = CLOSENESS) -> dict[str, Any]:
    """Outcome structure of grouped rollouts: stochastic success, the fractions of groups that are mixed,
    all-failure and all-success, and ``closeness_groups``: groups holding two failures whose closeness
    (``closeness``, a measure of :func:`evta.rl.grpo.closeness_of`) differs by at least ``resolution`` (where
    a failure ordering can be measured)."""
    groups: dict[Hashable, list[Episode]] = {}
    for ep in episodes:
        groups.setdefault(group_of(ep), []).append(ep)
    if not groups:
        raise ValueError("group_statistics: no episodes")
    mixed = all_fail = all_success = 0
    for members in groups.values():
        wins = sum(bool(ep.success) for ep in members)
        mixed += 0 < wins < len(members)
        all_fail += wins == 0
        all_success += wins == len(members)
    ordered = failure_ordering(episodes, np.zeros(len(episodes)), group_of, resolution, closeness)["groups"]
    n = len(groups)
    return {"groups": n, "episodes": len(episodes),
            "stochastic_success": float(np.mean([bool(ep.success) for ep in episodes])),
            "mixed_fraction": mixed / n, "all_failure_fraction": all_fail / n,
            "all_success_fraction": all_success / n, "closeness_groups": int(ordered),
            "closeness_resolution": resolution, "closeness": closeness}


@dataclasses.dataclass(frozen=True)
class StartRule:
    """When a start policy is in the regime where a dense reward can matter."""

    success: tuple[float, float] = (0.03, 0.20)
    """Band of the start's stochastic success at the exploration σ, on the gate set."""
    all_failure: float = 0.5
    """Least fraction of the gate's groups whose rollouts all fail."""
    closeness_groups: int = 10
    """Least number of the gate's groups holding two failures of differing closeness."""
    closeness: str = CLOSENESS
    """The closeness measure the failures must differ in (:data:`evta.rl.grpo.CLOSENESS_MEASURES`): the closest
    approach (the default), or ``"lift"``, a stage measure for pick tasks (failures that lifted the object and
    failures that never did)."""

    def failures(self, stats: dict[str, Any]) -> list[str]:
        """Why ``stats`` (of :func:`group_statistics`) misses the rule; empty when it passes."""
        lo, hi = self.success
        out = []
        if not lo <= stats["stochastic_success"] <= hi:
            out.append(f"stochastic success {stats['stochastic_success']:.3f} outside [{lo}, {hi}]")
        if stats["all_failure_fraction"] < self.all_failure:
            out.append(f"all-failure groups {stats['all_failure_fraction']:.2f} < {self.all_failure}")
        if stats.get("closeness", CLOSENESS) != self.closeness:
            raise ValueError(f"StartRule: the statistics count failures differing in {stats.get('closeness')!r}, "
                             f"the rule asks for {self.closeness!r}")
        if stats["closeness_groups"] < self.closeness_groups:
            out.append(f"groups with failures of differing {self._measure} {stats['closeness_groups']} < "
                       f"{self.closeness_groups}")
        return out

    @property
    def _measure(self) -> str:
        return "closeness" if self.closeness == CLOSENESS else f"closeness ({self.closeness})"

    def describe(self) -> str:
        lo, hi = self.success
        return (f"stochastic success in [{lo:.0%}, {hi:.0%}], at least {self.all_failure:.0%} of groups all-failure, "
                f"at least {self.closeness_groups} groups with two failures of differing {self._measure} "
                f"(≥ {CLOSENESS_RESOLUTION * 100:.0f} cm apart)")


def grouped_rollouts(env: Any, policy: Any, first_seed: int, groups: int, group_size: int) -> list[Episode]:
    """``groups`` layouts × ``group_size`` stochastic rollouts of a :class:`~evta.rl.policies.GaussianPolicy`:
    group ``g`` resets with seed ``first_seed + g`` and its rollout ``k`` draws its noise from a generator
    seeded ``seed·1000 + k``, as GRPO draws its groups."""
    import torch

    from evta.rl.grpo import group_rollout

    gen = torch.Generator()
    out = []
    for g in range(groups):
        seed = first_seed + g
        for k in range(group_size):
            episode, _ = group_rollout(env, policy, seed, k, gen)
            episode.meta.update(group=seed, rollout=k)
            out.append(episode)
    return out


@dataclasses.dataclass
class StartScan:
    """What :func:`scan_starts` measures of each candidate demo count."""

    task: str
    sigma: float = 0.2
    gate_groups: int = 16
    group_size: int = 8
    max_steps: int = 150
    bc_epochs: int = 100
    gate_seed: int = 4_000_000
    eval_episodes: int = 100
    eval_seed: int = 10_000
    layouts: str = "fresh"
    """Layouts of the gate set and the deterministic evaluation (the BC demos stay on MT1's)."""


def measure_start(scan: StartScan, num_demos: int, rule: StartRule = StartRule()) -> dict[str, Any]:
    """One candidate: the BC start from ``num_demos`` demos, its deterministic success on ``eval_episodes``
    fresh layouts, its gate statistics at ``sigma`` and the rule's verdict."""
    from evta.envs.metaworld import make_env
    from evta.rl.bc import BCConfig, bc_policy
    from evta.rl.policies import evaluate_policy

    demo_env = make_env(scan.task, cameras=(), max_steps=scan.max_steps)
    env = make_env(scan.task, cameras=(), max_steps=scan.max_steps, layouts=scan.layouts)
    try:
        policy, info = bc_policy(scan.task, num_demos, BCConfig(epochs=scan.bc_epochs), max_steps=scan.max_steps,
                                 env=demo_env)
        det = evaluate_policy(env, policy, range(scan.eval_seed, scan.eval_seed + scan.eval_episodes))
        gate = grouped_rollouts(env, policy.with_std(scan.sigma), scan.gate_seed, scan.gate_groups, scan.group_size)
    finally:
        env.close()
        demo_env.close()
    stats = group_statistics(gate, closeness=rule.closeness)
    reasons = rule.failures(stats)
    return {"task": scan.task, "num_demos": num_demos, "demo_successes": info["demo_successes"],
            "deterministic_success": det["success_rate"], "eval_layouts": det["layouts"], **stats,
            "passes": not reasons, "fails": reasons}


def scan_starts(scan: StartScan, counts: Sequence[int] = (1, 2, 3, 5, 8), rule: StartRule = StartRule(),
                log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Candidates in increasing demo count until one passes ``rule`` (or a start already succeeds above the
    band, beyond which more demos only succeed more); ``chosen`` is the passing count or None."""
    rows = []
    for n in counts:
        row = measure_start(scan, n, rule)
        rows.append(row)
        if log:
            log(f"{scan.task} {n} demos: deterministic {row['deterministic_success']:.2f}, stochastic "
                f"{row['stochastic_success']:.3f}, all-failure {row['all_failure_fraction']:.2f}, closeness groups "
                f"{row['closeness_groups']}: " + ("passes" if row["passes"] else "; ".join(row["fails"])))
        if row["passes"] or row["stochastic_success"] > rule.success[1]:
            break
    chosen = next((r["num_demos"] for r in rows if r["passes"]), None)
    return {"task": scan.task, "scan": dataclasses.asdict(scan), "rule": dataclasses.asdict(rule),
            "rows": rows, "chosen": chosen}


def failure_ordering(episodes: Sequence[Episode], returns: Sequence[float],
                     group_of: Callable[[Episode], Hashable] = _seed_group,
                     resolution: float = CLOSENESS_RESOLUTION, closeness: str = CLOSENESS,
                     ties: bool = True) -> dict[str, Any]:
    """How a reward orders failures by how close they came: among each group's failures, Spearman of the
    episode returns with the closeness (``closeness``: ``"closest"``, the closest approach over the episode,
    or ``"end"``, the end value; :func:`evta.rl.grpo.closeness_of`), averaged over the groups whose failures
    differ in closeness by at least ``resolution`` (the groups :func:`group_statistics` counts); ``value``
    None where no group counts. A reward that gives every failure of a group the same return scores 0 there.
    ``ties`` (the default): inside a group, failures whose closeness values are linked by gaps below
    ``resolution`` share a rank (they do not differ, so their jitter is not ordered); False ranks every
    failure by its exact closeness."""
    from evta.rl.grpo import closeness_of

    if len(returns) != len(episodes):
        raise ValueError(f"failure_ordering: {len(episodes)} episodes but {len(returns)} returns")
    return ordering_of_failures([group_of(ep) for ep in episodes], returns, [bool(ep.success) for ep in episodes],
                                [closeness_of(ep, closeness) for ep in episodes], resolution, ties)


def ordering_of_failures(group_ids: Sequence[Hashable], returns: Sequence[float], successes: Sequence[bool],
                         closeness: Sequence[float | None], resolution: float = CLOSENESS_RESOLUTION,
                         ties: bool = True) -> dict[str, Any]:
    """:func:`failure_ordering` on columns (one entry per episode; a closeness of None leaves the episode out):
    :func:`evta.eval.metrics.within_group_closeness_spearman` at the closeness resolution (with ``ties``, also
    its ``tie_below``). ``se``: the standard error of the mean over the counted groups (their spread over
    √groups; None below two groups)."""
    from evta.eval.metrics import within_group_closeness_spearman

    rows = [i for i, c in enumerate(closeness) if c is not None]
    ids = [group_ids[i] for i in rows]
    cols = ([float(returns[i]) for i in rows], [bool(successes[i]) for i in rows], [float(closeness[i]) for i in rows])
    tie_below = resolution if ties else 0.0
    score = within_group_closeness_spearman(ids, *cols, min_spread=resolution, tie_below=tie_below)
    per_group = []
    for g in dict.fromkeys(ids):
        mine = [j for j, x in enumerate(ids) if x == g]
        one = within_group_closeness_spearman([g] * len(mine), *[[c[j] for j in mine] for c in cols],
                                              min_spread=resolution, tie_below=tie_below)
        if one.groups:
            per_group.append(float(one.value))
    se = float(np.std(per_group, ddof=1) / np.sqrt(len(per_group))) if len(per_group) > 1 else None
    return {"value": float(score.value) if score.groups else None, "groups": score.groups, "se": se}
