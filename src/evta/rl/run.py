"""``evta rl``: one cell of the reward comparison — a BC start policy fine-tuned with one reward and one
algorithm on one MetaWorld task and seed; writes ``metrics.json``, ``curve.json`` and ``curve.png``.

    evta rl --task push-v3 --reward evta --reward-model runs/push/td --algo grpo --episodes 128 --seed 0 --out out/cell

Rewards: ``sparse`` (1 at success), ``recap`` (−1 per step, large negative at failure, normalised),
and ``mc`` / ``progress`` / ``evta`` / ``evta_soft`` (``p̂ − 1`` of a reward model trained with that objective; pass its
directory; the model reads its own observation set, which ``--obs-set`` checks, and the env renders the
cameras it needs). Algorithms: ``ppo`` (SB3, online, reward through the env wrapper), ``grpo`` (online,
group-relative), ``iql`` (offline: ``--episodes`` BC rollouts are collected once, relabelled, then IQL).

The BC start policy depends only on the task and the BC options, so every cell of a table shares it:
``--bc-dir`` caches it (trained once, loaded afterwards). Success is measured with deterministic actions
over fixed evaluation seeds (``--eval-episodes`` seeds from 10000), at the start and along training.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import opt, required
from evta.data.episode import Episode
from evta.data.observations import OBS_SETS, check_obs_set
from evta.data.store import write_atomic
from evta.envs.metaworld import make_env
from evta.rl.baseline_rewards import BASELINE_REWARDS, BaselineRewardWrapper, baseline_reward
from evta.rl.bc import BCConfig, bc_policy
from evta.rl.policies import GaussianPolicy, evaluate_policy
from evta.rl.reward import episode_rewards, success_step_of
from evta.rl.wrapper import SuccessRewardWrapper

REWARDS = ("sparse", "recap", "mc", "progress", "evta", "evta_soft")
ALGOS = ("ppo", "grpo", "iql")
EVAL_SEED = 10_000
IQL_DATA_SEED = 2_000_000

# Few-shot BC settings measured to give a start policy that succeeds sometimes (docs/RL.md).
TASK_PRESETS: dict[str, dict[str, int]] = {
    "push-v3": {"num_demos": 5, "max_steps": 150},
    "reach-v3": {"num_demos": 5, "max_steps": 150},
    "drawer-close-v3": {"num_demos": 3, "max_steps": 150},
    "button-press-topdown-v3": {"num_demos": 3, "max_steps": 150},
    # at exploration sigma 0.2, `bench/rl_table.py` gate sets (16 layouts x 8 rollouts; 100 evaluation
    # episodes): coffee-push BC 0.26, 69% of groups mixed; hammer BC 0.27, 81% mixed (docs/RL.md)
    "coffee-push-v3": {"num_demos": 5, "max_steps": 150},
    "hammer-v3": {"num_demos": 5, "max_steps": 150},
}
DEFAULT_PRESET = {"num_demos": 5, "max_steps": 150}


@dataclasses.dataclass
class CellConfig:
    task: str = required("MetaWorld task, e.g. push-v3")
    reward: str = required("reward to optimise", choices=list(REWARDS))
    algo: str = required("policy optimiser", choices=list(ALGOS))
    out: str = required("output directory of this cell")
    episodes: int = opt(128, "interaction episodes (the budget)")
    seed: int = opt(0, "seed of the policy optimiser, its training layouts and exploration noise")
    reward_model: str | None = opt(None, "reward model directory (mc / progress / evta / evta_soft)")
    obs_set: str | None = opt(None, "the reward model's observation set, checked against its checkpoint "
                                    "(default: as recorded)", choices=list(OBS_SETS))
    num_demos: int | None = opt(None, "expert demos for BC (default: task preset)")
    bc_epochs: int = opt(100, "BC epochs")
    max_steps: int | None = opt(None, "episode cap (default: task preset)")
    eval_episodes: int = opt(30, "fixed evaluation episodes")
    curve_points: int = opt(4, "evaluations along training")
    curve_eval_episodes: int | None = opt(None, "evaluation episodes per point along training, the first of the "
                                                "fixed seeds (default: --eval-episodes)")
    sigma: float | None = opt(None, "exploration std of the fine-tuning (default: the BC policy's, about 0.1)")
    bc_dir: str | None = opt(None, "cache of the shared BC start policy (default OUT/bc)")
    iql_steps: int = opt(3000, "IQL gradient steps")
    lr: float | None = opt(None, "policy learning rate (default: per algorithm)")
    threads: int = opt(1, "torch CPU threads")

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"--reward: unknown {self.reward!r}; choose from {REWARDS}")
        if self.algo not in ALGOS:
            raise ValueError(f"--algo: unknown {self.algo!r}; choose from {ALGOS}")
        if self.reward not in BASELINE_REWARDS and not self.reward_model:
            raise ValueError(f"--reward {self.reward} needs --reward-model DIR (a trained reward model)")
        if self.reward_model and not Path(self.reward_model).exists():
            raise FileNotFoundError(f"--reward-model {self.reward_model}: no such directory")
        if self.obs_set is not None:
            check_obs_set(self.obs_set, "--obs-set")
        if self.episodes < 1 or self.eval_episodes < 1:
            raise ValueError("--episodes and --eval-episodes must be >= 1")
        if self.curve_eval_episodes is not None and not 1 <= self.curve_eval_episodes <= self.eval_episodes:
            raise ValueError("--curve-eval-episodes must be in [1, --eval-episodes]")
        if self.sigma is not None and not self.sigma > 0:
            raise ValueError(f"--sigma must be > 0, got {self.sigma}")
        preset = TASK_PRESETS.get(self.task, DEFAULT_PRESET)
        self.num_demos = self.num_demos or preset["num_demos"]
        self.max_steps = self.max_steps or preset["max_steps"]


class RewardSpec:
    """One reward, usable per finished episode (GRPO, IQL) and per step (PPO's env wrapper)."""

    def __init__(self, kind: str, max_steps: int, model_dir: str | None = None, obs_set: str | None = None):
        self.kind, self.max_steps, self.model = kind, max_steps, None
        self.cameras: tuple[str, ...] = ()
        self.size = 64
        self.obs_set: str | None = None
        if kind not in BASELINE_REWARDS:
            from evta.models.factory import load_model, observation_spec

            # the model reads its own observation set; the env renders its cameras (the policy reads the state)
            expect = {"obs_set": obs_set} if obs_set else None
            self.model = load_model(model_dir, expect=expect)
            self.obs_set = self.model.config.obs_set  # both backbones record it
            spec = observation_spec(self.model)
            self.cameras = tuple(k for k, v in spec.items() if v["kind"] == "image")
            if self.cameras:
                height = spec[self.cameras[0]]["shape"][0]
                # a model that reads any size (the VLM) resizes to its image_size: render at that size
                self.size = int(height if height is not None else self.model.config.image_size[0])

    def episode(self, ep: Episode) -> np.ndarray:
        if self.model is None:
            return baseline_reward(self.kind, len(ep.actions), success_step_of(ep), self.max_steps)
        return episode_rewards(self.model, ep)[1]

    def wrap(self, env: Any) -> Any:
        if self.model is None:
            return BaselineRewardWrapper(env, self.kind, self.max_steps)
        return SuccessRewardWrapper(env, self.model)


def make_task_env(task: str, cameras: tuple[str, ...] = (), size: int = 64, max_steps: int = 150,
                  layout_seed: int = 0) -> Any:

    return make_env(task, cameras=cameras, size=size, max_steps=max_steps, seed=layout_seed)


def load_or_train_bc(cfg: CellConfig, env: Any = None) -> tuple[Any, dict[str, Any]]:
    """The shared start policy (cached in ``bc_dir``) and its evaluation on the fixed seeds."""

    key = {"task": cfg.task, "num_demos": cfg.num_demos, "bc_epochs": cfg.bc_epochs, "max_steps": cfg.max_steps,
           "eval_episodes": cfg.eval_episodes}
    bc_dir = Path(cfg.bc_dir) if cfg.bc_dir else Path(cfg.out) / "bc"
    meta_path = bc_dir / "bc.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if meta.get("key") == key:
            return GaussianPolicy.from_pretrained(bc_dir), meta
    own = env is None
    env = make_task_env(cfg.task, max_steps=cfg.max_steps) if own else env
    policy, info = bc_policy(cfg.task, cfg.num_demos, BCConfig(epochs=cfg.bc_epochs), max_steps=cfg.max_steps,
                             env=env)
    result = evaluate_policy(env, policy, eval_seeds(cfg))
    if own:
        env.close()
    meta = {"key": key, "train": info, "eval": {k: v for k, v in result.items() if k != "outcomes"}}
    policy.save_pretrained(bc_dir, extra={"bc": key})
    write_atomic(meta_path, (json.dumps(meta, indent=2) + "\n").encode())
    return policy, meta


def eval_seeds(cfg: CellConfig) -> range:
    return range(EVAL_SEED, EVAL_SEED + cfg.eval_episodes)


def run_cell(cfg: CellConfig) -> dict[str, Any]:
    """Run one cell; returns (and writes) its metrics."""
    import torch

    torch.set_num_threads(cfg.threads)
    start = time.time()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    eval_env = make_task_env(cfg.task, max_steps=cfg.max_steps)
    bc, bc_meta = load_or_train_bc(cfg, eval_env)
    if cfg.sigma is not None:  # evaluation is deterministic: σ only shapes the exploration
        bc = bc.with_std(cfg.sigma)
    reward = RewardSpec(cfg.reward, cfg.max_steps, cfg.reward_model, cfg.obs_set)
    curve_seeds = eval_seeds(cfg)[:cfg.curve_eval_episodes or cfg.eval_episodes]

    def evaluate(policy) -> float:
        return evaluate_policy(eval_env, policy, curve_seeds)["success_rate"]

    curve = [{"episodes": 0, "eval_success": bc_meta["eval"]["success_rate"]}]
    every = max(1, cfg.episodes // max(1, cfg.curve_points))

    def on_eval(episodes: int, policy) -> None:
        if episodes < cfg.episodes:  # the final point is measured once, below
            curve.append({"episodes": int(episodes), "eval_success": evaluate(policy)})

    # every episode starts with a seeded reset, so a state-only reward can share the evaluation env
    train_env = eval_env if not reward.cameras else make_task_env(
        cfg.task, cameras=reward.cameras, size=reward.size, max_steps=cfg.max_steps)
    extra: dict[str, Any] = {}
    if cfg.algo == "grpo":
        from evta.rl.grpo import GRPOConfig, train_grpo

        gcfg = GRPOConfig(episodes=cfg.episodes, seed=cfg.seed, **({"lr": cfg.lr} if cfg.lr else {}))
        per_iter = gcfg.group_size * gcfg.groups
        marks = {"next": every}

        def on_iteration(row: dict[str, Any], policy) -> None:
            if row["episodes"] >= marks["next"]:
                marks["next"] += every
                on_eval(row["episodes"], policy)

        final, history = train_grpo(train_env, bc, reward.episode, gcfg, on_iteration=on_iteration)
        extra = {"config": dataclasses.asdict(gcfg), "history": history,
                 "episodes_used": (cfg.episodes // per_iter) * per_iter}
    elif cfg.algo == "ppo":
        from evta.rl.ppo import PPOConfig, train_ppo
        from evta.rl.wrapper import StateObservation

        pcfg = PPOConfig(episodes=cfg.episodes, seed=cfg.seed, **({"lr": cfg.lr} if cfg.lr else {}))

        def env_fn(i: int) -> Callable[[], Any]:
            return lambda: StateObservation(reward.wrap(make_task_env(
                cfg.task, cameras=reward.cameras, size=reward.size, max_steps=cfg.max_steps)))

        final, record = train_ppo([env_fn(i) for i in range(pcfg.n_envs)], bc, pcfg, eval_every=every,
                                  on_eval=on_eval)
        extra = {"config": dataclasses.asdict(pcfg), **{k: v for k, v in record.items() if k != "train_outcomes"},
                 "episodes_used": record["episodes"]}
    else:
        from evta.rl.grpo import sample_episode
        from evta.rl.iql import IQLConfig, episodes_to_transitions, train_iql

        gen = torch.Generator().manual_seed(cfg.seed)
        data_seed = IQL_DATA_SEED + cfg.seed * 100_000
        episodes = [sample_episode(train_env, bc, data_seed + i, gen)[0] for i in range(cfg.episodes)]
        rewards = [reward.episode(ep) for ep in episodes]
        data = episodes_to_transitions(episodes, rewards)
        icfg = IQLConfig(steps=cfg.iql_steps, seed=cfg.seed, **({"actor_lr": cfg.lr} if cfg.lr else {}))
        # the curve of an offline run: success after a fraction of the IQL steps
        checkpoints = [int(s) for s in np.linspace(0, cfg.iql_steps, cfg.curve_points + 1)[1:-1]]
        final, history, _ = train_iql(data, bc, icfg, callback_steps=checkpoints, callback=lambda steps, actor: (
            curve.append({"episodes": cfg.episodes, "iql_steps": steps, "eval_success": evaluate(actor)})))
        extra = {"config": dataclasses.asdict(icfg), "history": history, "episodes_used": cfg.episodes,
                 "data_success": float(np.mean([ep.success for ep in episodes])), "transitions": len(data)}
    if train_env is not eval_env:
        train_env.close()

    final_eval = evaluate_policy(eval_env, final, eval_seeds(cfg))
    eval_env.close()
    point = {"episodes": cfg.episodes, "eval_success": final_eval["success_rate"]}
    if cfg.algo == "iql":
        point["iql_steps"] = cfg.iql_steps
    curve.append(point)
    metrics = {"task": cfg.task, "reward": cfg.reward, "algo": cfg.algo, "seed": cfg.seed,
               "episodes": cfg.episodes, "reward_model": cfg.reward_model, "reward_obs_set": reward.obs_set,
               "bc_success": bc_meta["eval"]["success_rate"], "final_success": final_eval["success_rate"],
               "final_outcomes": final_eval["outcomes"], "eval_episodes": cfg.eval_episodes,
               "bc": bc_meta, "curve": curve, "cell": dataclasses.asdict(cfg), "seconds": time.time() - start,
               **extra}
    final.save_pretrained(out / "policy", extra={"cell": dataclasses.asdict(cfg)})
    write_atomic(out / "metrics.json", (json.dumps(metrics, indent=2, default=float) + "\n").encode())
    write_atomic(out / "curve.json", (json.dumps(curve, indent=2) + "\n").encode())
    plot_curves({f"{cfg.reward}/{cfg.algo}": curve}, out / "curve.png", title=f"{cfg.task} seed {cfg.seed}")
    return metrics


def plot_curves(curves: dict[str, list[dict[str, Any]]], path: str | Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for label, curve in curves.items():
        x = [p.get("iql_steps", p["episodes"]) if "iql_steps" in curve[-1] else p["episodes"] for p in curve]
        ax.plot(x, [p["eval_success"] for p in curve], marker="o", label=label)
    ax.set_xlabel("IQL steps" if any("iql_steps" in c[-1] for c in curves.values()) else "interaction episodes")
    ax.set_ylabel("eval success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
