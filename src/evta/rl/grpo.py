"""GRPO for continuous control, compact: group-relative advantages, clipped policy gradient.

Each iteration draws ``groups`` initial states (episode seeds; a seeded reset reproduces the layout)
and rolls the stochastic policy out ``group_size`` times from each. An episode's return under the
chosen reward (``reward_fn(episode) -> [T]``; any reward of :mod:`evta.rl`) is compared with the other
rollouts from the same initial state: ``A = (R − mean_group) / (std_group + ε)`` (0 for a group whose
returns are all equal), and every step of the episode carries its episode's advantage ("episode"
mode, as in GRPO). ``advantage="step"`` instead normalises each step's return-to-go by the group's
return-to-go statistics. The policy then takes ``update_epochs`` passes of the PPO-clipped objective
``−mean(min(ρA, clip(ρ, 1−ε, 1+ε)A))`` with ``ρ = π(a|s) / π_old(a|s)`` over all steps, no critic.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from ..episode import Episode
from .policies import GaussianPolicy

RewardFn = Callable[[Episode], np.ndarray]


@dataclasses.dataclass
class GRPOConfig:
    episodes: int = 256
    """Interaction episodes in total (the budget), rounded down to whole iterations."""
    group_size: int = 8
    """Rollouts per initial state (the paper: 8)."""
    groups: int = 2
    """Initial states per iteration."""
    clip: float = 0.2
    """Policy-ratio clipping (the paper: 0.2 / 0.2)."""
    update_epochs: int = 2
    """Passes over each iteration's steps (the paper: 2)."""
    minibatch: int = 256
    lr: float = 3e-5
    """Adam step size; with σ ≈ 0.1 a 1e-4 step already exceeds the KL limit (measured on push-v3)."""
    max_grad_norm: float = 1.0
    target_kl: float | None = 0.02
    """Stop an iteration's updates once the approximate KL to the rollout policy exceeds 1.5× this
    (a small exploration σ makes ratios sensitive: without it a few Adam steps collapse the BC policy)."""
    advantage: str = "episode"
    """``episode`` (group-normalised returns) or ``step`` (group-normalised returns-to-go)."""
    gamma: float = 1.0
    """Discount of returns-to-go in ``step`` mode."""
    learn_log_std: bool = True
    seed: int = 0
    seed_offset: int = 1_000_000
    """Training episodes use seeds ``seed_offset + …``, apart from evaluation seeds."""

    def __post_init__(self) -> None:
        if self.advantage not in ("episode", "step"):
            raise ValueError(f"GRPOConfig.advantage: 'episode' or 'step', got {self.advantage!r}")
        if self.group_size < 2:
            raise ValueError("GRPOConfig.group_size must be >= 2 for group-relative advantages")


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
    """Returns-to-go of each rollout of one group, normalised by the group's pooled statistics."""
    rtg = [returns_to_go(r, gamma) for r in rewards]
    pooled = np.concatenate(rtg)
    std = pooled.std()
    if std <= eps:
        return [np.zeros_like(x) for x in rtg]
    return [(x - pooled.mean()) / (std + eps) for x in rtg]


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
    while not done:
        raw = policy.sample(np.asarray(obs[key], np.float32)[None], deterministic, generator)[0]
        obs, _, terminated, truncated, info = env.step(np.clip(raw, -1, 1))
        for k, v in obs.items():
            frames[k].append(v)
        raw_actions.append(raw)
        success = bool(info.get("success", False))
        done = terminated or truncated or success
    raw_actions = np.asarray(raw_actions, np.float32)
    task = getattr(env.unwrapped, "instruction", None) or getattr(env.unwrapped, "task", "task")
    episode = Episode(task=task, observations={k: np.stack(v) for k, v in frames.items()}, success=success,
                      actions=np.clip(raw_actions, -1, 1), meta={"seed": int(seed), "policy": "grpo"})
    return episode, raw_actions


def train_grpo(env: Any, policy: GaussianPolicy, reward_fn: RewardFn, cfg: GRPOConfig,
               on_iteration: Callable[[dict[str, Any], GaussianPolicy], None] | None = None
               ) -> tuple[GaussianPolicy, list[dict[str, Any]]]:
    """Fine-tune ``policy`` (a copy) for ``cfg.episodes`` interaction episodes; returns it and the history."""
    torch.manual_seed(cfg.seed)
    policy = policy.copy()
    params = [p for n, p in policy.named_parameters() if cfg.learn_log_std or n != "log_std"]
    opt = torch.optim.Adam(params, lr=cfg.lr, betas=(0.9, 0.95), eps=1e-8)
    gen = torch.Generator().manual_seed(cfg.seed)
    per_iter = cfg.group_size * cfg.groups
    iterations = max(1, cfg.episodes // per_iter)
    history, seen = [], 0
    key = policy.config.obs_key
    for it in range(iterations):
        t0 = time.time()
        states, actions, advs, successes, returns_all = [], [], [], [], []
        for g in range(cfg.groups):
            seed = cfg.seed_offset + cfg.seed * 100_000 + it * cfg.groups + g
            group = [sample_episode(env, policy, seed, gen) for _ in range(cfg.group_size)]
            rewards = [np.asarray(reward_fn(ep), np.float64) for ep, _ in group]
            returns = np.array([r.sum() for r in rewards])
            if cfg.advantage == "episode":
                adv = group_advantages(returns)
                step_adv = [np.full(len(r), a) for r, a in zip(rewards, adv)]
            else:
                step_adv = step_group_advantages(rewards, cfg.gamma)
            for (ep, raw), a in zip(group, step_adv):
                states.append(ep.observations[key][:-1])
                actions.append(raw)
                advs.append(a)
                successes.append(ep.success)
            returns_all.extend(returns.tolist())
        seen += per_iter
        s = torch.as_tensor(np.concatenate(states), dtype=torch.float32)
        a = torch.as_tensor(np.concatenate(actions), dtype=torch.float32)
        adv_t = torch.as_tensor(np.concatenate(advs), dtype=torch.float32)
        with torch.no_grad():
            logp_old = policy.log_prob(s, a)
        stats: dict[str, float] = {}
        updates, stopped = 0, False
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(len(s), generator=gen)
            for start in range(0, len(s), cfg.minibatch):
                idx = perm[start:start + cfg.minibatch]
                logp = policy.log_prob(s[idx], a[idx])
                with torch.no_grad():
                    log_ratio = logp - logp_old[idx]
                    approx_kl = float(((log_ratio.exp() - 1) - log_ratio).mean())
                if cfg.target_kl is not None and approx_kl > 1.5 * cfg.target_kl:
                    stopped = True
                    break
                loss, stats = clipped_objective(logp, logp_old[idx], adv_t[idx], cfg.clip)
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                opt.step()
                updates += 1
                stats["loss"] = float(loss.detach())
                stats["approx_kl"] = approx_kl
            if stopped:
                break
        stats["updates"] = updates
        row = {"iteration": it, "episodes": seen, "train_success": float(np.mean(successes)),
               "train_return": float(np.mean(returns_all)), "steps": int(len(s)),
               "std": float(policy.log_std.detach().exp().mean()), "seconds": time.time() - t0, **stats}
        history.append(row)
        if on_iteration is not None:
            on_iteration(row, policy)
    return policy, history
