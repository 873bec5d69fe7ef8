"""The policy network shared by BC, GRPO, IQL and (through its weights) stable-baselines3's PPO.

A Gaussian MLP on the state vector: ``mean = head(tanh-MLP((s − μ) / σ))``, a state-independent
``log_std``; actions are clipped to the action box [−1, 1] when executed. The layout is exactly SB3's
``MlpPolicy`` actor (``mlp_extractor.policy_net`` + ``action_net`` + ``log_std``) with ``activation_fn
= nn.Tanh``, so the weights move between the two without change; the state normalisation is folded into
the first layer when exported (:func:`to_sb3`).

Checkpoints: ``policy.safetensors`` + ``policy.json`` (config), no pickles.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from evta.results import write_json

POLICY_FORMAT = "evta-policy"
POLICY_VERSION = 1


@dataclasses.dataclass
class PolicyConfig:
    obs_dim: int
    """State dimension (39 on MetaWorld)."""
    act_dim: int
    """Action dimension (4 on MetaWorld)."""
    hidden: tuple[int, ...] = (256, 256)
    """Hidden layer widths of the tanh MLP."""
    init_log_std: float = -2.3
    """Initial log standard deviation of the Gaussian (exploration of the fine-tuning algorithms)."""
    obs_key: str = "state"
    """Observation key the policy reads from dict observations."""

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.obs_dim < 1 or self.act_dim < 1 or not self.hidden:
            raise ValueError(f"PolicyConfig: bad sizes obs_dim={self.obs_dim} act_dim={self.act_dim} "
                             f"hidden={self.hidden}")


class GaussianPolicy(nn.Module):
    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        width = config.obs_dim
        for h in config.hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        self.policy_net = nn.Sequential(*layers)
        self.action_net = nn.Linear(width, config.act_dim)
        self.log_std = nn.Parameter(torch.full((config.act_dim,), float(config.init_log_std)))
        self.register_buffer("obs_mean", torch.zeros(config.obs_dim))
        self.register_buffer("obs_std", torch.ones(config.obs_dim))

    # ---------------------------------------------------------------- torch API
    @torch.no_grad()
    def fit_normalizer(self, states: np.ndarray) -> None:
        self.obs_mean.copy_(torch.as_tensor(states.mean(0), dtype=torch.float32))
        self.obs_std.copy_(torch.as_tensor(np.maximum(states.std(0), 1e-3), dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The action mean (before clipping)."""
        obs = obs.to(self.obs_mean.dtype)
        return self.action_net(self.policy_net((obs - self.obs_mean) / self.obs_std))

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self(obs)
        return torch.distributions.Normal(mean, self.log_std.exp().expand_as(mean))

    def log_prob(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Log density of (unclipped) actions, summed over action dimensions: ``[B]``."""
        return self.distribution(obs).log_prob(actions).sum(-1)

    # ---------------------------------------------------------------- numpy API (rollouts)
    @torch.no_grad()
    def sample(self, states: np.ndarray, deterministic: bool, generator: torch.Generator | None = None
               ) -> np.ndarray:
        """Unclipped actions ``[B, A]`` (the sample the log-probabilities refer to)."""
        obs = torch.as_tensor(np.asarray(states, np.float32))
        mean = self(obs)
        if deterministic:
            return mean.numpy()
        noise = torch.randn(mean.shape, generator=generator)
        return (mean + noise * self.log_std.exp()).numpy()

    def with_std(self, sigma: float) -> GaussianPolicy:
        """A copy exploring with standard deviation ``sigma`` on every action dimension (the mean unchanged)."""
        if not (math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"exploration sigma must be a positive number, got {sigma!r}")
        policy = self.copy()
        with torch.no_grad():
            policy.log_std.fill_(math.log(sigma))
        return policy

    def as_env_policy(self, deterministic: bool = True, name: str = "bc") -> EnvPolicy:
        return EnvPolicy(self, deterministic=deterministic, name=name)

    # ---------------------------------------------------------------- save / load
    def save_pretrained(self, directory: str | os.PathLike, extra: dict[str, Any] | None = None) -> Path:
        from safetensors.torch import save

        from evta.data.store import write_atomic

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        header = {"format": POLICY_FORMAT, "version": POLICY_VERSION,
                  "config": {**dataclasses.asdict(self.config), "hidden": list(self.config.hidden)},
                  **(extra or {})}
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        write_atomic(directory / "policy.safetensors", save(tensors, metadata={"evta": json.dumps(header)}))
        write_json(directory / "policy.json", header, indent=2)
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike) -> GaussianPolicy:
        from safetensors import safe_open
        from safetensors.torch import load_file

        path = Path(directory) / "policy.safetensors"
        if not path.exists():
            raise FileNotFoundError(f"{path}: no policy checkpoint")
        with safe_open(str(path), "pt") as fh:
            header = json.loads((fh.metadata() or {}).get("evta", "{}"))
        if header.get("format") != POLICY_FORMAT:
            raise ValueError(f"{path}: not an evta policy checkpoint")
        if header.get("version") != POLICY_VERSION:
            raise ValueError(f"{path}: policy format version {header.get('version')}, this evta reads "
                             f"{POLICY_VERSION}")
        policy = cls(PolicyConfig(**header["config"]))
        policy.load_state_dict(load_file(str(path)))
        return policy

    def copy(self) -> GaussianPolicy:
        import copy

        return copy.deepcopy(self)


class EnvPolicy:
    """Adapter to :class:`evta.envs.policies.Policy` (dict observations in, clipped float32 action out)."""

    def __init__(self, net: GaussianPolicy, deterministic: bool = True, name: str = "bc"):
        self.net, self.deterministic, self.name = net, deterministic, name
        self._gen = torch.Generator().manual_seed(0)

    def reset(self, seed: int) -> None:
        self._gen.manual_seed(int(seed))

    def act(self, obs: dict[str, np.ndarray] | np.ndarray) -> np.ndarray:
        state = obs[self.net.config.obs_key] if isinstance(obs, dict) else obs
        action = self.net.sample(np.asarray(state, np.float32)[None], self.deterministic, self._gen)[0]
        return np.clip(action, -1.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------- SB3 interop
def sb3_policy_kwargs(config: PolicyConfig) -> dict[str, Any]:
    """``policy_kwargs`` for SB3's ``MlpPolicy`` whose actor has this policy's layout."""
    return {"net_arch": {"pi": list(config.hidden), "vf": list(config.hidden)}, "activation_fn": nn.Tanh,
            "log_std_init": float(config.init_log_std)}


@torch.no_grad()
def to_sb3(policy: GaussianPolicy, sb3_policy: Any) -> None:
    """Copy the actor into an SB3 ``ActorCriticPolicy`` (normalisation folded into the first layer)."""
    ours = [m for m in policy.policy_net if isinstance(m, nn.Linear)]
    theirs = [m for m in sb3_policy.mlp_extractor.policy_net if isinstance(m, nn.Linear)]
    if [tuple(m.weight.shape) for m in ours] != [tuple(m.weight.shape) for m in theirs]:
        raise ValueError("SB3 policy layout differs from the BC policy: build it with sb3_policy_kwargs(config)")
    first_w = ours[0].weight / policy.obs_std[None, :]
    first_b = ours[0].bias - first_w @ policy.obs_mean
    device = theirs[0].weight.device
    theirs[0].weight.copy_(first_w.to(device))
    theirs[0].bias.copy_(first_b.to(device))
    for a, b in zip(ours[1:], theirs[1:]):
        b.weight.copy_(a.weight.to(device))
        b.bias.copy_(a.bias.to(device))
    sb3_policy.action_net.weight.copy_(policy.action_net.weight.to(device))
    sb3_policy.action_net.bias.copy_(policy.action_net.bias.to(device))
    sb3_policy.log_std.copy_(policy.log_std.to(device))


@torch.no_grad()
def from_sb3(sb3_policy: Any, config: PolicyConfig) -> GaussianPolicy:
    """The SB3 actor as a :class:`GaussianPolicy` (identity normalisation)."""
    policy = GaussianPolicy(config)
    ours = [m for m in policy.policy_net if isinstance(m, nn.Linear)]
    theirs = [m for m in sb3_policy.mlp_extractor.policy_net if isinstance(m, nn.Linear)]
    for a, b in zip(ours, theirs):
        a.weight.copy_(b.weight.cpu())
        a.bias.copy_(b.bias.cpu())
    policy.action_net.weight.copy_(sb3_policy.action_net.weight.cpu())
    policy.action_net.bias.copy_(sb3_policy.action_net.bias.cpu())
    policy.log_std.copy_(sb3_policy.log_std.cpu())
    return policy


# ---------------------------------------------------------------------- evaluation
def evaluate_policy(env: Any, policy: GaussianPolicy, seeds: list[int] | range, deterministic: bool = True
                    ) -> dict[str, Any]:
    """Success rate of ``policy`` over fixed episode seeds (an episode ends at its first success)."""
    from evta.envs.policies import rollout

    actor = policy.as_env_policy(deterministic=deterministic, name="eval")
    outcomes, lengths, layouts = [], [], set()
    for seed in seeds:
        ep = rollout(env, actor, seed=int(seed))
        outcomes.append(bool(ep.success))
        lengths.append(int(ep.actions.shape[0]))
        layouts.add(layout_key(ep))
    return {"success_rate": float(np.mean(outcomes)) if outcomes else float("nan"),
            "successes": int(np.sum(outcomes)), "episodes": len(outcomes),
            "mean_length": float(np.mean(lengths)) if lengths else float("nan"), "outcomes": outcomes,
            "layouts": len(layouts)}


def layout_key(episode: Any) -> tuple:
    """An episode's initial object/goal layout: MetaWorld's first state without the hand (``state[4:18]``, the
    objects) and with the goal (``state[36:39]``), rounded to 0.1 mm; episodes of one layout share it."""
    state = np.asarray(episode.observations["state"][0], dtype=np.float64)
    return tuple(np.round(np.concatenate([state[4:18], state[36:39]]), 4))
