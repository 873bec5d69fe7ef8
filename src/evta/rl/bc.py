"""Behaviour cloning: the few-shot start policy (the paper's SFT idea) from a handful of expert demos.

``train_bc`` regresses the Gaussian policy's mean on expert actions (MSE, actions clipped to [−1, 1]).
With few demonstrations and a short schedule the clone succeeds sometimes, not always, which leaves the
room for RL the comparison needs; ``evta rl`` records the start policy's measured success.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from evta.data.episode import Episode
from evta.rl.policies import GaussianPolicy, PolicyConfig


@dataclasses.dataclass
class BCConfig:
    epochs: int = 200
    """Passes over the demonstration transitions."""
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.0
    seed: int = 0
    hidden: tuple[int, ...] = (256, 256)
    init_log_std: float = -2.3
    """log σ the fine-tuning algorithms start exploring with (BC itself fits the mean only)."""


def transitions(episodes: Sequence[Episode], obs_key: str = "state") -> tuple[np.ndarray, np.ndarray]:
    """``(states [N, D], actions [N, A])`` of every step of episodes that store every step."""
    states, actions = [], []
    for ep in episodes:
        if ep.actions is None:
            raise ValueError(f"{ep._where()}: field 'actions': behaviour cloning needs recorded actions")
        if ep.frame_skip != 1:
            raise ValueError(f"{ep._where()}: field 'frame_skip': BC needs every step stored, got {ep.frame_skip}")
        if obs_key not in ep.observations:
            raise ValueError(f"{ep._where()}: field 'observations': no {obs_key!r} vector for the policy")
        states.append(ep.observations[obs_key][:-1])
        actions.append(ep.actions)
    if not states:
        raise ValueError("behaviour cloning: no episodes given")
    return np.concatenate(states).astype(np.float32), np.clip(np.concatenate(actions), -1, 1).astype(np.float32)


def train_bc(states: np.ndarray, actions: np.ndarray, cfg: BCConfig | None = None,
             policy: GaussianPolicy | None = None) -> tuple[GaussianPolicy, list[float]]:
    """Fit the policy mean to ``actions``; returns the policy and the per-epoch mean loss."""
    cfg = cfg or BCConfig()
    states = np.asarray(states, np.float32)
    actions = np.asarray(actions, np.float32)
    if states.ndim != 2 or actions.ndim != 2 or len(states) != len(actions):
        raise ValueError(f"train_bc: need states [N, D] and actions [N, A], got {states.shape} and {actions.shape}")
    torch.manual_seed(cfg.seed)
    if policy is None:
        policy = GaussianPolicy(PolicyConfig(obs_dim=states.shape[1], act_dim=actions.shape[1],
                                             hidden=cfg.hidden, init_log_std=cfg.init_log_std))
        policy.fit_normalizer(states)
    opt = torch.optim.Adam([p for n, p in policy.named_parameters() if n != "log_std"], lr=cfg.lr,
                           weight_decay=cfg.weight_decay)
    s = torch.as_tensor(states)
    a = torch.as_tensor(actions)
    gen = torch.Generator().manual_seed(cfg.seed)
    history = []
    for _ in range(cfg.epochs):
        perm = torch.randperm(len(s), generator=gen)
        total, count = 0.0, 0
        for start in range(0, len(s), cfg.batch_size):
            idx = perm[start:start + cfg.batch_size]
            loss = ((policy(s[idx]) - a[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        history.append(total / count)
    return policy, history


def collect_demos(task: str, num_demos: int, seed: int = 0, max_steps: int | None = None,
                  layout_seed: int = 0, env=None) -> list[Episode]:
    """``num_demos`` scripted-expert episodes (state only) on MetaWorld, episode seeds ``seed …``.

    ``env``: an existing env of that task to use (every episode starts with a seeded reset)."""
    from evta.envs.metaworld import make_env
    from evta.envs.policies import ExpertPolicy, rollout

    own = env is None
    env = make_env(task, cameras=(), max_steps=max_steps, seed=layout_seed) if own else env
    try:
        expert = ExpertPolicy(task)
        return [rollout(env, expert, seed=seed + i, max_steps=max_steps) for i in range(num_demos)]
    finally:
        if own:
            env.close()


def clone_demos(demos: Sequence[Episode], cfg: BCConfig | None = None) -> tuple[GaussianPolicy, dict]:
    """BC on the successful demos (on all of them when none succeeded), with how many transitions it saw
    and its last epoch's loss."""
    states, actions = transitions([d for d in demos if d.success] or demos)
    policy, history = train_bc(states, actions, cfg)
    return policy, {"transitions": int(len(states)), "final_loss": history[-1]}


def bc_policy(task: str, num_demos: int, cfg: BCConfig | None = None, demo_seed: int = 0,
              max_steps: int | None = None, env=None) -> tuple[GaussianPolicy, dict]:
    """The few-shot start policy for a MetaWorld task, with what it was trained on."""
    demos = collect_demos(task, num_demos, seed=demo_seed, max_steps=max_steps, env=env)
    policy, fit = clone_demos(demos, cfg)
    info = {"num_demos": num_demos, "demo_successes": sum(d.success for d in demos), **fit, "demo_seed": demo_seed}
    return policy, info
