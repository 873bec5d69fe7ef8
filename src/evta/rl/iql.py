"""Implicit Q-Learning (Kostrikov et al., 2021), compact and tested; offline, from relabelled episodes.

Three objectives, returned by name (the torchrl ``objectives/iql.py`` shape):

* value: ``L_V = E[L₂^τ(min(Q₁', Q₂')(s, a) − V(s))]`` with ``L₂^τ(u) = |τ − 1(u < 0)|·u²``
  (``Q'``: the target critics, Polyak-averaged with rate ``target_rate``);
* q: ``L_Q = E[(r + γ(1 − d)V(s') − Q_i(s, a))²]`` for both critics (``d``: a real terminal, i.e. the
  success step; a time-limit truncation bootstraps);
* actor (advantage-weighted regression): ``L_π = −E[w·log π(a|s)]``,
  ``w = min(exp(β·A / σ_A), max_weight)`` with ``A = min Q'(s, a) − V(s)`` and ``σ_A`` the std of ``A``
  over the batch (detached; ``advantage_scale="std"``, the default).

About the scale of ``A``: raw advantages carry the reward's units, so one β means different things for
different rewards: RECAP's returns lie in [−1, 0] and its advantages are hundredths, so ``exp(0.3·A) ≈ 1``
and IQL is behaviour cloning, while ``p̂ − 1`` at γ 0.99 has returns near −40. Dividing by ``σ_A``
puts β in units of the batch's advantage spread, the same for every reward (critics fitted to a reward
multiplied by a constant give ``A`` and ``σ_A`` multiplied by it: the weights do not change). Standardising
``A`` alone is not enough: critics that start at outputs of ≈ 0.1 fit RECAP's hundredths no better than
their own initial noise, which σ_A then amplifies. So :func:`train_iql` also divides the rewards by the std
of the data's discounted returns-to-go (``reward_scale="returns"``): every reward reaches the critics with
unit spread, and a reward multiplied by a constant gives the same run. ``advantage_scale="none"`` and
``reward_scale="none"`` are the IQL paper's raw form.

About β: the IQL paper writes the AWR weight ``exp(β(Q − V))`` with β an *inverse* temperature, and its
official code calls that factor ``temperature``. The eVTA paper's real-world table lists "advantage
temperature β = 0.3" beside expectile 0.7 and max weight 20; we read it in the IQL paper's sense,
``exp(0.3·A/σ_A)`` (a mild tilt away from behaviour cloning: ±1 σ_A weighs 1.35 / 0.74; larger β is
greedier), and expose β so that a reader with the other reading can pass ``beta = 1/0.3``.

The actor is the BC :class:`~evta.rl.policies.GaussianPolicy` (fine-tuned from its weights).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from evta.config import opt
from evta.data.episode import Episode
from evta.rl.policies import GaussianPolicy

ADVANTAGE_STD_FLOOR = 1e-8  # guards the division only; a batch of equal advantages is degenerate anyway


@dataclasses.dataclass
class IQLConfig:
    """Fields with help text are options of ``evta rl`` and the table (``--iql-<field>``); the others are
    set by the runner."""

    expectile: float = opt(0.7, "IQL τ of the value expectile (the paper: 0.7)")
    beta: float = opt(0.3, "IQL AWR inverse temperature β in exp(β·A/σ_A) (the paper's \"advantage temperature\" "
                           "0.3)")
    advantage_scale: str = opt("std", "IQL advantages: std (divided by their batch std: β independent of the "
                                      "reward's units) or none (raw)", choices=("std", "none"))
    reward_scale: str = opt("returns", "IQL rewards: returns (divided by the std of the data's discounted "
                                       "returns-to-go, targets of unit spread whatever the reward's units) or "
                                       "none (raw)", choices=("returns", "none"))
    max_weight: float = opt(20.0, "IQL cap on the advantage weight (the paper: 20)")
    gamma: float = opt(0.99, "IQL discount (the paper's real-world runs: 1.0)")
    target_rate: float = opt(0.005, "IQL Polyak rate of the target critics (the paper: 0.005)")
    actor_lr: float = opt(1e-4, "IQL actor step size")
    critic_lr: float = opt(3e-4, "IQL critics' step size")
    value_lr: float = opt(3e-4, "IQL value step size")
    demo_share: float = opt(0.0, "IQL: fraction of each batch drawn from the transitions marked as demos "
                                 "(Transitions.demo), the rest from the others (0: every transition equally likely)")
    learn_log_std: bool = opt(True, "IQL: the actor's AWR loss also fits the exploration std (off: the std stays "
                                    "the start's, only the mean moves)")
    steps: int = 2000
    """Gradient steps."""
    batch_size: int = opt(256, "IQL batch size")
    hidden: tuple[int, ...] = (256, 256)
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"IQLConfig.expectile must be in (0, 1), got {self.expectile}")
        if self.max_weight <= 0 or self.beta < 0:
            raise ValueError("IQLConfig: max_weight must be > 0 and beta >= 0")
        if self.advantage_scale not in ("std", "none"):
            raise ValueError(f"IQLConfig.advantage_scale: 'std' or 'none', got {self.advantage_scale!r}")
        if self.reward_scale not in ("returns", "none"):
            raise ValueError(f"IQLConfig.reward_scale: 'returns' or 'none', got {self.reward_scale!r}")
        if not 0.0 <= self.demo_share < 1.0:
            raise ValueError(f"IQLConfig.demo_share must be in [0, 1), got {self.demo_share}")


def expectile_loss(diff: torch.Tensor, expectile: float, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``mean(|τ − 1(u < 0)|·u²)`` of ``u = target − prediction`` (over the entries where ``mask`` is 1)."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return _masked_mean(weight * diff.pow(2), mask)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return values.mean()
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def _mlp(inp: int, hidden: Sequence[int], out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(inp, h), nn.ReLU()]
        inp = h
    layers.append(nn.Linear(inp, out))
    return nn.Sequential(*layers)


@dataclasses.dataclass
class Transitions:
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_states: np.ndarray
    dones: np.ndarray
    episodes: np.ndarray | None = None
    """Index of each transition's episode (transitions of an episode contiguous, in order); None: unknown."""
    actor_only: np.ndarray | None = None
    """Per transition, True where only the actor learns from it (AWR, weighted by the critics' advantage
    there) and the value and Q losses leave it out, e.g. expert demos added to the policy's own rollouts;
    None: every transition trains all three."""
    demo: np.ndarray | None = None
    """Per transition, True for an expert demo's (what ``IQLConfig.demo_share`` draws from); None: none."""

    def __len__(self) -> int:
        return len(self.states)

    def critic_part(self) -> Transitions:
        """The transitions the critics learn from (all of them without :attr:`actor_only`)."""
        if self.actor_only is None:
            return self
        keep = ~self.actor_only
        parts = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return Transitions(**{name: None if value is None or name == "actor_only" else value[keep]
                              for name, value in parts.items()})


def concat_transitions(parts: Sequence[Transitions], actor_only: Sequence[bool] | None = None,
                       demo: Sequence[bool] | None = None) -> Transitions:
    """One data set of several, episode indices renumbered so that episodes stay apart; ``actor_only[i]``
    (``demo[i]``) marks every transition of ``parts[i]`` as the actor's only (a demo's):
    :attr:`Transitions.actor_only`, :attr:`Transitions.demo`; None: each part keeps its own marks."""
    if not parts:
        raise ValueError("concat_transitions: no parts")
    episodes, offset = [], 0
    for part in parts:
        own = part.episodes if part.episodes is not None else np.arange(len(part))
        episodes.append(np.asarray(own, np.int64) + offset)
        offset = int(episodes[-1].max()) + 1 if len(part) else offset
    def joined(field: str, flags: Sequence[bool] | None) -> np.ndarray | None:
        """One mark array for ``field``: each part's own marks, or ``flags[i]`` over all of part ``i``."""
        if flags is None:
            flags = [None] * len(parts)
        elif len(flags) != len(parts):
            raise ValueError(f"concat_transitions: {len(flags)} {field} flags for {len(parts)} parts")
        marks = np.concatenate([np.full(len(p), bool(flag), bool) if flag is not None or getattr(p, field) is None
                                else getattr(p, field) for flag, p in zip(flags, parts)])
        return marks if marks.any() else None

    return Transitions(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                         ("states", "actions", "rewards", "next_states", "dones")), np.concatenate(episodes),
                       joined("actor_only", actor_only), joined("demo", demo))


def return_scale(data: Transitions, gamma: float) -> float:
    """The std of the discounted returns-to-go of every transition, within its episode (without episode
    indices each transition is its own episode); 1.0 for a reward that never varies."""
    rewards = np.asarray(data.rewards, np.float64)
    episodes = data.episodes if data.episodes is not None else np.arange(len(rewards))
    returns = np.empty_like(rewards)
    running = 0.0
    for i in range(len(rewards) - 1, -1, -1):
        same_episode = i + 1 < len(rewards) and episodes[i + 1] == episodes[i]
        running = rewards[i] + (gamma * running if same_episode else 0.0)
        returns[i] = running
    std = float(returns.std()) if len(returns) else 0.0
    return std if std > 1e-8 else 1.0


def episodes_to_transitions(episodes: Sequence[Episode], rewards: Sequence[np.ndarray],
                            obs_key: str = "state") -> Transitions:
    """Transitions of stored episodes with their step rewards (``d = 1`` at a success step only)."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("s", "a", "r", "s2", "d", "e")}
    for index, (ep, r) in enumerate(zip(episodes, rewards)):
        if ep.actions is None or ep.frame_skip != 1:
            raise ValueError(f"{ep._where()}: field 'actions': IQL needs every step and its action stored")
        r = np.asarray(r, np.float32)
        if len(r) != len(ep.actions):
            raise ValueError(f"{ep._where()}: field 'reward': {len(r)} rewards for {len(ep.actions)} steps")
        s = ep.observations[obs_key]
        d = np.zeros(len(r), np.float32)
        if ep.success:
            d[-1] = 1.0
        parts["s"].append(s[:-1])
        parts["s2"].append(s[1:])
        parts["a"].append(np.clip(ep.actions, -1, 1))
        parts["r"].append(r)
        parts["d"].append(d)
        parts["e"].append(np.full(len(r), index, np.int64))
    cat = {k: np.concatenate(v).astype(np.int64 if k == "e" else np.float32) for k, v in parts.items()}
    return Transitions(cat["s"], cat["a"], cat["r"], cat["s2"], cat["d"], cat["e"])


class IQL(nn.Module):
    def __init__(self, actor: GaussianPolicy, cfg: IQLConfig):
        super().__init__()
        self.cfg = cfg
        self.reward_scale = 1.0  # what train_iql divided the rewards by
        torch.manual_seed(cfg.seed)
        obs_dim, act_dim = actor.config.obs_dim, actor.config.act_dim
        self.actor = actor.copy()
        self.q1 = _mlp(obs_dim + act_dim, cfg.hidden, 1)
        self.q2 = _mlp(obs_dim + act_dim, cfg.hidden, 1)
        self.value = _mlp(obs_dim, cfg.hidden, 1)
        import copy

        self.q1_target, self.q2_target = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        for p in list(self.q1_target.parameters()) + list(self.q2_target.parameters()):
            p.requires_grad_(False)
        # critics see the same normalised states as the actor
        self.register_buffer("obs_mean", self.actor.obs_mean.clone())
        self.register_buffer("obs_std", self.actor.obs_std.clone())
        self.actor_opt = torch.optim.Adam([p for n, p in self.actor.named_parameters()
                                           if cfg.learn_log_std or n != "log_std"], lr=cfg.actor_lr)
        self.q_opt = torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()), lr=cfg.critic_lr)
        self.v_opt = torch.optim.Adam(self.value.parameters(), lr=cfg.value_lr)

    def _norm(self, s: torch.Tensor) -> torch.Tensor:
        return (s - self.obs_mean) / self.obs_std

    def q_values(self, s: torch.Tensor, a: torch.Tensor, target: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([self._norm(s), a], dim=-1)
        q1, q2 = (self.q1_target, self.q2_target) if target else (self.q1, self.q2)
        return q1(x).squeeze(-1), q2(x).squeeze(-1)

    def v(self, s: torch.Tensor) -> torch.Tensor:
        return self.value(self._norm(s)).squeeze(-1)

    def awr_weights(self, advantage: torch.Tensor) -> torch.Tensor:
        """``min(exp(β·A/σ_A), max_weight)`` of a batch of advantages (σ_A = 1 for ``advantage_scale="none"``)."""
        scale = advantage.new_ones(())
        if self.cfg.advantage_scale == "std" and len(advantage) > 1:
            scale = advantage.std().clamp_min(ADVANTAGE_STD_FLOOR)
        return torch.exp(self.cfg.beta * advantage / scale).clamp(max=self.cfg.max_weight)

    def losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The three named losses on one batch (``value``, ``q``, ``actor``) plus diagnostics."""
        s, a, r, s2, d = batch["s"], batch["a"], batch["r"], batch["s2"], batch["d"]
        critic = batch.get("critic")  # 1 where the critics learn from the transition (None: everywhere)
        with torch.no_grad():
            q_target = torch.minimum(*self.q_values(s, a, target=True))
            next_v = self.v(s2)
        v = self.v(s)
        value_loss = expectile_loss(q_target - v, self.cfg.expectile, critic)
        q_backup = r + self.cfg.gamma * (1.0 - d) * next_v
        q1, q2 = self.q_values(s, a)
        q_loss = _masked_mean((q1 - q_backup) ** 2, critic) + _masked_mean((q2 - q_backup) ** 2, critic)
        advantage = (q_target - v.detach())
        weight = self.awr_weights(advantage)
        actor_loss = -(weight * self.actor.log_prob(s, a)).mean()
        return {"value": value_loss, "q": q_loss, "actor": actor_loss,
                "advantage_mean": advantage.mean().detach(), "advantage_std": advantage.std().detach(),
                "weight_mean": weight.mean().detach()}

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        losses = self.losses(batch)
        for optimizer in (self.v_opt, self.q_opt, self.actor_opt):
            optimizer.zero_grad()
        (losses["value"] + losses["q"] + losses["actor"]).backward()  # disjoint parameters: one pass
        for optimizer in (self.v_opt, self.q_opt, self.actor_opt):
            optimizer.step()
        with torch.no_grad():
            rate = self.cfg.target_rate
            for net, tgt in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
                for p, pt in zip(net.parameters(), tgt.parameters()):
                    pt.mul_(1 - rate).add_(p, alpha=rate)
        return {k: float(v.detach()) for k, v in losses.items()}


def _batch(data: Transitions, idx: np.ndarray) -> dict[str, torch.Tensor]:
    batch = {"s": torch.from_numpy(data.states[idx]), "a": torch.from_numpy(data.actions[idx]),
             "r": torch.from_numpy(data.rewards[idx]), "s2": torch.from_numpy(data.next_states[idx]),
             "d": torch.from_numpy(data.dones[idx])}
    if data.actor_only is not None:
        batch["critic"] = torch.from_numpy((~data.actor_only[idx]).astype(np.float32))
    return batch


def _sampler(data: Transitions, cfg: IQLConfig, rng: np.random.Generator) -> Any:
    """Batch indices: uniform over the data, or with ``cfg.demo_share`` that fraction from the demos."""
    if cfg.demo_share == 0.0:
        return lambda: rng.integers(0, len(data), cfg.batch_size)
    if data.demo is None or data.demo.all():
        raise ValueError("IQL: demo_share needs transitions marked as demos (Transitions.demo) and others")
    demos, others = np.flatnonzero(data.demo), np.flatnonzero(~data.demo)
    k = max(1, round(cfg.demo_share * cfg.batch_size))
    return lambda: np.concatenate([demos[rng.integers(0, len(demos), k)],
                                   others[rng.integers(0, len(others), cfg.batch_size - k)]])


def train_iql(data: Transitions, actor: GaussianPolicy, cfg: IQLConfig, log_every: int = 100,
              callback_steps: Sequence[int] = (), callback: Any = None
              ) -> tuple[GaussianPolicy, list[dict[str, Any]], IQL]:
    """Run ``cfg.steps`` IQL updates from the BC actor; returns the new actor, the loss history, the learner.

    With ``cfg.reward_scale="returns"`` the rewards are first divided by :func:`return_scale` (recorded as
    ``learner.reward_scale`` and in the history; the critics' values are in those units), computed on the
    transitions the critics learn from (:meth:`Transitions.critic_part`).

    ``callback(steps_done, actor)`` runs after each number of updates listed in ``callback_steps``."""
    if len(data) == 0:
        raise ValueError("IQL: no transitions")
    if data.actor_only is not None and data.actor_only.all():
        raise ValueError("IQL: every transition is marked actor_only; the critics have nothing to learn from")
    scale = return_scale(data.critic_part(), cfg.gamma) if cfg.reward_scale == "returns" else 1.0
    if scale != 1.0:
        data = dataclasses.replace(data, rewards=(data.rewards / scale).astype(np.float32))
    learner = IQL(actor, cfg)
    learner.reward_scale = scale
    rng = np.random.default_rng(cfg.seed)
    history = []
    marks = set(int(s) for s in callback_steps)
    draw = _sampler(data, cfg, rng)
    for step in range(cfg.steps):
        stats = learner.update(_batch(data, draw()))
        if step % log_every == 0 or step == cfg.steps - 1:
            history.append({"step": step, **stats, "reward_scale": scale})
        if callback is not None and step + 1 in marks:
            callback(step + 1, learner.actor)
    return learner.actor, history, learner


def transitions_from_store(store: Any, rewards: dict[int, np.ndarray] | str | Any,
                           ids: Sequence[int] | None = None, obs_key: str = "state") -> Transitions:
    """Transitions of stored episodes (streamed one at a time) with rewards from :func:`relabel`
    (a rewards file path or ``{episode id: rewards}``); ``ids`` selects episodes (default: all)."""
    from evta.data.store import EpisodeStore, open_store
    from evta.rl.relabel import load_rewards

    store = store if isinstance(store, EpisodeStore) else open_store(store)
    table = rewards if isinstance(rewards, dict) else load_rewards(rewards)
    ids = range(len(store)) if ids is None else ids
    parts = []
    for i in ids:
        eid = int(store.record(i)["id"])
        if eid not in table:
            raise ValueError(f"{store.root}: episode {eid} has no rewards (relabel the store first)")
        parts.append(episodes_to_transitions([store[i]], [table[eid]], obs_key))  # concat numbers the episodes
    if not parts:
        raise ValueError(f"{store.root}: no episodes selected")
    return concat_transitions(parts)
