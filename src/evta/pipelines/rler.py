"""``evta rler``: RL with Evolving Rewards — the closed loop, its reference arms, and the fixed-reward
baseline at matched budgets.

    evta rler --task push-v3 --rounds 2 --episodes-per-round 50 --algo iql --reward-data new --out runs/rler
    evta rler ... --baseline fixed        # then the matched fixed-reward baseline on the same rollouts
    evta rler ... --algo grpo --sigma 0.2 --heldout-episodes 48 --reward-schedule frozen   # reference arm

The loop (policy ``π_0`` = few-shot BC from expert demos; round ``k = 0 … R−1``):

1. ``collect``: ``N`` stochastic rollouts of ``π_k`` (the data ``D_k``; ``--collect-group-size G`` of them
   per initial layout), appended to the run's store with provenance ``source="rollout", round=k,
   policy=name(π_k)``; with ``--heldout-episodes H`` also ``H`` held-out rollouts of ``π_k`` (groups of
   ``--group-size`` per layout, ``source="heldout"``) that no model is trained on. With ``--algo grpo`` the
   rounds after the first collect no ``D_k``: the previous round's GRPO rollouts are the new data;
2. ``reward``: the reward model ``M_k`` = ``M_{k−1}`` trained further (fresh for ``k = 0``) on ``D_k``
   (``--reward-data new``) or ``D_0 … D_k`` (``all``). Before that, the *drift*: ``M_{k−1}`` is scored on
   ``D_k`` and on ``π_k``'s held-out rollouts, and after it ``M_k`` on the same held-out rollouts;
3. ``relabel``: step rewards ``p̂ − 1`` of ``M_k`` on the policy's training data (IQL only);
4. ``policy``: ``π_{k+1}`` = ``π_k`` improved with ``M_k``'s reward: IQL offline on ``D_0 … D_k``
   (``--policy-data all``, default) or ``D_k``, with ``--iql-demos actor / all`` also on the BC start's
   expert demos (stored once, ``source="demo"``, relabelled with the rollouts; the fixed arm gets them
   too); or PPO / GRPO online for ``--policy-episodes``. GRPO's
   rollouts (``--group-size`` per layout) are kept in the store (``source="grpo", policy="grpo-k"``);
5. ``eval``: ``π_{k+1}`` on fixed in-distribution and out-of-distribution episodes (deterministic
   actions), stored too (``source="eval-id"`` / ``"eval-ood"``); without held-out rollouts, ``M_k`` is
   scored on ``π_k``'s evaluation rollouts instead.

``--reward-schedule`` picks the reward the rounds optimise: ``evolve`` (RLER, the loop above), ``frozen``
(``M_0``, trained in round 0, held fixed for every round; the drift is still measured), ``given`` (the
model ``--reward-model DIR`` for every round, trained nowhere in this run: with an evolving run's
``fixed/reward/model`` it is the fixed reward under the loop's rounds, exploration resets and optimiser
restarts, so that it differs from the evolving loop in the reward alone) or ``sparse`` (1 at success, no
model). Every schedule runs the same steps with the same seeds, so runs that differ only
in the schedule share their start policy, collection, GRPO layouts and exploration noise.

The fixed baseline (the paper's matched comparison, appendix "real-world evaluation"): one reward model
trained once, from scratch, on the loop's reward data (the union of every round's ``D_k``) with the same
number of optimizer steps the loop's reward models took in total; then ``π_0`` optimised once with the
same policy budget (``R`` × the per-round IQL steps, or ``R`` × the per-round interaction episodes, on the
layouts and noise of the loop's rounds ``0 … R−1`` in order); its policy is also saved and evaluated at
each round boundary of that budget (``fixed-1 … fixed-{R−1}``), so it has a curve like the loop's.

Resumable: ``DIR/state.json`` records every finished step (written atomically); a rerun of the same
command skips finished steps, the store is append-only and collection/evaluation skip the episodes whose
``(source, seed, policy)`` is already stored, reward training resumes from its own checkpoint, and the
policy and reward checkpoints are safetensors. A rerun with a different configuration is refused.
Out of distribution (``--ood``): ``shift-x:D`` moves every object and goal of each layout by ``D`` metres
along x (beyond the range the start policy saw), ``layouts:S`` uses the 50 layouts of construction seed
``S`` instead of seed 0's.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import flat_dict, flat_fields, nested, opt, option_fields, required
from evta.data.collect import episode_seed
from evta.data.observations import DEFAULT_OBS_SET, OBS_SETS, RENAMED
from evta.data.store import EpisodeStore, write_atomic
from evta.envs.metaworld import LAYOUTS, make_env
from evta.envs.policies import rollout
from evta.eval.quality import reward_quality
from evta.models.factory import load_model
from evta.results import write_json
from evta.rl.algorithms import Algorithm, Budget, Callbacks, get_algorithm, names
from evta.rl.bc import BCConfig, bc_policy
from evta.rl.grpo import GROUP_NOISE_STRIDE, group_rollout, noise_seed
from evta.rl.policies import GaussianPolicy
from evta.rl.relabel import relabel, relabel_with
from evta.rl.reward import RewardSpec
from evta.rl.run import DEFAULT_PRESET, EVAL_SEED, TASK_PRESETS, make_task_env
from evta.training.config import TrainConfig
from evta.training.objectives import OBJECTIVES, get_objective
from evta.training.trainer import train

STATE_FORMAT = "evta-rler-state"
STATE_VERSION = 1
ROLLOUT, HELDOUT, GRPO_ROLLOUT, DEMO = "rollout", "heldout", "grpo", "demo"
EVAL_ID, EVAL_OOD = "eval-id", "eval-ood"
SCHEDULES = ("evolve", "frozen", "given", "sparse")
IQL_DEMOS = ("none", "actor", "all")
HELDOUT_SEED = 3_000_000  # held-out layouts: apart from evaluation (10 000 …) and GRPO (1 000 000 …) seeds
COLLECT_SEED = 4_000_000  # grouped collection layouts
DRIFT_MSE = 0.03
"""Drift gate: the previous model's terminal MSE on the new policy's held-out rollouts above the new one's by this."""
DRIFT_GROUP_TAU = 0.1
"""… or its within-group τ_a (terminal p̂ against outcome, per layout) below the new one's by this."""
STEPS = ("collect", "reward", "relabel", "policy", "eval")


def reward_methods() -> tuple[str, ...]:
    """The objectives a reward model can be adapted with on the policy's own rollouts: those with an RL reward
    (:attr:`Objective.reward_kind`) that need no expert demos (:mod:`evta.training.objectives`)."""
    return tuple(name for name, objective in OBJECTIVES.items() if objective.reward_kind and not objective.needs_demos)
FIXED_STEPS = ("reward", "relabel", "policy", "eval")


#: The reward-model training settings ``evta rler`` takes, and the names it gives some of them.
REWARD_OPTIONS = ("method", "epochs", "lr", "window", "stride", "text_encoder", "d_model", "n_layers",
                  "val_fraction", "patience", "patience_steps", "min_steps", "weight_average")
REWARD_RENAMED = {"method": "reward_method", "epochs": "reward_epochs", "lr": "reward_lr",
                  **{name: f"reward_{name}" for name in ("val_fraction", "patience", "patience_steps", "min_steps",
                                                         "weight_average")}}
#: How the fixed baseline's reward model is trained: for the loop's total step count, or to its own early stop.
FIXED_REWARD_STEPS = ("matched", "converged")


def _reward_training() -> TrainConfig:
    return TrainConfig(text_encoder="hash", progress_bar=False)


class StopRequested(RuntimeError):
    """Raised after the step named by ``stop_after`` finished (and was recorded)."""


@flat_fields
@dataclasses.dataclass
class RLERConfig:
    task: str = required("MetaWorld task, e.g. push-v3")
    out: str = required("run directory, created or resumed (store, checkpoints, state.json, REPORT.md)")
    rounds: int = opt(2, "reward/policy rounds R")
    episodes_per_round: int = opt(50, "rollouts collected from the current policy each round (N)")
    algo: str = opt("iql", "policy optimiser: iql (offline, on the collected rollouts), ppo or grpo (online)",
                    choices=names())
    reward_data: str = opt("new", "reward adaptation data: new (this round's rollouts) or all (every round so far)",
                           choices=("new", "all"))
    policy_data: str = opt("all", "IQL data: all (accumulated rollouts) or new (this round's)", choices=("new", "all"))
    seed: int = opt(0, "seed of the rollout layouts, the exploration noise and the reward and policy training")
    obs: str = opt(DEFAULT_OBS_SET, "reward-model observation set: cameras+proprio (the cameras + the hand/gripper "
                                    "proprio), cameras, or privileged (no cameras are rendered; every stored "
                                    "vector, the 39-d simulator state included); the policy reads the state "
                                    "either way", metavar="OBS_SET")
    cameras: tuple[str, ...] = opt(("corner", "gripperPOV"), "cameras rendered for the reward model")
    size: int = opt(64, "image size of the cameras")
    max_steps: int | None = opt(None, "episode cap (default: the task preset of evta rl)")
    num_demos: int | None = opt(None, "expert demos for the BC start (default: the task preset)")
    bc_epochs: int = opt(100, "epochs of the BC start policy")
    eval_episodes: int = opt(20, "fixed evaluation episodes, per split (in and out of distribution)")
    ood: str = opt("shift-x:0.1", "out-of-distribution variant: shift-x:D or layouts:S")
    eval_layouts: str = opt("mt1", "layouts of the evaluation episodes, in and out of distribution: mt1 (MT1's 50 "
                                   "layouts of the construction seed, which the demos and rollouts also draw "
                                   "from) or fresh (a new layout at every reset: held out from every training "
                                   "episode)", choices=LAYOUTS)
    reward: TrainConfig = nested(_reward_training, only=REWARD_OPTIONS, rename=REWARD_RENAMED, options={
        "method": {"help": "reward-model objective: td (eVTA) or mc (Monte-Carlo regression)",
                   "choices": reward_methods},
        "epochs": {"help": "epochs of each round's reward adaptation"},
        "lr": {"help": "reward-model learning rate"},
        "window": {"help": "reward-model frames per window"},
        "stride": {"help": "reward-model environment steps between the frames of a window"},
        "text_encoder": {"help": "reward-model text encoder of the task string", "choices": ("hash", "minilm")},
        "d_model": {"help": "reward-model width"},
        "n_layers": {"help": "reward-model temporal transformer layers"},
        "val_fraction": {"help": "fraction of each reward model's training rollouts held out for its early "
                                 "stopping (0: none, every round trains --reward-epochs)"},
        "patience": {"help": "reward-model early stopping: epochs without a better validation score"},
        "patience_steps": {"help": "reward-model early stopping: optimizer steps since the best validation score"},
        "min_steps": {"help": "reward-model early stopping: no stop and no best epoch before this many steps "
                              "(-1: TD's propagation floor)"},
        "weight_average": {"help": "reward-model weight averaging decay per optimizer step (0: none)"}})
    """How each round's reward model is trained (the options named above; the rest are TrainConfig's defaults,
    the observation set is ``obs``, and each round sets its seed, epochs and output directory)."""
    fixed_reward_steps: str = opt("matched", "how long the fixed baseline's reward model trains: matched (the loop's "
                                             "total reward-training steps, without a validation split) or "
                                             "converged (the rounds' early-stopping rule, to its own stop)",
                                  choices=FIXED_REWARD_STEPS)
    reward_schedule: str = opt("evolve", "the reward the rounds optimise: evolve (RLER: adapted every round), "
                                         "frozen (round 0's model for every round), given (--reward-model for "
                                         "every round) or sparse (1 at success, no model)", choices=SCHEDULES)
    reward_model: str | None = opt(None, "the reward model every round optimises with --reward-schedule given, e.g. "
                                         "an evolving run's fixed/reward/model (the fixed reward under the loop's "
                                         "rounds)", metavar="DIR")
    sigma: float | None = opt(None, "exploration standard deviation of collection, held-out rollouts and GRPO/PPO; "
                                    "every round starts exploring at it; evaluation is deterministic (default: "
                                    "the policy's own, about 0.1 for the BC start)")
    heldout_episodes: int = opt(0, "held-out rollouts of each round's policy (at the exploration std, --group-size "
                                   "per layout), never trained on: where the drift is measured; 0: none (the "
                                   "reward model is then scored on evaluation rollouts)")
    group_size: int = opt(8, "rollouts per initial layout of GRPO and of the held-out rollouts")
    collect_group_size: int = opt(1, "rollouts per initial layout of each round's collection (1: one per layout)")
    collect_ood: float = opt(0.0, "fraction of each round's collection and of its held-out rollouts drawn out of "
                                  "distribution (--ood on MT1's layouts; the evaluation's are fresh, so this needs "
                                  "--eval-layouts fresh): the loop's reward then sees the policy's attempts under "
                                  "the shift; 0: in distribution only")
    iql_steps: int = opt(2000, "IQL gradient steps per round (the fixed baseline gets R times as many)")
    iql_batch: int = opt(256, "IQL batch size")
    iql_beta: float = opt(0.3, "IQL's advantage inverse temperature β in exp(β·A/σ_A): larger leaves the behaviour "
                               "data further (0.3: the paper's value read as an inverse temperature; 1/0.3 ≈ 3.3: "
                               "read as a temperature)")
    iql_demos: str = opt("none", "the BC start's expert demos (those it was cloned from) in every IQL round's data "
                                 "and the fixed arm's: none, actor (the actor's AWR data only; the critics learn "
                                 "from the rollouts and give the demos' advantages) or all (critics and actor)",
                         choices=IQL_DEMOS)
    iql_demo_share: float = opt(0.0, "with --iql-demos: the fraction of each IQL batch drawn from the demos (0: "
                                     "every transition, rollout or demo, equally likely)")
    iql_gamma: float = opt(0.99, "IQL discount (the paper's real-world runs: 1.0)")
    iql_critic_lr: float = opt(3e-4, "IQL step size of the critics and the value function (the paper: 1e-4)")
    policy_episodes: int = opt(64, "online (ppo/grpo) interaction episodes per round (the fixed baseline gets R "
                                   "times as many)")
    policy_lr: float | None = opt(None, "policy learning rate (default: per algorithm)")
    threads: int = opt(1, "torch CPU threads")
    baseline: str = opt("none", "none, or fixed: after the loop, run the matched fixed-reward baseline (needs "
                                "--reward-schedule evolve)", choices=("none", "fixed"))
    stop_after: str | None = opt(None, "stop after this step, e.g. r0.reward or fixed.policy, for stepping through "
                                       "a run (default: run to the end)")

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        if self.obs in RENAMED:
            raise ValueError(f"--obs {self.obs!r} was renamed: use --obs {RENAMED[self.obs]} (observation sets are "
                             f"{', '.join(OBS_SETS)}; the default {DEFAULT_OBS_SET} reads the cameras and proprio)")
        choices = {"algo": tuple(names()), "reward_data": ("new", "all"), "policy_data": ("new", "all"),
                   "obs": OBS_SETS, "baseline": ("none", "fixed"), "reward_method": reward_methods(),
                   "reward_schedule": SCHEDULES, "iql_demos": IQL_DEMOS, "eval_layouts": LAYOUTS,
                   "fixed_reward_steps": FIXED_REWARD_STEPS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"--{name.replace('_', '-')}: unknown {getattr(self, name)!r}; choose from {allowed}")
        for name in ("rounds", "episodes_per_round", "eval_episodes", "iql_steps", "policy_episodes", "bc_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.reward_epochs < 1:
            raise ValueError(f"--reward-epochs must be >= 1, got {self.reward_epochs}")
        if self.fixed_reward_steps == "converged" and not self.reward.early_stopping:
            raise ValueError("--fixed-reward-steps converged trains to the rounds' early stop: give a validation "
                             "split and a patience (--reward-val-fraction with --reward-patience or "
                             "--reward-patience-steps)")
        if self.sigma is not None and not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"--sigma must be a positive number, got {self.sigma}")
        if not 0 <= self.iql_beta < math.inf:
            raise ValueError(f"--iql-beta must be >= 0, got {self.iql_beta}")
        if not 0 <= self.iql_gamma <= 1:
            raise ValueError(f"--iql-gamma must be in [0, 1], got {self.iql_gamma}")
        if not (math.isfinite(self.iql_critic_lr) and self.iql_critic_lr > 0):
            raise ValueError(f"--iql-critic-lr must be a positive number, got {self.iql_critic_lr}")
        if not 0 <= self.iql_demo_share < 1 or (self.iql_demo_share and self.iql_demos == "none"):
            raise ValueError(f"--iql-demo-share {self.iql_demo_share}: a fraction in [0, 1), with --iql-demos")
        if self.iql_demos != "none" and get_algorithm(self.algo).online:
            raise ValueError(f"--iql-demos {self.iql_demos}: the demos join an offline algorithm's data (--algo iql), "
                             f"not {self.algo}'s")
        if not 2 <= self.group_size <= GROUP_NOISE_STRIDE:
            raise ValueError(f"--group-size must be in [2, {GROUP_NOISE_STRIDE}], got {self.group_size}")
        if self.collect_group_size < 1 or self.episodes_per_round % self.collect_group_size:
            raise ValueError(f"--collect-group-size {self.collect_group_size} must be >= 1 and divide "
                             f"--episodes-per-round {self.episodes_per_round}")
        if not 0 <= self.collect_ood <= 1:
            raise ValueError(f"--collect-ood {self.collect_ood}: a fraction in [0, 1]")
        if self.collect_ood and self.eval_layouts != "fresh":
            raise ValueError("--collect-ood collects out of distribution on MT1's shifted layouts, which the "
                             "evaluation would reuse: add --eval-layouts fresh")
        if self.heldout_episodes < 0 or self.heldout_episodes % self.group_size:
            raise ValueError(f"--heldout-episodes {self.heldout_episodes} must be a multiple of --group-size "
                             f"{self.group_size} (whole groups per layout)")
        if (self.reward_schedule == "given") != (self.reward_model is not None):
            raise ValueError("--reward-model DIR goes with --reward-schedule given, and that schedule needs it")
        if self.reward_model is not None and not (Path(self.reward_model) / "config.json").exists():
            raise FileNotFoundError(f"--reward-model {self.reward_model}: no reward model there (no config.json)")
        if self.baseline == "fixed" and self.reward_schedule != "evolve":
            raise ValueError("--baseline fixed is matched to the evolving loop's reward training: use it with "
                             f"--reward-schedule evolve, not {self.reward_schedule}")
        if self.obs != "privileged" and not self.cameras:
            raise ValueError(f"--obs {self.obs} reads cameras: give at least one (--cameras)")
        parse_ood(self.ood)
        preset = TASK_PRESETS.get(self.task, DEFAULT_PRESET)
        self.num_demos = self.num_demos or preset["num_demos"]
        self.max_steps = self.max_steps or preset["max_steps"]
        if self.stop_after is not None and self.stop_after not in self.step_names():
            raise ValueError(f"--stop-after: unknown step {self.stop_after!r}; steps are {self.step_names()}")

    def step_names(self) -> list[str]:
        names = ["start"] + [f"r{k}.{s}" for k in range(self.rounds) for s in STEPS]
        return names + [f"fixed.{s}" for s in FIXED_STEPS]

    def key(self) -> dict[str, Any]:
        """What a resumed run must share with the run that wrote the state (not: where, threads, stepping)."""
        skip = {"out", "threads", "baseline", "stop_after"}
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in flat_dict(self).items()
                if k not in skip}

    @property
    def uses_model(self) -> bool:
        return self.reward_schedule != "sparse"

    @property
    def env_cameras(self) -> tuple[str, ...]:
        return self.cameras if self.obs != "privileged" else ()


def parse_ood(spec: str) -> tuple[str, float]:
    kind, _, value = spec.partition(":")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if kind not in ("shift-x", "layouts") or not math.isfinite(number):
        raise ValueError(f"--ood: {spec!r} is not shift-x:D (metres) or layouts:S (a construction seed)")
    return kind, number


def shift_layouts(env: Any, dx: float) -> Any:
    """Move every object/goal position of each sampled layout by ``dx`` along x (MetaWorld's rand_vec
    holds xyz triples; shifting all of them by the same amount keeps the task's own distance checks)."""
    sim = env.sim
    original = type(sim)._get_state_rand_vec

    def shifted() -> np.ndarray:
        vec = np.array(original(sim), dtype=np.float64)
        if vec.size % 3:
            raise ValueError(f"--ood shift-x: task {env.task!r} has a {vec.size}-value layout vector, not xyz "
                             "triples; use --ood layouts:S for it")
        vec[0::3] += dx
        return vec

    sim._get_state_rand_vec = shifted  # reset_model() looks it up on the instance
    return env


def make_split_env(cfg: RLERConfig, split: str, cameras: tuple[str, ...] = (), layouts: str = "mt1") -> Any:
    """The env of a split (``id`` or ``ood``) with ``layouts`` (``mt1`` or ``fresh``, :mod:`evta.envs.metaworld`);
    ``--ood shift-x:D`` moves the layouts it draws, ``layouts:S`` draws from construction seed ``S``."""
    def make(seed: int) -> Any:
        return make_env(cfg.task, cameras=cameras, size=cfg.size, max_steps=cfg.max_steps, seed=seed, layouts=layouts)

    if split == "id":
        return make(0)
    kind, value = parse_ood(cfg.ood)
    if kind == "layouts":
        return make(int(value))
    return shift_layouts(make(0), value)


def _gap(worse: float | None, better: float | None) -> float | None:
    if worse is None or better is None or not (math.isfinite(worse) and math.isfinite(better)):
        return None
    return float(worse - better)


def drift_verdict(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """Whether ``before`` (a model's scores) is worse than ``after`` by the drift gate: terminal MSE up by
    at least :data:`DRIFT_MSE`, or within-group τ_a down by at least :data:`DRIFT_GROUP_TAU` (a criterion
    that cannot be computed, e.g. no layout with both outcomes, does not count)."""
    mse_up = _gap(before.get("mse"), after.get("mse"))
    tau_down = _gap(after.get("group_tau_a"), before.get("group_tau_a"))
    present = bool((mse_up is not None and mse_up >= DRIFT_MSE - 1e-12)
                   or (tau_down is not None and tau_down >= DRIFT_GROUP_TAU - 1e-12))
    return {"mse_up": mse_up, "group_tau_a_down": tau_down, "present": present}


def policy_name(k: int) -> str:
    return "bc" if k == 0 else f"rler-{k}"


class RLERRun:
    """One run directory; each public method is one resumable step."""

    def __init__(self, cfg: RLERConfig):
        import torch

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.state_path = self.out / "state.json"
        self.state = self._load_state()
        self.store = EpisodeStore(self.out / "store")
        self._envs: dict[str, Any] = {}
        self.algorithm = configured_algorithm(cfg)

    # ------------------------------------------------------------------ state
    def _load_state(self) -> dict[str, Any]:
        fresh = {"format": STATE_FORMAT, "version": STATE_VERSION, "config": self.cfg.key(), "steps": {}}
        if not self.state_path.exists():
            return fresh
        try:
            state = json.loads(self.state_path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{self.state_path}: unreadable RLER state ({exc}); delete the run directory") from exc
        if state.get("format") != STATE_FORMAT or state.get("version") != STATE_VERSION:
            raise ValueError(f"{self.state_path}: not an RLER state file of version {STATE_VERSION}")
        # a state written before an option existed matches a run that leaves that option at its default
        defaults = {f.name: default for _, f, default, _ in option_fields(RLERConfig)}
        stored = {**{k: defaults[k] for k in self.cfg.key() if k not in state["config"]}, **state["config"]}
        if stored != self.cfg.key():
            diff = {k: (stored.get(k), v) for k, v in self.cfg.key().items() if stored.get(k) != v}
            raise ValueError(f"{self.state_path}: this run was started with another configuration "
                             f"{diff} (then, now); use another --out")
        return state

    def done(self, step: str) -> bool:
        return step in self.state["steps"]

    def result(self, step: str) -> dict[str, Any]:
        return self.state["steps"][step]

    def _finish(self, step: str, result: dict[str, Any]) -> None:
        self.state["steps"][step] = {**result, "finished": time.time()}
        write_json(self.state_path, self.state, indent=2)
        if self.cfg.stop_after == step:
            raise StopRequested(f"stopped after step {step} (--stop-after)")

    def step(self, name: str, fn: Any) -> dict[str, Any]:
        import torch

        if not self.done(name):
            # every step seeds itself, so a resumed run computes what an uninterrupted one would
            index = self.cfg.step_names().index(name)
            torch.manual_seed(self.cfg.seed * 1000 + index)
            self._finish(name, fn())
        return self.result(name)

    # ------------------------------------------------------------------ helpers
    def env(self, split: str, cameras: tuple[str, ...] | None = None, layouts: str = "mt1") -> Any:
        cameras = self.cfg.env_cameras if cameras is None else tuple(cameras)
        if (split, cameras, layouts) not in self._envs:
            self._envs[(split, cameras, layouts)] = make_split_env(self.cfg, split, cameras, layouts)
        return self._envs[(split, cameras, layouts)]

    @property
    def eval_cameras(self) -> tuple[str, ...]:
        # with held-out rollouts the reward models are scored there, so evaluation renders no cameras
        # (the policy reads the state)
        return () if self.cfg.heldout_episodes else self.cfg.env_cameras

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def explorer(self, policy: Any) -> Any:
        """The policy exploring at ``--sigma`` (unchanged without it)."""
        return policy if self.cfg.sigma is None else policy.with_std(self.cfg.sigma)

    def policy_dir(self, k: int | str) -> Path:
        return self.out / "policies" / (f"p{k}" if isinstance(k, int) else str(k))

    def reward_dir(self, k: int | str) -> Path:
        return self.out / ("fixed" if k == "fixed" else f"rounds/{k}") / "reward"

    def load_policy(self, k: int | str) -> Any:
        return GaussianPolicy.from_pretrained(self.policy_dir(k))

    def reward_model_dir(self, k: int | str) -> Path:
        """Where ``M_k`` is (``frozen``: round 0's model for every round; ``given``: ``--reward-model``)."""
        if self.cfg.reward_schedule == "given" and isinstance(k, int):
            return Path(self.cfg.reward_model)
        if self.cfg.reward_schedule == "frozen" and isinstance(k, int):
            k = 0
        return self.reward_dir(k) / "model"

    def load_reward(self, k: int | str) -> Any:
        """``M_k`` (``frozen``: round 0's model for every round; ``sparse``: None)."""

        if not self.cfg.uses_model:
            return None
        return load_model(self.reward_model_dir(k), expect={
            "window": self.cfg.window, "stride": self.cfg.stride, "obs_set": self.cfg.obs})

    def ids(self, source: str, rounds: range | list[int] | None = None, policy: str | None = None) -> list[int]:
        self.store.refresh()
        out = []
        for i, rec in enumerate(self.store.records):
            prov = rec["provenance"]
            if prov.get("source") != source or (policy is not None and prov.get("policy") != policy):
                continue
            if rounds is None or prov.get("round") in rounds:
                out.append(i)
        return out

    def _stored(self) -> dict[tuple[Any, Any, Any], int]:
        return {(r["provenance"].get("source"), r["provenance"].get("seed"), r["provenance"].get("policy")): i
                for i, r in enumerate(self.store.records)}

    def _rollouts(self, env: Any, actor: Any, seeds: list[int], source: str, name: str, round_: int,
                  split: str | None = None) -> list[int]:
        """Roll ``actor`` out on ``seeds`` into the store, skipping seeds already stored (resume); ``split="ood"``
        marks out-of-distribution rollouts (``meta["split"]``)."""

        have = self._stored()
        ids = []
        for seed in seeds:
            key = (source, int(seed), name)
            if key not in have:
                ep = rollout(env, actor, seed=int(seed))
                have[key] = self.store.append(ep, source=source, policy=name, round=round_, seed=int(seed), split=split)
            ids.append(have[key])
        return ids

    def _store_rollout(self, have: dict, layout: int, j: int, ep: Any, source: str, name: str, round_: int,
                       split: str | None = None) -> int:
        """Rollout ``j`` of a group (its noise drawn from ``layout·1000 + j``, GRPO's convention): stored with
        that noise seed as its seed and ``meta["group"]`` = the layout; one already stored is kept."""
        key = (source, noise_seed(layout, j), name)
        if key not in have:
            have[key] = self.store.append(ep, source=source, policy=name, round=round_, seed=key[1],
                                          group=int(layout), rollout=j, split=split)
        return have[key]

    def _group_rollouts(self, env: Any, policy: Any, layouts: list[int], source: str, name: str,
                        round_: int, group_size: int, split: str | None = None) -> list[int]:
        """``group_size`` stochastic rollouts of ``policy`` from each layout into the store (resumable)."""
        import torch

        have = self._stored()
        noise = torch.Generator()
        ids = []
        for layout in layouts:
            for j in range(group_size):
                key = (source, noise_seed(layout, j), name)
                if key not in have:
                    self._store_rollout(have, layout, j, group_rollout(env, policy, layout, j, noise)[0],
                                        source, name, round_, split)
                ids.append(have[key])
        return ids

    def layouts(self, namespace: str, count: int) -> list[int]:
        return [episode_seed(self.cfg.seed, self.cfg.task, i, namespace=f"rler/{namespace}") for i in range(count)]

    def demo_ids(self) -> list[int]:
        """With ``--iql-demos``: the BC start's expert demos in the store (``source="demo", policy="expert"``),
        the ones it was cloned from (its successful demos; all of them when none succeeded, as
        :func:`evta.rl.bc.clone_demos` does); stored the first time they are asked for, rendered with the
        reward model's cameras so that its relabelling reads them. Without the option: none."""
        if self.cfg.iql_demos == "none":
            return []
        from evta.envs.policies import ExpertPolicy

        # the start's demos: the expert on the ID env's layouts, episode seeds 0 … num_demos − 1 (bc_policy)
        have = self._stored()
        expert = ExpertPolicy(self.cfg.task)
        ids = []
        for seed in range(self.cfg.num_demos):
            key = (DEMO, seed, "expert")
            if key not in have:
                ep = rollout(self.env("id"), expert, seed=seed, max_steps=self.cfg.max_steps)
                have[key] = self.store.append(ep, source=DEMO, policy="expert", round=0, seed=seed)
            ids.append(have[key])
        return [i for i in ids if self.store.record(i)["success"]] or ids

    def iql_data(self, ids: list[int], rewards: Path) -> Any:
        """The offline data of a policy step: the rollouts ``ids`` and, with ``--iql-demos``, the start's demos
        (marked the actor's only for ``actor``), with the rewards the relabel step wrote to ``rewards``."""
        from evta.rl.iql import concat_transitions, transitions_from_store

        data = transitions_from_store(self.store, str(rewards), ids=ids)
        demos = self.demo_ids()
        if not demos:
            return data
        expert = transitions_from_store(self.store, str(rewards), ids=demos)
        return concat_transitions([data, expert], actor_only=[False, self.cfg.iql_demos == "actor"],
                                  demo=[False, True])

    # ------------------------------------------------------------------ steps
    def start(self) -> dict[str, Any]:
        policy, info = bc_policy(self.cfg.task, self.cfg.num_demos, BCConfig(epochs=self.cfg.bc_epochs),
                                 max_steps=self.cfg.max_steps, env=self.env("id", self.eval_cameras))
        policy.save_pretrained(self.policy_dir(0), extra={"rler": {"round": 0, "bc": info}})
        return {"bc": info, **self.evaluate(policy, policy_name(0), 0)}

    def evaluate(self, policy: Any, name: str, round_: int) -> dict[str, Any]:
        seeds = list(range(EVAL_SEED, EVAL_SEED + self.cfg.eval_episodes))
        out: dict[str, Any] = {}
        for split, source in (("id", EVAL_ID), ("ood", EVAL_OOD)):
            ids = self._rollouts(self.env(split, self.eval_cameras, self.cfg.eval_layouts),
                                 policy.as_env_policy(deterministic=True, name=name), seeds, source, name, round_)
            outcomes = [bool(self.store.record(i)["success"]) for i in ids]
            out[f"success_{split}"] = float(np.mean(outcomes))
            out[f"outcomes_{split}"] = outcomes
        return out

    def collects(self, k: int) -> bool:
        """Whether round ``k`` collects new data (GRPO's later rounds train on the previous GRPO rollouts)."""
        return not self.algorithm.groups_rollouts or k == 0

    def ood_share(self, units: int) -> int:
        """How many of ``units`` (episodes or groups) a collection draws out of distribution (``--collect-ood``)."""
        return int(round(self.cfg.collect_ood * units))

    def heldout_layouts(self, split: str) -> list[int]:
        """The held-out rollouts' layouts of a split (``id`` or ``ood``), the same every round."""
        groups = self.cfg.heldout_episodes // self.cfg.group_size
        n_ood = self.ood_share(groups)
        return self.layouts("heldout", groups - n_ood) if split == "id" else self.layouts("heldout-ood", n_ood)

    def _success(self, ids: list[int]) -> float | None:
        return float(np.mean([self.store.record(i)["success"] for i in ids])) if ids else None

    def collect(self, k: int) -> dict[str, Any]:
        name = policy_name(k)
        policy = self.explorer(self.load_policy(k))
        out: dict[str, Any] = {}
        ood: list[int] = []
        if not self.collects(k):
            out["skipped"] = f"the new data are round {k - 1}'s GRPO rollouts"
        elif self.cfg.collect_group_size == 1:
            n_ood = self.ood_share(self.cfg.episodes_per_round)
            actor = policy.as_env_policy(deterministic=False, name=name)
            ids = self._rollouts(self.env("id"), actor, [episode_seed(self.cfg.seed, self.cfg.task, i, namespace=f"rler/{k}")
                                                         for i in range(self.cfg.episodes_per_round - n_ood)], ROLLOUT, name, k)
            if n_ood:
                ood = self._rollouts(self.env("ood"), actor, [episode_seed(self.cfg.seed, self.cfg.task, i,
                                                                           namespace=f"rler/{k}/ood") for i in range(n_ood)],
                                     ROLLOUT, name, k, split="ood")
        else:
            g = self.cfg.collect_group_size
            groups = self.cfg.episodes_per_round // g
            n_ood = self.ood_share(groups)
            ids = self._group_rollouts(self.env("id"), policy, self.layouts(f"{k}/groups", groups - n_ood),
                                       ROLLOUT, name, k, g)
            if n_ood:
                ood = self._group_rollouts(self.env("ood"), policy, self.layouts(f"{k}/groups-ood", n_ood),
                                           ROLLOUT, name, k, g, split="ood")
        if self.collects(k):
            out.update(episodes=len(ids) + len(ood), data_success=self._success(ids + ood))
            if self.cfg.collect_ood:
                out.update(episodes_ood=len(ood), data_success_id=self._success(ids), data_success_ood=self._success(ood))
        if self.cfg.heldout_episodes:
            # the same layouts and noise seeds every round (and in every run of this seed): only the policy differs
            held = self._group_rollouts(self.env("id"), policy, self.heldout_layouts("id"), HELDOUT, name, k,
                                        self.cfg.group_size)
            ood_layouts = self.heldout_layouts("ood")
            held_ood = self._group_rollouts(self.env("ood"), policy, ood_layouts, HELDOUT, name, k,
                                            self.cfg.group_size, split="ood") if ood_layouts else []
            out.update(heldout=len(held) + len(held_ood), heldout_success=self._success(held + held_ood))
            if self.cfg.collect_ood:
                out.update(heldout_success_id=self._success(held), heldout_success_ood=self._success(held_ood))
        return out

    def _train_reward(self, ids: list[int], out_dir: Path, init: Any, seed: int, epochs: int,
                      max_steps: int = 0, early_stopping: bool = True) -> Any:
        """A reward model on ``ids``: with the configured early stopping (``early_stopping``), the weights of its
        best validation score; without, every epoch (or ``max_steps``) on every rollout."""
        # the policy needs the state in every stored observation; the reward model reads its set's keys only
        tcfg = dataclasses.replace(self.cfg.reward, epochs=epochs, seed=seed, obs_set=self.cfg.obs,
                                   max_steps=max_steps, out_dir=str(out_dir))
        if not early_stopping:
            tcfg = dataclasses.replace(tcfg, val_fraction=0.0, patience=0, patience_steps=0, min_steps=0)
        model = train(self.store.subset(ids), tcfg, model=init)
        # also when stopped at max_steps (train saves only full runs)
        model.save_pretrained(out_dir / "model")
        write_json(out_dir / "train_log.json", model.training_log, indent=2)
        return model

    def reward_ids(self, k: int, which: str) -> list[int]:
        """Round ``k``'s reward data: ``D_k`` (``which="new"``) or ``D_0 … D_k`` (``"all"``). With an
        algorithm whose rollouts come in groups (GRPO), ``D_0`` is round 0's collection and ``D_k`` (``k ≥ 1``)
        round ``k − 1``'s training rollouts."""
        rounds = [k] if which == "new" else list(range(k + 1))
        if not self.algorithm.groups_rollouts:
            return self.ids(ROLLOUT, rounds)
        ids: list[int] = []
        for j in rounds:
            ids += self.ids(ROLLOUT, [0]) if j == 0 else self.ids(GRPO_ROLLOUT, [j - 1])
        return ids

    def reward(self, k: int) -> dict[str, Any]:
        if not self.cfg.uses_model:
            return {"skipped": "sparse reward: no model", "train_episodes": 0, "train_steps": 0, "drift": None}
        previous = self.load_reward(k - 1) if k > 0 else None
        new = self.reward_ids(k, "new")
        out: dict[str, Any] = {
            "drift": reward_quality((self.store[i] for i in new), previous) if previous is not None else None}
        held = self.ids(HELDOUT, [k], policy_name(k))
        before = reward_quality((self.store[i] for i in held), previous) if previous is not None and held else None
        if self.cfg.reward_schedule == "frozen" and k > 0:
            model = previous
            out.update(train_episodes=0, train_steps=0, frozen=True)
        elif self.cfg.reward_schedule == "given":
            model = previous if previous is not None else self.load_reward(k)  # one model for every round
            out.update(train_episodes=0, train_steps=0, given=str(self.cfg.reward_model))
        else:
            ids = self.reward_ids(k, self.cfg.reward_data)
            model = self._train_reward(ids, self.reward_dir(k), previous, self.cfg.seed * 1000 + k,
                                       self.cfg.reward_epochs)
            out.update(train_episodes=len(ids), **training_summary(model.training_log))
        if held and self.cfg.collect_ood:  # the out-of-distribution part alone, where the policy's attempts move most
            # the OOD part by its layouts (a group rollout's stored seed is its noise seed): nothing is loaded
            layouts = set(self.heldout_layouts("ood"))
            ood = [i for i in held if self.store.record(i)["provenance"]["seed"] // GROUP_NOISE_STRIDE in layouts]
            if ood:
                after_ood = reward_quality((self.store[i] for i in ood), model)
                out.update(heldout_after_ood=after_ood)
                if previous is not None:
                    before_ood = reward_quality((self.store[i] for i in ood), previous)
                    out.update(heldout_before_ood=before_ood, drift_gate_ood=drift_verdict(before_ood, after_ood))
        if held:
            after = reward_quality((self.store[i] for i in held), model)
            out.update(heldout_before=before, heldout_after=after)
            if before is not None:
                # drift before it is corrected: the previous model against the new one on π_k's held-out rollouts
                out["drift_gate"] = drift_verdict(before, after)
                # and the previous model on the new policy against itself on its own policy's held-out rollouts
                own = self.result(f"r{k - 1}.reward").get("heldout_after")
                if own:
                    out["shift_gate"] = drift_verdict(before, own)
        return out

    def _relabel(self, model_key: int | str, ids: list[int], path: Path) -> dict[str, Any]:
        if not self.cfg.uses_model:
            sparse = RewardSpec("sparse", self.cfg.max_steps)
            relabel_with(self.store.subset(ids), path, lambda ep: (None, sparse.episode(ep)), {"reward": "sparse"})
        else:
            relabel(self.load_reward(model_key), self.store.subset(ids), path,
                    model_name=str(self.reward_dir(model_key).resolve()))
        return {"episodes": len(ids), "rewards": str(path.relative_to(self.out))}

    def policy_ids(self, k: int) -> list[int]:
        return self.ids(ROLLOUT, [k] if self.cfg.policy_data == "new" else range(k + 1))

    def relabel(self, k: int) -> dict[str, Any]:
        if self.algorithm.online:
            return {"skipped": f"{self.cfg.algo} is online: the reward enters per step"}
        return self._relabel(k, self.policy_ids(k) + self.demo_ids(), self.out / f"rounds/{k}/rewards.jsonl")

    def round_budget(self) -> int:
        """What one round's policy optimisation uses: updates (offline), or interaction episodes (whole
        iterations where the algorithm rounds to them)."""
        if not self.algorithm.online:
            return self.cfg.iql_steps
        return self.algorithm.episodes_used(Budget(episodes=self.cfg.policy_episodes))

    def reward_spec(self, model_key: int | str) -> RewardSpec:
        """The reward ``M_k`` gives (sparse without a model)."""
        model = self.load_reward(model_key)
        if model is None:
            return RewardSpec("sparse", self.cfg.max_steps)
        return RewardSpec(get_objective(self.cfg.reward_method).reward_kind, self.cfg.max_steps,
                          model_dir=str(self.reward_model_dir(model_key)), model=model)

    def _optimise(self, start: Any, model_key: int | str, ids: list[int], rewards: Path | None, seed: int,
                  iql_steps: int, episodes: int, first_round: int = 0, on_group: Any = None,
                  checkpoints: dict[int, Path] | None = None) -> tuple[Any, dict[str, Any]]:
        """``first_round``: where the run's training layouts start in the one stream every arm shares (round k
        of the loop continues after rounds 0 … k−1; the fixed arm covers them all from round 0).
        ``checkpoints``: ``{updates or interaction episodes: directory}`` where the policy is saved on the way."""
        checkpoints = checkpoints or {}
        pending = sorted(checkpoints)
        algorithm = self.algorithm.with_options(seed=seed, lr=self.cfg.policy_lr)
        budget = Budget(episodes=episodes, updates=iql_steps, layout_seed=self.cfg.seed,
                        first_episode=first_round * self.round_budget())
        callbacks = Callbacks(marks=pending, on_rollouts=on_group,
                              on_mark=lambda progress, policy: policy.save_pretrained(checkpoints[pending.pop(0)]))
        demo_info: dict[str, Any] = {}
        if not algorithm.online:
            data = self.iql_data(ids, rewards)  # relabelled by the relabel step
            if self.cfg.iql_demos != "none":
                demos = self.demo_ids()
                demo_info = {"demos": self.cfg.iql_demos, "demo_episodes": len(demos),
                             "demo_transitions": int(sum(self.store.record(i)["num_frames"] - 1 for i in demos))}
            result = algorithm.train(start, None, None, budget, callbacks, data=data)
        else:
            reward = self.reward_spec(model_key)

            def make_train_env() -> Any:
                return make_task_env(self.cfg.task, cameras=reward.cameras, size=self.cfg.size,
                                     max_steps=self.cfg.max_steps)

            result = algorithm.train(self.explorer(start), reward, make_train_env, budget, callbacks)
        info = {"algo": algorithm.name, **result.record, **demo_info}
        if result.history:
            info["history"] = result.history[-3:]
        return result.policy, info

    def policy(self, k: int) -> dict[str, Any]:
        on_group, stored = None, []
        if self.algorithm.groups_rollouts:
            # GRPO's rollouts are kept: the next round's reward data (rerun after a kill: stored ones are skipped)
            have = self._stored()

            def on_group(layout: int, episodes: list[Any]) -> None:
                stored.extend(self._store_rollout(have, layout, j, ep, GRPO_ROLLOUT, f"grpo-{k}", k)
                              for j, ep in enumerate(episodes))

        policy, info = self._optimise(self.load_policy(k), k, [] if self.algorithm.online else self.policy_ids(k),
                                      self.out / f"rounds/{k}/rewards.jsonl", self.cfg.seed * 1000 + k,
                                      self.cfg.iql_steps, self.cfg.policy_episodes, first_round=k, on_group=on_group)
        if on_group is not None:
            info["stored_rollouts"] = len(stored)
        policy.save_pretrained(self.policy_dir(k + 1), extra={"rler": {"round": k, "from": f"p{k}"}})
        return info

    def eval_round(self, k: int) -> dict[str, Any]:
        result = self.evaluate(self.load_policy(k + 1), policy_name(k + 1), k + 1)
        if self.cfg.heldout_episodes or not self.cfg.uses_model:
            return result  # the reward step scored M_k on π_k's held-out rollouts
        held_out = (self.store[i] for i in self.ids(EVAL_ID, [k], policy_name(k)))
        return {**result, "quality": reward_quality(held_out, self.load_reward(k))}

    # ------------------------------------------------------------------ the fixed baseline
    def fixed_reward_ids(self) -> list[int]:
        """The loop's reward data: every round's new data ``D_k``."""
        return sorted({i for k in range(self.cfg.rounds) for i in self.reward_ids(k, "new")})

    def fixed_reward(self) -> dict[str, Any]:
        budget = sum(self.result(f"r{k}.reward")["train_steps"] for k in range(self.cfg.rounds))
        ids = self.fixed_reward_ids()
        # Round 0's seed: the fixed model starts from the initialisation the loop's first model had.
        if self.cfg.fixed_reward_steps == "converged":  # the rounds' early-stopping rule, to its own stop
            model = self._train_reward(ids, self.reward_dir("fixed"), None, self.cfg.seed * 1000,
                                       self.cfg.reward_epochs)
        else:  # as many epochs as the budget could need; training stops at exactly the loop's total step count
            model = self._train_reward(ids, self.reward_dir("fixed"), None, self.cfg.seed * 1000,
                                       epochs=10_000, max_steps=budget, early_stopping=False)
        return {"train_episodes": len(ids), **training_summary(model.training_log), "budget": budget,
                "steps_rule": self.cfg.fixed_reward_steps}

    def fixed_relabel(self) -> dict[str, Any]:
        if self.algorithm.online:
            return {"skipped": f"{self.cfg.algo} is online"}
        return self._relabel("fixed", self.ids(ROLLOUT, range(self.cfg.rounds)) + self.demo_ids(),
                             self.out / "fixed/rewards.jsonl")

    def fixed_policy(self) -> dict[str, Any]:
        r = self.cfg.rounds
        per_round = self.round_budget()
        checkpoints = {j * per_round: self.policy_dir(f"fixed-{j}") for j in range(1, r)}
        # the seeds of the loop's round 0 (shared across arms): the same start, and for GRPO the same
        # layouts and exploration noise, in the same order, as the loop's rounds 0 … R−1
        policy, info = self._optimise(self.load_policy(0), "fixed", self.ids(ROLLOUT, range(r)),
                                      self.out / "fixed/rewards.jsonl", self.cfg.seed * 1000,
                                      r * self.cfg.iql_steps, r * self.cfg.policy_episodes, first_round=0,
                                      checkpoints=checkpoints if self.algorithm.exact_marks else None)
        policy.save_pretrained(self.policy_dir("fixed"), extra={"rler": {"baseline": "fixed", "from": "p0"}})
        return info

    def fixed_eval(self) -> dict[str, Any]:
        r = self.cfg.rounds
        curve = []
        for j in range(1, r):
            if self.policy_dir(f"fixed-{j}").exists():
                ev = self.evaluate(self.load_policy(f"fixed-{j}"), f"fixed-{j}", j)
                curve.append({"round": j, "success_id": ev["success_id"], "success_ood": ev["success_ood"]})
        result = self.evaluate(self.load_policy("fixed"), "fixed", r)
        curve.append({"round": r, "success_id": result["success_id"], "success_ood": result["success_ood"]})
        model = self.load_reward("fixed")
        if self.cfg.heldout_episodes:
            per_round = {k: reward_quality((self.store[i] for i in self.ids(HELDOUT, [k], policy_name(k))), model)
                         for k in range(r)}
            return {**result, "curve": curve, "quality": per_round[0], "quality_final": None,
                    "quality_heldout": per_round}
        start = (self.store[i] for i in self.ids(EVAL_ID, [0], policy_name(0)))
        final = (self.store[i] for i in self.ids(EVAL_ID, [r], "fixed"))
        return {**result, "curve": curve, "quality": reward_quality(start, model),
                "quality_final": reward_quality(final, model)}

    # ------------------------------------------------------------------ driver
    def run(self) -> dict[str, Any]:
        try:
            self.step("start", self.start)
            for k in range(self.cfg.rounds):
                self.step(f"r{k}.collect", lambda k=k: self.collect(k))
                self.step(f"r{k}.reward", lambda k=k: self.reward(k))
                self.step(f"r{k}.relabel", lambda k=k: self.relabel(k))
                self.step(f"r{k}.policy", lambda k=k: self.policy(k))
                self.step(f"r{k}.eval", lambda k=k: self.eval_round(k))
                write_report(self)
            if self.cfg.baseline == "fixed":
                self.step("fixed.reward", self.fixed_reward)
                self.step("fixed.relabel", self.fixed_relabel)
                self.step("fixed.policy", self.fixed_policy)
                self.step("fixed.eval", self.fixed_eval)
            return write_report(self)
        finally:
            self.close()


def configured_algorithm(cfg: RLERConfig) -> Algorithm:
    """``cfg.algo`` with the loop's options for it: ``--group-size`` for an algorithm that rolls out in groups
    per layout, ``--iql-batch`` / ``--iql-beta`` / ``--iql-gamma`` / ``--iql-critic-lr`` for an offline one (each
    where its config has the field)."""
    algorithm = get_algorithm(cfg.algo)
    options: dict[str, Any] = {}
    if algorithm.groups_rollouts:
        options["group_size"] = cfg.group_size
    if not algorithm.online:
        options.update(batch_size=cfg.iql_batch, beta=cfg.iql_beta, gamma=cfg.iql_gamma, critic_lr=cfg.iql_critic_lr,
                       value_lr=cfg.iql_critic_lr, demo_share=cfg.iql_demo_share)
    have = {f.name for f in dataclasses.fields(algorithm.config)}
    return algorithm.with_options(**{k: v for k, v in options.items() if k in have})


def run_rler(cfg: RLERConfig) -> dict[str, Any]:
    """Run (or resume) the loop and, with ``baseline="fixed"``, the baseline; returns ``rounds.json``'s content."""
    return RLERRun(cfg).run()


# ---------------------------------------------------------------------- report
TRAINING_KEYS = ("val_episodes", "best_step", "best_epoch", "best_val_score", "stopped_early", "epochs_run")


def training_summary(log: dict[str, Any]) -> dict[str, Any]:
    """What a round reports of its reward model's training: the steps it ran and, with early stopping, where
    its best validation score was, whether it stopped there (converged) or ran out of epochs, and that score."""
    out: dict[str, Any] = {"train_steps": int(log["step"])}
    if log.get("val_episodes"):
        out.update(val_episodes=int(log["val_episodes"]), best_step=log.get("best_step"),
                   best_epoch=log.get("best_epoch"), best_val_score=log.get("best_score"),
                   stopped_early=bool(log.get("stopped_early")), epochs_run=int(log["epoch"]))
    return out


def _policy_update(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if k not in ("history", "finished")}


def summary(run: RLERRun) -> dict[str, Any]:
    cfg, get = run.cfg, run.state["steps"].get
    start = get("start")
    budget = run.round_budget()
    rows = []
    for k in range(cfg.rounds):
        row: dict[str, Any] = {"round": k, "data_policy": policy_name(k), "policy": policy_name(k + 1),
                               "budget": (k + 1) * budget}
        if get(f"r{k}.collect"):
            co = get(f"r{k}.collect")
            row.update({key: co[key] for key in ("data_success", "heldout_success", "data_success_id",
                                                 "data_success_ood", "heldout_success_id", "heldout_success_ood")
                        if key in co})
        if get(f"r{k}.reward"):
            rw = get(f"r{k}.reward")
            row.update(reward_train_episodes=rw["train_episodes"], reward_train_steps=rw["train_steps"],
                       drift=rw["drift"], reward_training={k: rw[k] for k in TRAINING_KEYS if k in rw})
            for key in ("heldout_before", "heldout_after", "drift_gate", "shift_gate", "heldout_before_ood",
                        "heldout_after_ood", "drift_gate_ood"):
                if key in rw:
                    row[key] = rw[key]
            row["drift_present"] = rw["drift_gate"]["present"] if "drift_gate" in rw else None
            row["previous_degraded"] = rw["shift_gate"]["present"] if "shift_gate" in rw else None
            row["drift_present_ood"] = rw["drift_gate_ood"]["present"] if "drift_gate_ood" in rw else None
        if get(f"r{k}.policy"):
            row["policy_update"] = _policy_update(get(f"r{k}.policy"))
        if get(f"r{k}.eval"):
            ev = get(f"r{k}.eval")
            row.update(success_id=ev["success_id"], success_ood=ev["success_ood"],
                       quality=row.get("heldout_after", ev.get("quality")))
        rows.append(row)
    curve = []
    if start is not None:
        curve.append({"budget": 0, "policy": policy_name(0), "success_id": start["success_id"],
                      "success_ood": start["success_ood"]})
        curve += [{"budget": r["budget"], "policy": r["policy"], "success_id": r["success_id"],
                   "success_ood": r["success_ood"]} for r in rows if "success_id" in r]
    fixed = None
    if get("fixed.eval"):
        ev = get("fixed.eval")
        fr = get("fixed.reward")
        fixed = {"success_id": ev["success_id"], "success_ood": ev["success_ood"], "quality": ev["quality"],
                 "quality_final": ev["quality_final"], "reward_train_steps": fr["train_steps"],
                 "reward_steps_rule": fr.get("steps_rule", "matched"),
                 "reward_training": {k: fr[k] for k in TRAINING_KEYS if k in fr},
                 "policy_update": _policy_update(get("fixed.policy")),
                 "curve": curve[:1] + [{"budget": c["round"] * budget, "policy": "fixed" if c["round"] == cfg.rounds
                                        else f"fixed-{c['round']}", "success_id": c["success_id"],
                                        "success_ood": c["success_ood"]} for c in ev.get("curve", [])]}
        if "quality_heldout" in ev:
            fixed["quality_heldout"] = ev["quality_heldout"]
    return {"config": flat_dict(cfg), "start": None if start is None else {
        "success_id": start["success_id"], "success_ood": start["success_ood"], "bc": start["bc"]},
        "budget_unit": run.algorithm.budget_unit, "round_budget": budget,
        "rounds": rows, "curve": curve, "fixed": fixed, "store_episodes": len(run.store)}


def _f(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _yes(value: bool | None) -> str:
    return "n/a" if value is None else ("yes" if value else "no")


def write_report(run: RLERRun) -> dict[str, Any]:
    data = summary(run)
    out = run.out
    write_json(out / "rounds.json", data, indent=2)
    cfg = run.cfg
    per_round = (f"early stopping on {cfg.reward_val_fraction:.0%} of each round's rollouts"
                 if cfg.reward.early_stopping else f"{cfg.reward_epochs} epochs per round")
    reward = {"evolve": f"{cfg.reward_method} on {cfg.obs}, adapted on {cfg.reward_data} data, {per_round}",
              "frozen": f"{cfg.reward_method} on {cfg.obs}, round 0's model for every round",
              "given": f"the model {cfg.reward_model} for every round",
              "sparse": "sparse (1 at success)"}[cfg.reward_schedule]
    demos = "" if cfg.iql_demos == "none" else f" + the start's expert demos ({cfg.iql_demos})"
    lines = [f"# RLER on {cfg.task} (seed {cfg.seed}, reward schedule {cfg.reward_schedule})", "",
             f"{cfg.rounds} rounds, policy: {run.algorithm.describe()} ({data['round_budget']} "
             f"{run.algorithm.budget_unit} per round{'' if run.algorithm.online else ', data ' + cfg.policy_data}"
             f"{demos}), "
             "exploration σ "
             f"{'of the policy' if cfg.sigma is None else cfg.sigma}, reward: {reward}. Success over "
             f"{cfg.eval_episodes} fixed episodes per split (OOD: {cfg.ood}), deterministic actions.", "",
             "| policy | trained in | success ID | success OOD | data success | held-out success | M_k MSE ↓ | "
             "M_k τ_a ↑ | M_k group τ_a ↑ | M_k residual →0 | M_{k−1} MSE | M_{k−1} group τ_a | drift present |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    if data["start"]:
        lines.append(f"| bc (π_0) | start | {_f(data['start']['success_id'])} | {_f(data['start']['success_ood'])} "
                     "| | | | | | | | | |")
    for row in data["rounds"]:
        q, b = row.get("quality") or {}, row.get("heldout_before") or row.get("drift") or {}
        lines.append(f"| {row['policy']} (π_{row['round'] + 1}) | round {row['round']} | {_f(row.get('success_id'))} "
                     f"| {_f(row.get('success_ood'))} | {_f(row.get('data_success'))} "
                     f"| {_f(row.get('heldout_success'))} | {_f(q.get('mse'), 3)} | {_f(q.get('tau_a'))} "
                     f"| {_f(q.get('group_tau_a'))} | {_f(q.get('residual'), 4)} | {_f(b.get('mse'), 3)} "
                     f"| {_f(b.get('group_tau_a'))} | {_yes(row.get('drift_present'))} |")
    if data["fixed"]:
        fx = data["fixed"]
        q = fx["quality"] or {}
        lines.append(f"| fixed (matched) | once | {_f(fx['success_id'])} | {_f(fx['success_ood'])} | | | "
                     f"{_f(q.get('mse'), 3)} | {_f(q.get('tau_a'))} | {_f(q.get('group_tau_a'))} "
                     f"| {_f(q.get('residual'), 4)} | | | |")
    held = "held-out rollouts (at the exploration σ, grouped by layout)" if cfg.heldout_episodes else \
        "evaluation rollouts"
    lines += ["", f"M_k: round k's reward model on π_k's {held}; M_{{k−1}}: the previous model on the same "
              f"rollouts{' ' if cfg.heldout_episodes else ' (here: on the new training data D_k) '}before "
              f"adaptation. Drift present: M_{{k−1}}'s terminal MSE above M_k's by ≥ {DRIFT_MSE} or its "
              f"within-group τ_a below M_k's by ≥ {DRIFT_GROUP_TAU} (needs held-out rollouts). Theorem 1 puts "
              "the residual mean(p̂_{t+s} − p̂_t) at 0 for a model calibrated to the rollout policy. The fixed "
              "row's reward columns: its model on π_0's rollouts.", ""]
    if data["fixed"]:
        fx = data["fixed"]
        rule = "to its own early stop" if fx["reward_steps_rule"] == "converged" else "matched"
        lines.append(f"Budgets: fixed reward model {fx['reward_train_steps']} optimizer steps ({rule}; the loop's "
                     f"total: {sum(r.get('reward_train_steps', 0) for r in data['rounds'])}); policy "
                     f"{ {k: v for k, v in fx['policy_update'].items() if k not in ('train_success', 'group_tau_a')} }.")
    if cfg.collect_ood:
        lines += ["", f"Collection and held-out rollouts: {cfg.collect_ood:.0%} out of distribution ({cfg.ood} on MT1's "
                  "layouts; evaluation on fresh ones). Their out-of-distribution part alone:", "",
                  "| round | data success OOD | held-out success OOD | M_k MSE | M_k group τ_a | M_{k−1} MSE | "
                  "M_{k−1} group τ_a | drift present |", "|---|---|---|---|---|---|---|---|"]
        for row in data["rounds"]:
            a, b = row.get("heldout_after_ood") or {}, row.get("heldout_before_ood") or {}
            lines.append(f"| {row['round']} | {_f(row.get('data_success_ood'))} | {_f(row.get('heldout_success_ood'))} "
                         f"| {_f(a.get('mse'), 3)} | {_f(a.get('group_tau_a'))} | {_f(b.get('mse'), 3)} "
                         f"| {_f(b.get('group_tau_a'))} | {_yes(row.get('drift_present_ood'))} |")
    stops = [(f"round {r['round']}", r.get("reward_training") or {}) for r in data["rounds"]]
    if data["fixed"]:
        stops.append(("fixed", data["fixed"]["reward_training"]))
    stops = [(name, t) for name, t in stops if t.get("val_episodes")]
    if stops:
        lines += ["", "Reward-model early stopping (validation split of each model's own training rollouts): " +
                  "; ".join(f"{name}: best at step {t['best_step']} (epoch {t['best_epoch']}, validation score "
                            f"{_f(t['best_val_score'], 4)}), {'stopped there' if t['stopped_early'] else 'ran out of epochs'}"
                            f" after {t['epochs_run']} epochs" for name, t in stops) + "."]
    lines += ["", "![rounds](rounds.png)", ""]
    write_atomic(out / "REPORT.md", "\n".join(lines).encode())
    plot_rounds(data, out / "rounds.png")
    return data


def plot_rounds(data: dict[str, Any], path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.4))
    FigureCanvasAgg(fig)
    ax, ax2 = fig.subplots(1, 2)
    for label, curve, markers in (("loop", data["curve"], ("o", "s")),
                                  ("fixed", (data["fixed"] or {}).get("curve", []), ("^", "v"))):
        for split, marker in zip(("id", "ood"), markers):
            if curve:
                ax.plot([c["budget"] for c in curve], [c[f"success_{split}"] for c in curve], marker=marker,
                        label=f"{label} {split.upper()}")
    ax.set_xlabel(data["budget_unit"])
    ax.set_ylabel("success")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    ax.set_title("policy success")
    rows = [r for r in data["rounds"] if "success_id" in r]
    xs = [r["round"] for r in rows]
    if any("heldout_after" in r for r in rows):
        ax2.plot(xs, [(r.get("heldout_after") or {}).get("mse", math.nan) for r in rows], marker="o",
                 label="M_k (adapted)")
        ax2.plot(xs, [(r.get("heldout_before") or {}).get("mse", math.nan) for r in rows], marker="s",
                 label="M_{k−1} (before adaptation)")
        ax2.set_ylabel("terminal MSE on π_k's held-out rollouts")
        ax2.set_title("drift")
    else:
        ax2.plot(xs, [(r.get("quality") or {}).get("residual", math.nan) for r in rows], marker="o",
                 label="M_k on π_k eval rollouts")
        ax2.plot(xs, [(r.get("drift") or {}).get("residual", math.nan) for r in rows], marker="s",
                 label="M_{k−1} on D_k (drift)")
        ax2.axhline(0.0, color="grey", lw=0.8)
        ax2.set_ylabel("mean(p̂_{t+s} − p̂_t)")
        ax2.set_title("temporal-consistency residual")
    ax2.set_xticks(range(data["config"]["rounds"]))
    ax2.set_xlabel("round k")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    write_atomic(path, buf.getvalue())
