"""``evta rl``: one cell of the reward comparison — a BC start policy fine-tuned with one reward and one
algorithm on one MetaWorld task and seed; writes ``metrics.json``, ``curve.json`` and ``curve.png``.

    evta rl --task push-v3 --reward evta --reward-model runs/push/td --algo grpo --episodes 128 --seed 0 --out out/cell

Rewards: ``sparse`` (1 at success), ``recap`` (−1 per step, large negative at failure, normalised),
and ``mc`` / ``progress`` / ``evta`` / ``evta_soft`` (``p̂ − 1`` of a reward model trained with that objective; pass its
directory; the model reads its own observation set, which ``--obs-set`` checks, and the env renders the
cameras it needs). Algorithms come from the registry :mod:`evta.rl.algorithms`: ``ppo`` (SB3, online, reward
through the env wrapper), ``grpo`` (online, group-relative), ``iql`` (offline: ``--episodes`` BC rollouts are
collected once, relabelled, then IQL); each one's options are ``--<algo>-<field>`` of its config
(``--ppo-gamma``, ``--grpo-advantage``).

The BC start policy depends only on the task and the BC options, so every cell of a table shares it:
``--bc-dir`` caches it (trained once, loaded afterwards; a cache of another start is refused, not
overwritten). Success is measured with deterministic actions
over fixed evaluation seeds (``--eval-episodes`` seeds from 10000), at the start and along training.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import opt, required
from evta.data.observations import OBS_SETS, check_obs_set
from evta.envs.metaworld import make_env
from evta.results import write_json
from evta.rl.algorithms import Algorithm, Budget, Callbacks, get_algorithm, names
from evta.rl.bc import BCConfig, bc_policy
from evta.rl.policies import GaussianPolicy, evaluate_policy
from evta.rl.reward import BASELINE_KINDS, REWARDS, RewardSpec

EVAL_SEED = 10_000

# Few-shot BC settings measured to give a start policy that succeeds sometimes (docs/RL.md).
TASK_PRESETS: dict[str, dict[str, int]] = {
    "push-v3": {"num_demos": 5, "max_steps": 150},
    "reach-v3": {"num_demos": 5, "max_steps": 150},
    "drawer-close-v3": {"num_demos": 3, "max_steps": 150},
    "button-press-topdown-v3": {"num_demos": 3, "max_steps": 150},
    # at exploration sigma 0.2, `experiments/paper/rl_table.py` gate sets (16 layouts x 8 rollouts; 100 evaluation
    # episodes): coffee-push BC 0.26, 69% of groups mixed; hammer BC 0.27, 81% mixed (docs/RL.md)
    "coffee-push-v3": {"num_demos": 5, "max_steps": 150},
    "hammer-v3": {"num_demos": 5, "max_steps": 150},
}
DEFAULT_PRESET = {"num_demos": 5, "max_steps": 150}


@dataclasses.dataclass
class CellConfig:
    task: str = required("MetaWorld task, e.g. push-v3")
    reward: str = required("reward to optimise", choices=list(REWARDS))
    algo: str = required("policy optimiser (its options: --ALGO-FIELD)", choices=names())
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
    eval_layouts: str = opt("mt1", "evaluation layouts: mt1 (MetaWorld's 50 of construction seed 0, which the BC "
                                   "demos, the training episodes and the reward data also draw from) or fresh (a new "
                                   "layout every evaluation episode, from its seed: no other step sees them)",
                            choices=["mt1", "fresh"])
    curve_points: int = opt(4, "evaluations along training")
    curve_eval_episodes: int | None = opt(None, "evaluation episodes per point along training, the first of the "
                                                "fixed seeds (default: --eval-episodes)")
    sigma: float | None = opt(None, "exploration std of the fine-tuning (default: the BC policy's, about 0.1)")
    bc_dir: str | None = opt(None, "cache of the shared BC start policy (default OUT/bc)")
    iql_steps: int = opt(3000, "gradient updates of an offline algorithm (iql)")
    lr: float | None = opt(None, "policy learning rate (default: the algorithm's own)")
    threads: int = opt(1, "torch CPU threads")

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"--reward: unknown {self.reward!r}; choose from {REWARDS}")
        if self.algo not in names():
            raise ValueError(f"--algo: unknown {self.algo!r}; choose from {tuple(names())}")
        if self.reward not in BASELINE_KINDS and not self.reward_model:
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


def make_task_env(task: str, cameras: tuple[str, ...] = (), size: int = 64, max_steps: int = 150,
                  layout_seed: int = 0, layouts: str = "mt1") -> Any:

    return make_env(task, cameras=cameras, size=size, max_steps=max_steps, seed=layout_seed, layouts=layouts)


TRAIN_KEY = ("task", "num_demos", "bc_epochs", "max_steps")


def load_or_train_bc(cfg: CellConfig, env: Any = None) -> tuple[Any, dict[str, Any]]:
    """The shared start policy (cached in ``bc_dir``) and its evaluation on the fixed seeds.

    A cache holding the same start (task, demos, BC epochs, episode cap) under another evaluation is loaded and
    evaluated anew, the stored start and its record left as they are; one holding another start is refused with
    the fields that differ, never retrained over (other cells may share it)."""

    key = {"task": cfg.task, "num_demos": cfg.num_demos, "bc_epochs": cfg.bc_epochs, "max_steps": cfg.max_steps,
           "eval_episodes": cfg.eval_episodes}
    if cfg.eval_layouts != "mt1":  # the start's evaluation is on these layouts (a cache of MT1's stays valid)
        key["eval_layouts"] = cfg.eval_layouts
    bc_dir = Path(cfg.bc_dir) if cfg.bc_dir else Path(cfg.out) / "bc"
    meta_path = bc_dir / "bc.json"
    cached = json.loads(meta_path.read_text()) if meta_path.exists() else None
    if cached is not None:
        stored = cached.get("key", {})
        if stored == key:
            return GaussianPolicy.from_pretrained(bc_dir), cached
        differ = {k: (stored.get(k), key[k]) for k in TRAIN_KEY if stored.get(k) != key[k]}
        if differ:
            raise ValueError(f"{meta_path}: this BC cache holds another start ("
                             + ", ".join(f"{k} {a} there, {b} asked" for k, (a, b) in differ.items())
                             + "); pass another --bc-dir or the same settings (the stored start is kept)")
    own = env is None
    env = make_task_env(cfg.task, max_steps=cfg.max_steps, layouts=cfg.eval_layouts) if own else env
    if cached is not None:  # the same start under another evaluation: evaluated anew, the cache left as stored
        policy, info = GaussianPolicy.from_pretrained(bc_dir), cached.get("train")
    else:
        demo_env = env if cfg.eval_layouts == "mt1" else None  # the demos stay on MT1's layouts
        policy, info = bc_policy(cfg.task, cfg.num_demos, BCConfig(epochs=cfg.bc_epochs), max_steps=cfg.max_steps,
                                 env=demo_env)
    result = evaluate_policy(env, policy, eval_seeds(cfg))
    if own:
        env.close()
    meta = {"key": key, "train": info, "eval": {k: v for k, v in result.items() if k != "outcomes"}}
    if cached is None:
        policy.save_pretrained(bc_dir, extra={"bc": key})
        write_json(meta_path, meta, indent=2)
    return policy, meta


def eval_seeds(cfg: CellConfig) -> range:
    return range(EVAL_SEED, EVAL_SEED + cfg.eval_episodes)


def run_cell(cfg: CellConfig, algorithm: Algorithm | None = None) -> dict[str, Any]:
    """Run one cell; returns (and writes) its metrics. ``algorithm``: ``cfg.algo`` with its config (default:
    the registered one with its defaults); the cell sets its seed and, with ``cfg.lr``, its learning rate."""
    import torch

    torch.set_num_threads(cfg.threads)
    start = time.time()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    algorithm = (algorithm or get_algorithm(cfg.algo)).with_options(seed=cfg.seed, lr=cfg.lr)
    eval_env = make_task_env(cfg.task, max_steps=cfg.max_steps, layouts=cfg.eval_layouts)
    bc, bc_meta = load_or_train_bc(cfg, eval_env)
    if cfg.sigma is not None:  # evaluation is deterministic: σ only shapes the exploration
        bc = bc.with_std(cfg.sigma)
    reward = RewardSpec(cfg.reward, cfg.max_steps, cfg.reward_model, cfg.obs_set)
    curve_seeds = eval_seeds(cfg)[:cfg.curve_eval_episodes or cfg.eval_episodes]

    def evaluate(policy) -> float:
        return evaluate_policy(eval_env, policy, curve_seeds)["success_rate"]

    curve = [{"episodes": 0, "eval_success": bc_meta["eval"]["success_rate"]}]
    if algorithm.online:  # the curve along the interaction budget; the final point is measured once, below
        every = max(1, cfg.episodes // max(1, cfg.curve_points))
        marks = list(range(every, cfg.episodes + every, every))

        def on_mark(progress: int, policy) -> None:
            if progress < cfg.episodes:
                curve.append({"episodes": int(progress), "eval_success": evaluate(policy)})
    else:  # the curve of an offline run: success after a fraction of its updates
        marks = [int(s) for s in np.linspace(0, cfg.iql_steps, cfg.curve_points + 1)[1:-1]]

        def on_mark(progress: int, policy) -> None:
            curve.append({"episodes": cfg.episodes, algorithm.progress_key: progress, "eval_success": evaluate(policy)})

    def make_train_env() -> Any:  # a new env each call (PPO runs several side by side)
        return make_task_env(cfg.task, cameras=reward.cameras, size=reward.size, max_steps=cfg.max_steps)

    budget = Budget(episodes=cfg.episodes, updates=cfg.iql_steps)
    result = algorithm.train(bc, reward, make_train_env, budget, Callbacks(marks=marks, on_mark=on_mark))
    final = result.policy
    final_eval = evaluate_policy(eval_env, final, eval_seeds(cfg))
    eval_env.close()
    point = {"episodes": cfg.episodes, "eval_success": final_eval["success_rate"]}
    if not algorithm.online:
        point[algorithm.progress_key] = cfg.iql_steps
    curve.append(point)
    metrics = {**result.record, "config": dataclasses.asdict(result.config or algorithm.config),
               **({"history": result.history} if result.history else {}), "episodes_used": result.episodes_used,
               "task": cfg.task, "reward": cfg.reward, "algo": cfg.algo, "algorithm": algorithm.describe(),
               "seed": cfg.seed, "episodes": cfg.episodes, "reward_model": cfg.reward_model,
               "reward_obs_set": reward.obs_set, "reward_spec": reward.describe(),
               "bc_success": bc_meta["eval"]["success_rate"], "final_success": final_eval["success_rate"],
               "final_outcomes": final_eval["outcomes"], "eval_episodes": cfg.eval_episodes,
               "eval_layouts": cfg.eval_layouts, "eval_distinct_layouts": final_eval["layouts"],
               "bc": bc_meta, "curve": curve, "cell": dataclasses.asdict(cfg), "seconds": time.time() - start}
    final.save_pretrained(out / "policy", extra={"cell": dataclasses.asdict(cfg)})
    write_json(out / "metrics.json", metrics, indent=2)
    write_json(out / "curve.json", curve, indent=2)
    plot_curves({f"{cfg.reward}/{cfg.algo}": curve}, out / "curve.png", title=f"{cfg.task} seed {cfg.seed}",
                x_key=algorithm.progress_key)
    return metrics


def plot_curves(curves: dict[str, list[dict[str, Any]]], path: str | Path, title: str = "",
                x_key: str = "episodes") -> None:
    """Success along training; x: ``x_key`` of each point (an offline run's points all sit at its episodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for label, curve in curves.items():
        ax.plot([p.get(x_key, 0) for p in curve], [p["eval_success"] for p in curve], marker="o", label=label)
    ax.set_xlabel("interaction episodes" if x_key == "episodes" else x_key.replace("_", " "))
    ax.set_ylabel("eval success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
