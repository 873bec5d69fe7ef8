"""GRPO for continuous control, compact: group-relative advantages, clipped policy gradient.

Each iteration draws ``groups`` initial states (episode seeds; a seeded reset reproduces the layout)
and rolls the stochastic policy out ``group_size`` times from each. An episode's return under the
chosen reward (``reward_fn(episode) -> [T]``; any reward of :mod:`evta.rl`) is compared with the other
rollouts from the same initial state: ``A = (R − mean_group) / (std_group + ε)`` (0 for a group whose
returns are all equal), and every step of the episode carries its episode's advantage ("episode"
mode, the default: what RLinf's embodied GRPO does). ``advantage="step"`` gives step ``t`` of rollout
``i`` ``A_i(t) = (G_i(t) − mean_{j≠i} G_j(t)) / (std_j R_j + ε)``: its return-to-go against the
leave-one-out mean of the other rollouts' returns-to-go *at the same step* (a rollout that already
ended has 0 to go), scaled by the spread of the group's episode returns ``R_j = G_j(0)``. A per-step
baseline removes what every rollout of the group collects at step ``t`` alike, so a reward that is
negative on every step no longer makes the advantage a clock (pooling returns-to-go over all steps
gave ``corr(A, t) ≈ 1``). The policy then takes ``update_epochs`` passes of the PPO-clipped objective
``−mean(min(ρA, clip(ρ, 1−ε, 1+ε)A))`` with ``ρ = π(a|s) / π_old(a|s)`` over all steps, no critic.

Seeds are shared across arms: group ``n`` of a run (counted over iterations, from ``first_group``)
resets with ``seed_offset + layout_seed·100000 + n`` and rollout ``k`` of it draws its exploration noise
from a generator seeded by that episode seed and ``k``, so two runs that differ only in the reward see
the same layouts and, while their policies agree, the same rollouts.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from evta.config import opt
from evta.data.episode import Episode
from evta.rl.policies import GaussianPolicy

RewardFn = Callable[[Episode], np.ndarray]
CLOSENESS_KEYS = ("obj_to_target", "in_place_reward")
CLOSEST_KEY = "closest_obj_to_target"
"""Episode meta: the least ``obj_to_target`` over the episode's steps (how close it came), beside the end value."""
CLOSENESS_MEASURES = ("closest", "end", "lift")
CLOSENESS = "closest"
"""The documented closeness measure: the closest approach over the episode. An episode of MetaWorld ends at its
first step within the success radius of ``obj_to_target``, so success is a closest-approach criterion and a
failure's closest approach is by how much it missed it; the end value misses a failure that carried the object
near the goal and dropped it. ``"lift"`` is a stage measure for tasks that pick an object up: how high the
first object rose above where it started (MetaWorld's ``state[:, 6]``, its height): a failure that lifted
the object reached a later stage than one that never did, wherever either ended."""
LIFT_HEIGHT = 6
"""The first object's height in MetaWorld's 39-d state."""


@dataclasses.dataclass
class GRPOConfig:
    """Fields with help text are options of ``evta rl`` and the table (``--grpo-<field>``); the others are
    set by the runner."""

    episodes: int = 256
    """Interaction episodes in total (the budget), rounded down to whole iterations (at least one)."""
    group_size: int = opt(8, "GRPO rollouts per initial state (the paper: 8)")
    groups: int = opt(2, "GRPO initial states per iteration")
    clip: float = opt(0.2, "GRPO policy-ratio clipping (the paper: 0.2)")
    update_epochs: int = opt(2, "GRPO passes over each iteration's steps (the paper: 2)")
    minibatch: int = opt(256, "GRPO minibatch size (steps)")
    lr: float = opt(3e-5, "GRPO Adam step size; with exploration σ ≈ 0.1 a 1e-4 step already exceeds the KL "
                          "limit (measured on push-v3)")
    max_grad_norm: float = opt(1.0, "GRPO gradient-norm clip")
    target_kl: float | None = opt(0.02, "GRPO: stop an iteration's updates once the approximate KL to the rollout "
                                        "policy exceeds 1.5x this (a small exploration σ makes ratios sensitive)")
    advantage: str = opt("episode", "GRPO advantages: episode (group-normalised episode returns) or step "
                                    "(returns-to-go against the leave-one-out per-step group baseline, scaled by "
                                    "the spread of episode returns)", choices=("episode", "step"))
    gamma: float = opt(1.0, "GRPO discount of returns-to-go in step mode")
    learn_log_std: bool = opt(True, "GRPO also learns the exploration std")
    seed: int = 0
    """Initialisation and minibatch order; also the layout stream unless ``layout_seed`` is given."""
    layout_seed: int | None = None
    """The stream of training layouts (and exploration noise); None: ``seed``."""
    first_group: int = 0
    """Index of the run's first group in that stream (RLER's rounds continue one stream)."""
    seed_offset: int = 1_000_000
    """Training episodes use seeds ``seed_offset + …``, apart from evaluation seeds."""

    def __post_init__(self) -> None:
        if self.advantage not in ("episode", "step"):
            raise ValueError(f"GRPOConfig.advantage: 'episode' or 'step', got {self.advantage!r}")
        if not 2 <= self.group_size <= 1000:
            raise ValueError("GRPOConfig.group_size must be in [2, 1000] (group-relative advantages; "
                             "rollout k's noise seed is episode_seed·1000 + k)")


def group_seeds(cfg: GRPOConfig) -> list[int]:
    """The episode seed of each group of a run, in order (every rollout of a group resets with it)."""
    layout_seed = cfg.seed if cfg.layout_seed is None else cfg.layout_seed
    iterations = max(1, cfg.episodes // (cfg.group_size * cfg.groups))
    first = cfg.seed_offset + layout_seed * 100_000 + cfg.first_group
    return [first + n for n in range(iterations * cfg.groups)]


def group_advantages(returns: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """``(R − mean) / (std + eps)`` along the last axis (the group); a constant group gives 0."""
    returns = np.asarray(returns, dtype=np.float64)
    mean = returns.mean(axis=-1, keepdims=True)
    std = returns.std(axis=-1, keepdims=True)
    adv = (returns - mean) / (std + eps)
    return np.where(std > eps, adv, 0.0)


def returns_to_go(rewards: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    out = np.zeros(len(rewards), np.float64)
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def step_group_advantages(rewards: list[np.ndarray], gamma: float = 1.0, eps: float = 1e-8) -> list[np.ndarray]:
    """Step-level advantages of one group's rollouts (lists of ``[T_i]`` rewards; lengths may differ).

    ``A_i(t) = (G_i(t) − mean_{j≠i} G_j(t)) / (std_j G_j(0) + eps)``: each step's return-to-go against the
    leave-one-out mean of the other rollouts' returns-to-go at the same step (0 for a rollout that already
    ended: nothing is left to collect), scaled by the population std of the episode returns. A group whose
    episode returns are all equal gives 0 everywhere (as in episode mode).
    """
    if len(rewards) < 2:
        raise ValueError("step_group_advantages: a leave-one-out baseline needs at least 2 rollouts")
    rtg = [returns_to_go(np.asarray(r, np.float64), gamma) for r in rewards]
    horizon = max(len(x) for x in rtg)
    padded = np.zeros((len(rtg), horizon))
    for i, x in enumerate(rtg):
        padded[i, :len(x)] = x
    episode_returns = padded[:, 0]
    std = episode_returns.std()
    if std <= eps:
        return [np.zeros_like(x) for x in rtg]
    others = (padded.sum(axis=0, keepdims=True) - padded) / (len(rtg) - 1)  # leave-one-out mean per step
    adv = (padded - others) / (std + eps)
    return [adv[i, :len(x)] for i, x in enumerate(rtg)]


def clipped_objective(logp_new: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor,
                      clip: float) -> tuple[torch.Tensor, dict[str, float]]:
    """The PPO/GRPO clipped surrogate loss (to minimise) and its diagnostics."""
    ratio = torch.exp(logp_new - logp_old)
    surrogate = torch.minimum(ratio * advantages, ratio.clamp(1 - clip, 1 + clip) * advantages)
    loss = -surrogate.mean()
    clipped = ((ratio - 1).abs() > clip).float().mean()
    return loss, {"clip_fraction": float(clipped), "ratio_mean": float(ratio.mean().detach())}


def sample_episode(env: Any, policy: GaussianPolicy, seed: int, generator: torch.Generator,
                   deterministic: bool = False) -> tuple[Episode, np.ndarray]:
    """One rollout: the stored episode (clipped actions, as executed) and the unclipped samples."""
    key = policy.config.obs_key
    obs, _ = env.reset(seed=int(seed))
    frames: dict[str, list[np.ndarray]] = {k: [v] for k, v in obs.items()}
    raw_actions, success, done = [], False, False
    closest = np.inf
    while not done:
        raw = policy.sample(np.asarray(obs[key], np.float32)[None], deterministic, generator)[0]
        obs, _, terminated, truncated, info = env.step(np.clip(raw, -1, 1))
        for k, v in obs.items():
            frames[k].append(v)
        raw_actions.append(raw)
        success = bool(info.get("success", False))
        if "obj_to_target" in info:
            closest = min(closest, float(info["obj_to_target"]))
        done = terminated or truncated or success
    raw_actions = np.asarray(raw_actions, np.float32)
    task = getattr(env.unwrapped, "instruction", None) or getattr(env.unwrapped, "task", "task")
    meta: dict[str, Any] = {"seed": int(seed), "policy": "grpo"}
    if raw_actions.size:  # the env's own closeness signals at the end (MetaWorld), for within-group metrics
        meta.update({k: float(info[k]) for k in CLOSENESS_KEYS if k in info})
        if np.isfinite(closest):  # and how close the episode came: the least obj_to_target over its steps
            meta[CLOSEST_KEY] = closest
    episode = Episode(task=task, observations={k: np.stack(v) for k, v in frames.items()}, success=success,
                      actions=np.clip(raw_actions, -1, 1), meta=meta)
    return episode, raw_actions


GROUP_NOISE_STRIDE = 1_000
"""Rollout ``k`` of the group on layout seed ``seed`` draws its noise from ``seed·1000 + k`` (so ``k`` < 1000)."""


def noise_seed(seed: int, k: int) -> int:
    """The noise seed of rollout ``k`` of the group that resets with episode seed ``seed``; the group's seed is
    ``noise_seed(seed, k) // GROUP_NOISE_STRIDE``."""
    return int(seed) * GROUP_NOISE_STRIDE + k


def group_rollout(env: Any, policy: GaussianPolicy, seed: int, k: int, generator: torch.Generator
                  ) -> tuple[Episode, np.ndarray]:
    """Rollout ``k`` of the group that resets with episode seed ``seed``: its exploration noise comes from
    ``generator`` reseeded :func:`noise_seed` ``(seed, k)``, so every consumer of grouped rollouts (GRPO, the
    reward table's gate and reward data, RLER's collections) draws the same trajectory for the same (seed, k,
    policy)."""
    generator.manual_seed(noise_seed(seed, k))
    return sample_episode(env, policy, int(seed), generator)


def closeness_of(episode: Episode, measure: str = CLOSENESS) -> float | None:
    """The env's closeness of an episode, larger = closer. ``measure="closest"`` (:data:`CLOSENESS`): how close
    it came, ``−closest_obj_to_target`` (the least MetaWorld ``obj_to_target`` over its steps); ``"end"``:
    ``−obj_to_target`` at its end. Without ``obj_to_target`` either way: ``in_place_reward`` at the end, else
    None (the env reports no closeness). An episode that has the end value but not the closest one was recorded
    before the closest approach was kept: asking it for ``"closest"`` is an error, not the end value.
    ``"lift"``: the first object's greatest height above its start, from the stored MetaWorld ``state``
    (None without one: an episode that stores cameras only)."""
    if measure not in CLOSENESS_MEASURES:
        raise ValueError(f"closeness measure: one of {CLOSENESS_MEASURES}, got {measure!r}")
    if measure == "lift":
        state = episode.observations.get("state")
        if state is None or state.ndim != 2 or state.shape[-1] <= LIFT_HEIGHT:
            return None
        height = np.asarray(state[:, LIFT_HEIGHT], np.float64)
        return float(height.max() - height[0])
    if "obj_to_target" in episode.meta:
        if measure == "end":
            return -float(episode.meta["obj_to_target"])
        if CLOSEST_KEY not in episode.meta:
            where = episode._where() if hasattr(episode, "_where") else f"episode {episode.meta.get('seed')!r}"
            raise ValueError(f"{where}: meta has 'obj_to_target' (the end value) but no '{CLOSEST_KEY}' "
                             "(recorded before the closest approach was kept): re-collect it, or ask for "
                             "closeness 'end'")
        return -float(episode.meta[CLOSEST_KEY])
    if "in_place_reward" in episode.meta:
        return float(episode.meta["in_place_reward"])
    return None


def train_grpo(env: Any, policy: GaussianPolicy, reward_fn: RewardFn, cfg: GRPOConfig,
               on_iteration: Callable[[dict[str, Any], GaussianPolicy], None] | None = None,
               on_group: Callable[[int, list[Episode]], None] | None = None
               ) -> tuple[GaussianPolicy, list[dict[str, Any]]]:
    """Fine-tune ``policy`` (a copy) for ``cfg.episodes`` interaction episodes; returns it and the history.

    ``on_group(seed, episodes)`` sees each group's rollouts as soon as they are sampled (rollout ``k`` drew
    its noise from ``seed·1000 + k``), e.g. to keep them as reward-model data.

    Each history row also says how the reward ranked the iteration's groups (what GRPO acts on):
    ``group_tau_a`` (:func:`evta.eval.metrics.within_group_tau_a` of returns against outcomes) and, where the env
    reports a closeness signal (:func:`closeness_of`, the closest approach), ``group_closeness_spearman`` among each
    group's failures, with the number of groups that counted (None where no group counted), and
    ``failure_ordering`` the same over the groups whose failures differ by at least 1 cm
    (:func:`evta.rl.starts.ordering_of_failures`; ``failure_ordering_end`` by the end value instead);
    ``all_failure_fraction``: the iteration's groups
    whose rollouts all failed (where the sparse outcome gives no signal)."""
    torch.manual_seed(cfg.seed)
    policy = policy.copy()
    params = [p for n, p in policy.named_parameters() if cfg.learn_log_std or n != "log_std"]
    optimizer = torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.95), eps=1e-8)
    order = torch.Generator().manual_seed(cfg.seed)  # minibatch order
    noise = torch.Generator()  # reseeded per rollout (shared across arms)
    seeds = group_seeds(cfg)
    iterations = len(seeds) // cfg.groups
    history, seen = [], 0
    for it in range(iterations):
        t0 = time.time()
        batch = _sample_iteration(env, policy, reward_fn, cfg, seeds[it * cfg.groups:(it + 1) * cfg.groups], noise,
                                  on_group)
        seen += cfg.group_size * cfg.groups
        stats = _update(policy, params, optimizer, order, batch, cfg)
        row = {"iteration": it, "episodes": seen, "train_success": float(np.mean(batch.successes)),
               "train_return": float(np.mean(batch.returns)), "steps": int(len(batch.states)),
               "std": float(policy.log_std.detach().exp().mean()), "seconds": time.time() - t0,
               **batch.group_metrics(cfg.group_size), **stats}
        history.append(row)
        if on_iteration is not None:
            on_iteration(row, policy)
    return policy, history


@dataclasses.dataclass
class _Iteration:
    """One iteration's rollouts as the update reads them, with what the history reports of its groups."""

    states: torch.Tensor
    actions: torch.Tensor
    advantages: torch.Tensor
    successes: list[bool]
    returns: list[float]
    group_ids: list[int]
    closeness: list[float | None]
    closeness_end: list[float | None]

    def group_metrics(self, group_size: int) -> dict[str, Any]:
        from evta.eval.metrics import within_group_closeness_spearman, within_group_tau_a

        tau = within_group_tau_a(self.group_ids, self.returns, self.successes)
        wins = np.asarray(self.successes, dtype=bool).reshape(-1, group_size)
        out = {"group_tau_a": tau.value if tau.groups else None, "group_tau_a_groups": tau.groups,
               "all_failure_fraction": float(np.mean(~wins.any(axis=1)))}
        if all(c is not None for c in self.closeness):
            from evta.rl.starts import ordering_of_failures

            rho = within_group_closeness_spearman(self.group_ids, self.returns, self.successes, self.closeness)
            order = ordering_of_failures(self.group_ids, self.returns, self.successes, self.closeness)
            out.update(group_closeness_spearman=rho.value if rho.groups else None, group_closeness_groups=rho.groups,
                       failure_ordering=order["value"], failure_ordering_groups=order["groups"])
        if all(c is not None for c in self.closeness_end):
            from evta.rl.starts import ordering_of_failures

            end = ordering_of_failures(self.group_ids, self.returns, self.successes, self.closeness_end)
            out.update(failure_ordering_end=end["value"], failure_ordering_end_groups=end["groups"])
        return out


def _sample_iteration(env: Any, policy: GaussianPolicy, reward_fn: RewardFn, cfg: GRPOConfig, seeds: list[int],
                      noise: torch.Generator, on_group: Callable[[int, list[Episode]], None] | None) -> _Iteration:
    """Every group of one iteration: its rollouts, their rewards and each step's advantage."""
    key = policy.config.obs_key
    states, actions, advs, successes, returns_all, group_ids, closeness, closeness_end = [], [], [], [], [], [], [], []
    for seed in seeds:
        group = []
        for k in range(cfg.group_size):
            group.append(group_rollout(env, policy, seed, k, noise))
        if on_group is not None:
            on_group(seed, [ep for ep, _ in group])
        rewards = [np.asarray(reward_fn(ep), np.float64) for ep, _ in group]
        returns = np.array([r.sum() for r in rewards])
        if cfg.advantage == "episode":
            step_adv = [np.full(len(r), a) for r, a in zip(rewards, group_advantages(returns))]
        else:
            step_adv = step_group_advantages(rewards, cfg.gamma)
        for (ep, raw), a in zip(group, step_adv):
            states.append(ep.observations[key][:-1])
            actions.append(raw)
            advs.append(a)
            successes.append(ep.success)
            group_ids.append(seed)
            closeness.append(closeness_of(ep))
            closeness_end.append(closeness_of(ep, "end"))
        returns_all.extend(returns.tolist())
    return _Iteration(torch.as_tensor(np.concatenate(states), dtype=torch.float32),
                      torch.as_tensor(np.concatenate(actions), dtype=torch.float32),
                      torch.as_tensor(np.concatenate(advs), dtype=torch.float32),
                      successes, returns_all, group_ids, closeness, closeness_end)


def _update(policy: GaussianPolicy, params: list[torch.Tensor], optimizer: torch.optim.Optimizer,
            order: torch.Generator, batch: _Iteration, cfg: GRPOConfig) -> dict[str, float]:
    """``update_epochs`` passes of the clipped objective over the iteration's steps, stopped early once the
    approximate KL to the rollout policy passes 1.5 × ``target_kl``."""
    s, a, adv_t = batch.states, batch.actions, batch.advantages
    with torch.no_grad():
        logp_old = policy.log_prob(s, a)
    stats: dict[str, float] = {}
    updates = 0
    for _ in range(cfg.update_epochs):
        perm = torch.randperm(len(s), generator=order)
        for start in range(0, len(s), cfg.minibatch):
            idx = perm[start:start + cfg.minibatch]
            logp = policy.log_prob(s[idx], a[idx])
            with torch.no_grad():
                log_ratio = logp - logp_old[idx]
                approx_kl = float(((log_ratio.exp() - 1) - log_ratio).mean())
            if cfg.target_kl is not None and approx_kl > 1.5 * cfg.target_kl:
                stats["updates"] = updates
                return stats
            loss, stats = clipped_objective(logp, logp_old[idx], adv_t[idx], cfg.clip)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            updates += 1
            stats["loss"] = float(loss.detach())
            stats["approx_kl"] = approx_kl
    stats["updates"] = updates
    return stats
