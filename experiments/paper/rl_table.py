"""The reward comparison table: six rewards × MetaWorld tasks × seeds, same BC start, same budget, paired.

Per task (prepared once, shared by every cell of the task):

1. the few-shot BC start policy (``evta rl``'s cache), evaluated on the fixed evaluation episodes;
2. a **gate set**: ``--gate-groups`` initial layouts × ``--group-size`` stochastic rollouts of the BC start
   at the exploration ``--sigma`` of the RL runs. It measures the fraction of groups with mixed outcomes
   (what GRPO can learn from) and every reward's quality on the policy's own data: held-out τ_a of the
   terminal p̂ against the outcome, and the within-group τ_a and closeness Spearman of episode returns
   (:mod:`evta.eval.metrics`), and the failure ordering by closeness under the closest approach and the end
   value (:func:`evta.rl.starts.failure_ordering`);
3. reward models trained on ``--rm-layouts`` × ``--group-size`` further rollouts of the same policy at the
   same σ (``progress`` on expert demonstrations): ``mc``, ``evta`` (TD) and ``evta_soft`` (TD on soft
   targets from :func:`evta.training.augment.soft_target_episodes`, ``--soft-distance`` the failures' distance),
   each with early stopping on a validation split
   of its training rollouts (``--rm-epochs`` cap, ``--rm-patience``; TD's target network updated every
   ``--rm-ema-every`` steps). A model whose held-out τ_a is below
   ``--gate`` is reported as missing the gate; its cells are run and marked, never silently pooled.

Then one ``evta rl`` cell per (task, reward, seed): ``--algo`` (episode-level GRPO unless told otherwise;
any algorithm of :mod:`evta.rl.algorithms`, with its ``--<algo>-<field>`` options, e.g. ``--algo ppo
--ppo-gamma 1`` or ``--grpo-advantage step``) for ``--episodes`` interaction episodes from the BC start at
σ, success on ``--eval-episodes`` fixed evaluation episodes at the end and
``--curve-eval-episodes`` at each curve point. Every cell of a seed sees the same training layouts and
exploration noise. The summary pairs cells over (task, seed): ``evta − X`` for every other reward and the
BC start, with the sign-flip test, Holm's correction over the family, and 95 % t intervals (:mod:`evta.eval.stats`).

An extra set of cells (``--extra-task``) trains the ``evta`` and ``mc`` reward models on
``--extra-obs-set`` (default the cameras plus proprioception) instead of the privileged simulator state
of the main cells, on the same rollouts (the policy reads the state; rendering does not change them).

Everything lands under ``--out-dir`` (relative paths); finished pieces are skipped on a rerun, so a killed
run resumes where it stopped. ``--workers`` processes run tasks' preparation and cells side by side.

    .venv/bin/python experiments/paper/rl_table.py --pilot --tasks push-v3 coffee-push-v3 hammer-v3 plate-slide-v3
    .venv/bin/python experiments/paper/rl_table.py --background        # the full table, detached; log in OUT/table.log
    .venv/bin/python experiments/paper/rl_table.py --summary-only      # the table from the cells finished so far

Writes OUT/table.json, OUT/table.md, OUT/curves_<task>_<obs set>.png (success along training) and
OUT/dynamics_<task>_<obs set>.png (per iteration: the groups that all fail, the reward's failure ordering).
"""

# No `from __future__ import annotations`: tests load this file by its path, outside sys.modules, where a
# dataclass cannot resolve string annotations (TableConfig's).
import argparse
import concurrent.futures as cf
import dataclasses
import json
import multiprocessing as mp
import os
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import opt, same_as
from evta.data.collect import CollectConfig
from evta.parallel import exit_with_parent
from evta.results import write_json
from evta.rl.reward import REWARDS
from evta.rl.run import CellConfig
from evta.training import TrainConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared options, also when loaded by its path
from _paper_options import ConfigParser, PaperOptions, option_values  # noqa: E402

MODEL_METHOD = {"mc": "mc", "progress": "progress", "evta": "td", "evta_soft": "td"}
CAMERAS = ("corner", "gripperPOV")
GATE_SEED, RM_SEED, DEMO_SEED, RM_BC_SEED = 4_000_000, 3_000_000, 5_000_000, 6_000_000
BC_LAYOUT_SEED = 3000  # MT1 construction seed of the BC policy's reward-data layouts
REFERENCE = "evta"
# per GRPO iteration: what the sparse outcome gives (groups that all fail give it nothing) and what the reward adds
DYNAMICS = ("episodes", "train_success", "all_failure_fraction", "failure_ordering", "failure_ordering_groups")


class TaskCount(tuple):
    """One ``TASK=N`` of ``--num-demos``: the pair ``(task, n)`` (also made from a pair)."""

    def __new__(cls, value: str | Sequence[Any]) -> "TaskCount":
        if isinstance(value, str):
            task, _, n = value.partition("=")
            if not task or not n.isdigit() or int(n) < 1:
                raise argparse.ArgumentTypeError(f"{value!r}: expected TASK=N with N >= 1 (e.g. pick-place-v3=5)")
            value = (task, int(n))
        return super().__new__(cls, value)


@dataclasses.dataclass
class TableConfig:
    """The options of ``rl_table.py`` (each cell's :class:`evta.rl.run.CellConfig` is made from them); the
    ``--<algo>-<field>`` options follow them on the command line, their values in ``algorithm_options``."""

    tasks: list[str] = opt(["coffee-push-v3", "hammer-v3", "drawer-close-v3"], "MetaWorld tasks of the main cells",
                           nargs="+")
    rewards: list[str] = same_as(CellConfig, "reward", default=list(REWARDS), nargs="+",
                                 help="rewards compared: a cell per main task, reward and seed")
    seeds: list[int] = same_as(PaperOptions, "seeds", default=[0, 1, 2, 3, 4, 5])
    episodes: int = same_as(CellConfig, "episodes", default=256, help="interaction episodes per cell (the budget)")
    algo: str = same_as(CellConfig, "algo", default="grpo", help="the cells' policy optimiser (its options: "
                                                                 "--ALGO-FIELD)")
    sigma: float = same_as(PaperOptions, "sigma")
    group_size: int = opt(8, "rollouts per layout of the gate set and the reward data (GRPO's own: --grpo-group-size)")
    eval_episodes: int = same_as(CellConfig, "eval_episodes", default=100,
                                 help="fixed evaluation episodes of a final policy")
    num_demos: list[TaskCount] = opt([], "expert demos the BC start of a task is cloned from, TASK=N (a task not "
                                         "named: its preset's); few demos give the few-shot starts whose groups "
                                         "mostly all fail", nargs="+", metavar="TASK=N")
    eval_layouts: str = same_as(CellConfig, "eval_layouts")
    curve_points: int = same_as(CellConfig, "curve_points")
    curve_eval_episodes: int = same_as(CellConfig, "curve_eval_episodes", default=20,
                                       help="evaluation episodes per curve point")
    max_steps: int = same_as(CellConfig, "max_steps", default=150, help="episode cap of every rollout")
    gate_groups: int = opt(16, "layouts of the gate set")
    gate: float = opt(0.8, "least held-out tau_a a reward model must reach")
    gate_ordering: float | None = opt(None, "least failure ordering (Spearman with closeness among a group's "
                                            "failures) a reward model must also reach on the gate set (default: "
                                            "not gated on it)")
    rm_layouts: int = opt(32, "layouts of the reward models' training rollouts (the start's own; another count than "
                              "32 names its own obs root, -rmlN)")
    rm_demos: int = opt(20, "expert demos for the progress reward")
    rm_epochs: int = same_as(TrainConfig, "epochs", default=60, help="epoch cap of reward-model training")
    rm_patience: int = same_as(TrainConfig, "patience", default=8, help="early-stopping patience (epochs)")
    rm_ema_every: int = same_as(TrainConfig, "ema_every", default=4,
                                help="TD reward models' target update interval K (the demo preset's; with the "
                                     "paper's 16 TD ran to a 60-epoch cap on two of three tasks)")
    rm_val_fraction: float = same_as(TrainConfig, "val_fraction", default=0.2,
                                     help="fraction of the reward models' training rollouts held out for early "
                                          "stopping")
    obs_set: str = same_as(TrainConfig, "obs_set", default="privileged",
                           help="what the main cells' reward models read")
    extra_task: str = opt("coffee-push-v3", "task of the extra cells ('' for none)")
    extra_obs_set: str = same_as(TrainConfig, "obs_set", default="cameras+proprio",
                                 help="what the extra cells' reward models read")
    extra_rewards: list[str] = opt(["evta", "mc"], "rewards of the extra cells (reward models only)", nargs="+",
                                   choices=list(MODEL_METHOD))
    workers: int = same_as(PaperOptions, "workers")
    out_dir: str = same_as(PaperOptions, "out_dir", default="runs/rl_table")
    pilot: bool = opt(False, "only the start rule: per task, BC starts from --pilot-demos demos measured on gate sets")
    pilot_demos: list[int] = opt([1, 2, 3, 5, 8], "demo counts the pilot tries, in order, up to the first that "
                                                  "passes the start rule", nargs="+")
    pilot_closeness: str = opt("closest", "what the start rule's failures must differ in: closest (the object's "
                                          "closest approach to its goal) or lift (how high it was lifted: the "
                                          "stage a pick task's failure reached)", choices=["closest", "lift"])
    remeasure: bool = opt(False, "measure every reward asked for on the gate set again, also where a prepared set "
                                 "has it (trained models are reused, not retrained)")
    prepare_only: bool = opt(False, "prepare every task (start, gate set, reward models and their gate results) and "
                                    "stop: the reward's failure ordering is measured before any cell runs")
    soft_distance: str = opt("mean", "evta_soft's failure distance (evta.training.augment): mean (the trajectory's "
                                     "mean embedding to the success centres) or closest (the failure's closest "
                                     "frame to the centres of the successes' last frames); another than mean trains "
                                     "rm_evta_soft-<distance>", choices=["mean", "closest"])
    rm_data: str = opt("start", "reward models' training rollouts: the start's own at σ (--rm-layouts × "
                                "--group-size), or with them --rm-bc-rollouts of the calibrated BC policy (35-65 % "
                                "success)", choices=["start", "bc+start"])
    rm_bc_rollouts: int = opt(160, "BC-policy rollouts of --rm-data bc+start")
    rm_data_layouts: str = opt("mt1", "layouts of the reward models' training rollouts: mt1 (MetaWorld's 50 fixed "
                                      "ones: the start's of construction seed 0, the BC policy's of seed 3000) or "
                                      "fresh (a new layout per group of start rollouts and per BC-policy rollout, "
                                      "from seeds no gate, evaluation or GRPO episode uses; names the set -rmfresh)",
                               choices=["mt1", "fresh"])
    rm_bc_schedule: str | None = same_as(CollectConfig, "bc_schedule",
                                         help="BC schedule JSON of --rm-data bc+start, from `evta calibrate-bc` "
                                              "(default: the packaged one)")
    summary_only: bool = opt(False, "write the table from what is finished")
    background: bool = same_as(PaperOptions, "background")
    doc: str | None = opt(None, "also write the tables into this markdown file, between "
                                "<!-- measured:rl_table:start --> and <!-- measured:rl_table:end --> (e.g. docs/RL.md; "
                                "the rest of the file is kept)")
    algorithm_options: dict[str, Any] = dataclasses.field(default_factory=dict)
    """the ``--<algo>-<field>`` options' values by ``dest`` (``grpo_advantage``), read by :func:`algorithm`"""


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


class Sittings:
    """``runs.json``: one entry per sitting (one invocation that runs the table), its wall seconds brought up
    to date after every finished job, so a sitting that was stopped still counts, up to its last finished job."""

    def __init__(self, path: Path):
        self.path = path
        self.entries = json.loads(path.read_text()) if path.exists() else []
        self.started: float | None = None

    def start(self) -> None:
        self.started = time.time()
        self.entries.append({"started": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started)),
                             "seconds": 0.0, "finished": False})
        write_json(self.path, self.entries)

    def tick(self, finished: bool = False) -> None:
        if self.started is None:
            return
        self.entries[-1].update(seconds=time.time() - self.started, finished=finished)
        write_json(self.path, self.entries)

    def wall(self) -> dict[str, Any]:
        """Summed wall seconds, and how many sittings there were and how many were stopped before the end
        (entries written before sittings were tracked are finished ones)."""
        return {"wall_seconds": float(sum(e["seconds"] for e in self.entries)), "sittings": len(self.entries),
                "sittings_stopped": sum(not e.get("finished", True) for e in self.entries)}


def task_root(args: TableConfig, task: str) -> Path:
    return Path(args.out_dir) / task


def obs_root(args: TableConfig, task: str, obs_set: str) -> Path:
    """A task's gate set, reward data and models for one start, observation set and reward-data mix."""
    data = "" if args.rm_data == "start" else f"-rm{args.rm_data.replace('+', '')}{args.rm_bc_rollouts}"
    layouts = "" if args.rm_layouts == 32 else f"-rml{args.rm_layouts}"
    fresh = "-rmfresh" if args.rm_data_layouts == "fresh" else ""
    return task_root(args, task) / f"obs-{obs_set}{start_tag(args, task)}{data}{layouts}{fresh}"


def model_dir(args: TableConfig, task: str, obs_set: str, reward: str) -> Path:
    """A reward model's directory in its obs root: ``rm_<reward>``, and for ``evta_soft`` with another
    ``--soft-distance`` than mean ``rm_evta_soft-<distance>``."""
    name = f"rm_{reward}"
    if reward == "evta_soft" and getattr(args, "soft_distance", "mean") != "mean":
        name += f"-{args.soft_distance}"
    return obs_root(args, task, obs_set) / name


def base_cell(args: TableConfig, task: str):
    return CellConfig(task=task, reward="sparse", algo=args.algo, episodes=args.episodes, out=str(task_root(args, task)),
                      bc_dir=str(bc_dir(args, task)), max_steps=args.max_steps,
                      eval_episodes=args.eval_episodes, sigma=args.sigma, eval_layouts=args.eval_layouts,
                      num_demos=num_demos(args, task))


def num_demos(args: TableConfig, task: str) -> int | None:
    """The demos the task's BC start is cloned from: ``--num-demos TASK=N`` (None: the task preset's)."""
    given = dict(getattr(args, "num_demos", None) or [])
    return given.get(task)


def start_tag(args: TableConfig, task: str) -> str:
    """What names a start other than the default one: its demo count and its evaluation layouts."""
    demos = num_demos(args, task)
    return (f"-d{demos}" if demos else "") + ("" if args.eval_layouts == "mt1" else f"-{args.eval_layouts}")


def bc_dir(args: TableConfig, task: str) -> Path:
    """The shared start policy's cache; it depends on the demo count and the evaluation layouts."""
    return task_root(args, task) / f"bc{start_tag(args, task)}"


# ----------------------------------------------------------------------------------- rollout sets
def grouped_rollouts(store_path: Path, task: str, policy, cameras: tuple[str, ...], first_seed: int, groups: int,
                     group_size: int, max_steps: int, layouts: str = "mt1") -> list:
    """``groups`` layouts × ``group_size`` stochastic rollouts, kept in a store (resumed by count).

    Rollout ``k`` of layout seed ``s`` draws its noise from a generator seeded ``s·1000 + k`` (as GRPO),
    so the same set can be re-collected with other cameras and gives the same trajectories."""
    import torch

    from evta.data.store import EpisodeStore
    from evta.rl.grpo import group_rollout
    from evta.rl.run import make_task_env

    store = EpisodeStore(store_path)
    total = groups * group_size
    if len(store) < total:
        env = make_task_env(task, cameras=cameras, max_steps=max_steps, layouts=layouts)
        gen = torch.Generator()
        for n in range(len(store), total):
            seed, k = first_seed + n // group_size, n % group_size
            episode, _ = group_rollout(env, policy, seed, k, gen)
            store.append(episode, source="rollout", policy="bc-sigma", seed=seed, rollout=k)
        env.close()
    return [store[i] for i in range(total)]


def bc_policy_rollouts(store_path: Path, task: str, args: TableConfig, cameras: tuple[str, ...]) -> list:
    """``--rm-bc-rollouts`` rollouts of the task's calibrated BC policy (``--rm-bc-schedule``; 35–65 % success,
    cloned from other demos than the start), on MT1's layouts of construction seed ``BC_LAYOUT_SEED`` (or, with
    ``--rm-data-layouts fresh``, each on its own layout), episode seeds from ``RM_BC_SEED`` (resumed by count)."""
    from evta.data.store import EpisodeStore
    from evta.envs.bc import bc_entry, make_bc_policy
    from evta.envs.policies import rollout
    from evta.rl.run import make_task_env

    store = EpisodeStore(store_path)
    if len(store) < args.rm_bc_rollouts:
        entry = bc_entry(task, args.rm_bc_schedule)
        policy = make_bc_policy(task, args.rm_bc_schedule)
        env = make_task_env(task, cameras=cameras, max_steps=entry.max_steps, layout_seed=BC_LAYOUT_SEED,
                            layouts=args.rm_data_layouts)
        for n in range(len(store), args.rm_bc_rollouts):
            episode = rollout(env, policy, seed=RM_BC_SEED + n)
            store.append(episode, source="rollout", policy=policy.name, seed=RM_BC_SEED + n, **policy.params())
        env.close()
    return [store[i] for i in range(args.rm_bc_rollouts)]


# ----------------------------------------------------------------------------------- reward quality
def reward_quality(spec, episodes: list, max_steps: int) -> dict[str, Any]:
    """How a reward reads the gate set (:func:`evta.eval.quality.reward_quality`, groups by layout seed): the
    within-group ranking of its episode returns and, for model rewards, the terminal quality. The failure
    ordering is measured under every closeness measure (``failure_ordering_by``: ``closest``, the documented
    one that ``failure_ordering`` repeats, ``end`` and ``lift``), failures within the closeness resolution
    tied, and untied (``closest_untied``, …: every failure ranked by its exact closeness)."""
    from evta.eval.quality import reward_quality as quality
    from evta.rl.grpo import CLOSENESS, CLOSENESS_MEASURES
    from evta.rl.starts import failure_ordering

    returns = [float(np.sum(spec.episode(ep))) for ep in episodes]
    by_episode = dict(zip(map(id, episodes), returns))
    q = quality(episodes, spec.model, episode_return=lambda ep: by_episode[id(ep)], group_of=lambda ep: ep.meta["seed"])
    by = {m: failure_ordering(episodes, returns, closeness=m) for m in CLOSENESS_MEASURES}
    by.update({f"{m}_untied": failure_ordering(episodes, returns, closeness=m, ties=False) for m in CLOSENESS_MEASURES})
    out: dict[str, Any] = {"group_tau_a": q.get("group_tau_a_return"), "group_tau_a_groups": q["group_tau_a_groups"],
                           "closeness": CLOSENESS, "failure_ordering": by[CLOSENESS]["value"],
                           "failure_ordering_groups": by[CLOSENESS]["groups"], "failure_ordering_by": by}
    if "group_closeness_groups" in q:
        out.update(group_closeness_spearman=q["group_closeness_spearman_return"],
                   group_closeness_groups=q["group_closeness_groups"])
    if spec.model is not None:
        out.update(heldout_tau_a=q["tau_a"], heldout_mse=q["mse"])
    return out


GATE_SUMMARY = ("groups", "mixed_fraction", "stochastic_success")  # what a prepared set records at its top level


def mixed_fraction(episodes: list) -> dict[str, Any]:
    """The groups (by layout seed), the fraction of them with both outcomes, and the stochastic success: the
    prepared set's summary of :func:`evta.rl.starts.group_statistics`."""
    from evta.rl.starts import group_statistics

    stats = group_statistics(episodes)
    return {k: stats[k] for k in GATE_SUMMARY}


def train_reward(reward: str, data: list, obs_set: str, out: Path, args: TableConfig) -> dict[str, Any]:
    from evta.models.factory import load_model
    from evta.training import train

    log_path = out.parent / f"{out.name}.train.json"  # written after the model: its presence means done
    method = MODEL_METHOD[reward]
    ema_every = args.rm_ema_every if method == "td" else TrainConfig().ema_every
    if log_path.exists():
        done = json.loads(log_path.read_text())
        trained = done.get("ema_every", 16)  # 16: models trained before the option existed
        if method == "td" and trained != ema_every:
            raise SystemExit(f"{log_path}: this reward model was trained with --rm-ema-every {trained}, not "
                             f"{ema_every}; use another --out-dir (or that value)")
        return done
    cfg = TrainConfig(method=method, epochs=args.rm_epochs, patience=args.rm_patience,
                      val_fraction=args.rm_val_fraction, text_encoder="hash", obs_set=obs_set, seed=0,
                      ema_every=ema_every, progress_bar=False, threads=1,
                      out_dir=str(out.parent / f"{out.name}.run"))  # checkpointed: a stopped table resumes it
    resumed = (Path(cfg.out_dir) / "checkpoint.safetensors").exists()  # then "seconds" is this sitting's only
    t0 = time.time()
    model = train(data, cfg)
    model.save_pretrained(out)
    load_model(out)  # fails here, not in a cell, if the checkpoint does not load
    log_ = model.training_log
    info = {"method": cfg.method, "seconds": time.time() - t0, "epochs_run": log_["epoch"],
            "best_epoch": None if log_["best_epoch"] is None else log_["best_epoch"] + 1,
            "stopped_early": bool(log_.get("stopped_early", False)), "epoch_cap": args.rm_epochs,
            "ema_every": cfg.ema_every, "resumed": resumed,
            "train_episodes": log_["train_episodes"], "val_episodes": log_["val_episodes"]}
    write_json(log_path, info)
    return info


def prepare(task: str, obs_set: str, rewards: list[str], args: TableConfig) -> dict[str, Any]:
    """BC start, gate set, reward models and their gate results for one task and observation set."""
    import torch

    from evta.rl.bc import collect_demos
    from evta.rl.reward import RewardSpec
    from evta.rl.run import load_or_train_bc
    from evta.rl.starts import group_statistics
    from evta.training.augment import soft_target_episodes

    torch.set_num_threads(1)
    root = obs_root(args, task, obs_set)
    info_path = root / "prepared.json"
    done = json.loads(info_path.read_text()) if info_path.exists() else None
    wanted = {r: model_dir(args, task, obs_set, r) if r in MODEL_METHOD else None for r in rewards}
    def kept(reward: str, entry: dict[str, Any]) -> bool:  # a prepared entry of the model asked for
        if getattr(args, "remeasure", False) and reward in wanted:
            return False
        return wanted.get(reward) is None or Path(entry.get("dir", "")).resolve() == wanted[reward].resolve()

    if done is not None and all(r in done["rewards"] and kept(r, done["rewards"][r]) for r in rewards):
        return done
    root.mkdir(parents=True, exist_ok=True)
    bc, bc_meta = load_or_train_bc(base_cell(args, task))
    explore = bc.with_std(args.sigma)
    cameras = () if obs_set == "privileged" else CAMERAS
    t0 = time.time()
    gate = grouped_rollouts(root / "gate", task, explore, cameras, GATE_SEED, args.gate_groups, args.group_size,
                            args.max_steps, layouts=args.eval_layouts)  # held out with the evaluation
    stats = group_statistics(gate)
    info: dict[str, Any] = {"task": task, "obs_set": obs_set, "sigma": args.sigma,
                            "bc_success": bc_meta["eval"]["success_rate"], "bc_num_demos": bc_meta["key"]["num_demos"],
                            **{k: stats[k] for k in GATE_SUMMARY},
                            "gate_layouts": args.eval_layouts, "gate_threshold": args.gate, "gate_statistics": stats,
                            "gate_statistics_end": group_statistics(gate, closeness="end"), "rewards": {}}
    if done is not None:  # a prepared set asked for more rewards (or another evta_soft model): keep what it has
        info["rewards"] = {r: e for r, e in done["rewards"].items() if kept(r, e)}
    log(f"{task} [{obs_set}]: BC {info['bc_success']:.2f}, at sigma {args.sigma} stochastic success "
        f"{info['stochastic_success']:.2f}, mixed groups {info['mixed_fraction']:.2f} ({time.time() - t0:.0f} s)")
    model_rewards = [r for r in rewards if r in MODEL_METHOD and r != "progress" and r not in info["rewards"]]
    if model_rewards:
        rollouts = grouped_rollouts(root / "rm_rollouts", task, explore, cameras, RM_SEED, args.rm_layouts,
                                    args.group_size, args.max_steps, layouts=args.rm_data_layouts)
        info["rm_rollouts"] = len(rollouts)
        info["rm_rollout_success"] = float(np.mean([ep.success for ep in rollouts]))
        if args.rm_data == "bc+start":  # the calibrated BC policy's rollouts beside the start's own
            bc_rollouts = bc_policy_rollouts(root / "rm_bc_rollouts", task, args, cameras)
            info.update(rm_bc_rollouts=len(bc_rollouts),
                        rm_bc_rollout_success=float(np.mean([ep.success for ep in bc_rollouts])))
            rollouts = bc_rollouts + rollouts
        info["rm_data"] = args.rm_data
        info["rm_data_layouts"] = args.rm_data_layouts
    elif done is not None:
        info.update({k: done[k] for k in ("rm_rollouts", "rm_rollout_success", "rm_bc_rollouts",
                                          "rm_bc_rollout_success", "rm_data", "rm_data_layouts") if k in done})
    for reward in rewards:
        if reward in info["rewards"]:
            continue
        model = wanted[reward]
        entry: dict[str, Any] = {}
        if model is not None:
            if reward == "progress":
                from evta.envs.metaworld import make_env

                env = make_env(task, cameras=cameras, max_steps=args.max_steps)
                data = collect_demos(task, args.rm_demos, seed=DEMO_SEED, max_steps=args.max_steps, env=env)
                env.close()
            elif reward == "evta_soft":
                data, summary = soft_target_episodes(rollouts, "pixels", obs_set, distance=args.soft_distance)
                entry.update(soft_targets=summary, soft_distance=args.soft_distance)
            else:
                data = rollouts
            entry.update(train_reward(reward, data, obs_set, model, args))
            entry["dir"] = str(model)
        spec = RewardSpec(reward, args.max_steps, str(model) if model else None, obs_set if model else None)
        entry.update(reward_quality(spec, gate, args.max_steps))
        if "heldout_tau_a" in entry:
            order = entry.get("failure_ordering")
            entry["gate_pass"] = bool(entry["heldout_tau_a"] >= args.gate and (
                args.gate_ordering is None or (order is not None and order >= args.gate_ordering)))
        info["rewards"][reward] = entry
        log(f"{task} [{obs_set}] {reward}: " + ", ".join(
            f"{k} {v:.2f}" for k, v in entry.items() if isinstance(v, float) and k != "seconds"))
    info["rewards"] = {r: info["rewards"][r] for r in [*rewards, *[r for r in info["rewards"] if r not in rewards]]}
    info["seconds"] = time.time() - t0 + (done or {}).get("seconds", 0.0)
    if rewards:  # a pilot (no rewards) leaves the task to be prepared in full later
        write_json(info_path, info)
    return info


# ----------------------------------------------------------------------------------- cells
def algorithm(args: TableConfig):
    """The cells' algorithm, with its ``--<algo>-<field>`` options."""
    from evta.rl.algorithms import algorithm_from_args

    return algorithm_from_args(args.algo, argparse.Namespace(**args.algorithm_options))


def cell_dir(args: TableConfig, task: str, obs_set: str, reward: str, seed: int) -> Path:
    """``<reward>_<algo>[_<option><value>…]_e<episodes>_seed<seed>``: options away from their defaults name the cell."""
    from evta.rl.algorithms import changed_options

    options = "".join(f"_{k}{v}" for k, v in sorted(changed_options(algorithm(args)).items()))
    start = start_tag(args, task).replace("-", "_").replace("_fresh", "_evalfresh")
    return obs_root(args, task, obs_set) / f"{reward}_{args.algo}{options}{start}_e{args.episodes}_seed{seed}"


def run_one_cell(task: str, obs_set: str, reward: str, seed: int, args: TableConfig) -> dict[str, Any]:
    import torch

    from evta.rl.run import run_cell

    torch.set_num_threads(1)
    out = cell_dir(args, task, obs_set, reward, seed)
    if (out / "metrics.json").exists():
        return json.loads((out / "metrics.json").read_text())
    model = model_dir(args, task, obs_set, reward) if reward in MODEL_METHOD else None
    cfg = CellConfig(task=task, reward=reward, algo=args.algo, episodes=args.episodes, seed=seed, out=str(out),
                     reward_model=str(model) if model else None, obs_set=obs_set if model else None,
                     bc_dir=str(bc_dir(args, task)), max_steps=args.max_steps,
                     eval_episodes=args.eval_episodes, curve_points=args.curve_points,
                     curve_eval_episodes=args.curve_eval_episodes, sigma=args.sigma, eval_layouts=args.eval_layouts,
                     num_demos=num_demos(args, task))
    return run_cell(cfg, algorithm(args))


def _pool(workers: int) -> cf.Executor:
    return cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                  initializer=exit_with_parent, initargs=(os.getpid(),))


def run_jobs(jobs: list[tuple[str, tuple]], workers: int,
             on_done: Callable[[], None] = lambda: None) -> dict[tuple, Any]:
    """Run ``(kind, args)`` jobs on ``workers`` processes; a failed job is logged, the others go on;
    ``on_done`` is called after each job."""
    funcs = {"prepare": prepare, "cell": run_one_cell, "scan": scan_task}
    results: dict[tuple, Any] = {}
    if not jobs:
        return results
    with _pool(workers) as pool:
        futures = {pool.submit(funcs[kind], *a): (kind, *[x for x in a[:-1] if not isinstance(x, list)])
                   for kind, a in jobs}
        for fut in cf.as_completed(futures):
            key = futures[fut]
            on_done()
            try:
                results[key] = fut.result()
            except Exception:  # noqa: BLE001 - one broken cell must not stop the table
                log(f"FAILED {key}:\n{traceback.format_exc()}")
                continue
            if key[0] == "cell":
                m = results[key]
                log(f"{key[1]} [{key[2]}] {key[3]} seed {key[4]}: {m['bc_success']:.2f} -> {m['final_success']:.2f} "
                    f"({m['seconds']:.0f} s)")
    return results


# ----------------------------------------------------------------------------------- summary
def load_cells(args: TableConfig, sets: list[tuple[str, str, list[str]]]) -> list[dict[str, Any]]:
    cells = []
    for task, obs_set, rewards in sets:
        for reward in rewards:
            for seed in args.seeds:
                path = cell_dir(args, task, obs_set, reward, seed) / "metrics.json"
                if path.exists():
                    m = json.loads(path.read_text())
                    cells.append({"task": task, "obs_set": obs_set, "reward": reward, "seed": seed,
                                  "bc_success": m["bc_success"], "final_success": m["final_success"],
                                  "curve": m["curve"], "seconds": m["seconds"],
                                  "eval_distinct_layouts": m.get("eval_distinct_layouts"),
                                  "dynamics": [{k: row.get(k) for k in DYNAMICS} for row in m.get("history", [])]})
    return cells


def comparisons(cells: list[dict[str, Any]], rewards: list[str]) -> dict[str, Any]:
    from evta.eval.stats import compare_arms

    arms: dict[str, dict[tuple, float]] = {r: {} for r in rewards}
    arms["bc"] = {}
    for c in cells:
        arms[c["reward"]][(c["task"], c["seed"])] = c["final_success"]
        arms["bc"][(c["task"], c["seed"])] = c["bc_success"]
    if REFERENCE not in rewards or not arms[REFERENCE]:
        return {}
    return compare_arms(arms, REFERENCE, [r for r in [*rewards, "bc"] if r != REFERENCE])


def summarise(args: TableConfig, prepared: dict[tuple, Any], cells: list[dict[str, Any]],
              tasks: list[str], rewards: list[str]) -> dict[str, Any]:
    from evta.eval.stats import binomial_se

    per_task: dict[str, Any] = {}
    for task in tasks:
        row: dict[str, Any] = {}
        for reward in rewards:
            finals = [c["final_success"] for c in cells if c["task"] == task and c["reward"] == reward]
            if finals:
                row[reward] = {"mean": float(np.mean(finals)), "std": float(np.std(finals, ddof=1)) if len(finals) > 1
                               else 0.0, "n": len(finals)}
        prep = prepared.get((task, args.obs_set))
        if prep:
            row["bc"] = {"mean": prep["bc_success"], "std": 0.0, "n": 1}
        per_task[task] = row
    average = {}
    for reward in [*rewards, "bc"]:
        vals = [per_task[t][reward]["mean"] for t in tasks if reward in per_task[t]]
        if len(vals) == len(tasks) and vals:
            average[reward] = float(np.mean(vals))
    finals = [c["final_success"] for c in cells]
    noise = {"eval_episodes": args.eval_episodes,
             "cell_binomial_se_max": binomial_se(0.5, args.eval_episodes),
             "cell_binomial_se_mean": float(np.mean([binomial_se(f, args.eval_episodes) for f in finals]))
             if finals else None}
    layouts = [c["eval_distinct_layouts"] for c in cells if c.get("eval_distinct_layouts") is not None]
    if layouts:
        noise["distinct_layouts"] = [int(min(layouts)), int(max(layouts))]
    return {"per_task": per_task, "average": average, "paired": comparisons(cells, rewards), "noise": noise}


def run_options(argv: list[str]) -> list[str]:
    """The command-line options that shape the table, without those that only say what to write or how to
    launch (``--summary-only``, ``--background``, ``--doc FILE``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--doc":
            skip = True
        elif a not in ("--summary-only", "--background") and not a.startswith("--doc="):
            out.append(a)
    return out


def fmt_p(p: float) -> str:
    """A p-value to 4 decimals, or in scientific notation below 0.001 (an exact test's p is never 0)."""
    return f"{p:.4f}" if p >= 1e-3 else f"{p:.1e}"


def fmt(v: float | None, digits: int = 2) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def ordering_by(entry: dict[str, Any]) -> dict[str, tuple[float | None, int, float | None] | None]:
    """A gate entry's failure ordering ``(value, groups, standard error over groups)`` per closeness measure
    (None: not measured; an entry prepared before the closest approach was recorded has only the end value)."""
    if "failure_ordering_by" in entry:
        return {m: (v["value"], v["groups"], v.get("se")) for m, v in entry["failure_ordering_by"].items()}
    end = (entry.get("failure_ordering", entry.get("group_closeness_spearman")),
           entry.get("failure_ordering_groups", entry.get("group_closeness_groups", 0)), None)
    return {"closest": None, "end": end}


def fmt_ordering(v: tuple[float | None, int, float | None] | None) -> str:
    if v is None:
        return "—"
    value, groups, se = v
    return f"{fmt(value)}" + ("" if se is None or value is None else f" ± {se:.2f}") + f" (n={groups})"


def gate_markdown(prepared: dict[tuple, Any]) -> str:
    """Each reward's quality on its task's gate set (held-out rollouts of the start at the RL σ, grouped by
    layout): terminal τ_a and MSE, the within-group ranking by outcome and the ordering of failures by
    closeness, under the closest approach (the documented measure), the end value and the lift."""
    lines = ["Reward quality on the gate set (the start's rollouts at the RL σ, grouped by layout; failure ordering: "
             "Spearman of the return with the closeness among a group's failures, over the groups whose failures "
             "differ by ≥ 1 cm, failures less than 1 cm apart tied, ± its standard error over those groups; "
             "closeness = the object's closest approach to its goal over the episode, its distance at the end, or how "
             "high it was lifted):",
             "",
             "| task | obs set | reward | held-out τ_a | held-out MSE | within-group τ_a | failure ordering (closest) | "
             "failure ordering (end) | failure ordering (lift) | epochs (best / run / cap) | gate |", "|---" * 11 + "|"]
    for (task, obs_set), prep in sorted(prepared.items()):
        for reward, e in prep.get("rewards", {}).items():
            epochs = (f"{e['best_epoch']} / {e['epochs_run']} / {e['epoch_cap']}" if e.get("epochs_run") is not None
                      else "—")
            gate = {True: "pass", False: "**missed**", None: "—"}[e.get("gate_pass")]
            by = ordering_by(e)
            order = " | ".join(fmt_ordering(by.get(m)) for m in ("closest", "end", "lift"))
            name = reward + (f" ({e['soft_distance']})" if e.get("soft_distance", "mean") != "mean" else "")
            lines.append(f"| {task} | {obs_set} | {name} | {fmt(e.get('heldout_tau_a'))} | {fmt(e.get('heldout_mse'), 3)} | "
                         f"{fmt(e.get('group_tau_a'))} (n={e.get('group_tau_a_groups', 0)}) | {order} | {epochs} | "
                         f"{gate} |")
    return "\n".join(lines)


def markdown(args: TableConfig, summary: dict[str, Any], prepared: dict[tuple, Any], extra: dict[str, Any],
             tasks: list[str], rewards: list[str], meta: dict[str, Any]) -> str:
    cols = ["bc", *rewards]
    lines = [f"Success after {args.episodes} interaction episodes of {algorithm(args).describe()} "
             f"from the few-shot BC start explored at σ {args.sigma}; {args.eval_episodes} fixed evaluation episodes "
             f"per policy (deterministic actions, {args.eval_layouts} layouts); mean ± std over seeds {args.seeds}. "
             f"Reward models read `{args.obs_set}`, trained on {args.rm_data} rollouts. † = reward model missed the "
             f"gate (held-out τ_a < {args.gate}"
             + ("" if args.gate_ordering is None else f" or failure ordering < {args.gate_ordering}") + ").", "",
             "| task | mixed groups | " + " | ".join(cols) + " |", "|---" * (len(cols) + 2) + "|"]
    for task in tasks:
        prep = prepared.get((task, args.obs_set), {})
        row = summary["per_task"].get(task, {})
        cells = []
        for c in cols:
            v = row.get(c)
            mark = "†" if prep.get("rewards", {}).get(c, {}).get("gate_pass") is False else ""
            cells.append("—" if v is None else (f"{v['mean']:.2f}" if c == "bc" else
                                                 f"{v['mean']:.2f} ± {v['std']:.2f} (n={v['n']}){mark}"))
        lines.append(f"| {task} | {fmt(prep.get('mixed_fraction'))} | " + " | ".join(cells) + " |")
    avg = summary["average"]
    lines.append("| **average** | | " + " | ".join(f"**{avg[c]:.2f}**" if c in avg else "—" for c in cols) + " |")
    noise = summary["noise"]
    lines += ["", f"Evaluation noise of one cell: binomial standard error ≤ {noise['cell_binomial_se_max']:.3f} "
              f"({args.eval_episodes} episodes; mean over cells {fmt(noise['cell_binomial_se_mean'], 3)})."]
    if noise.get("distinct_layouts"):
        lo, hi = noise["distinct_layouts"]
        lines[-1] += f" Distinct evaluation layouts per cell: {lo}–{hi}."
    paired = summary["paired"]
    if paired:
        lines += ["", f"Paired differences `{REFERENCE} − X` over (task, seed), sign-flip test, Holm-corrected "
                  "over the family, 95 % t interval:", "",
                  "| X | pairs | mean diff | 95 % CI | wins / ties / losses | p | p (Holm) | significant |",
                  "|---|---|---|---|---|---|---|---|"]
        for other, v in paired.items():
            lines.append(f"| {other} | {v['n']} | {v['mean']:+.3f} | [{v['ci_low']:+.3f}, {v['ci_high']:+.3f}] | "
                         f"{v['wins']} / {v['ties']} / {v['losses']} | {fmt_p(v['p'])} | {fmt_p(v['p_holm'])} | "
                         f"{'yes' if v['significant'] else 'no'} |")
    lines += dynamics_markdown(summary.get("dynamics", {}))
    lines += ["", gate_markdown(prepared)]
    if extra:
        lines += ["", f"Reward models reading `{extra['obs_set']}` on {extra['task']} (same seeds, same rollouts):", "",
                  "| reward | obs set | final success | pairs |", "|---|---|---|---|"]
        for row in extra["rows"]:
            lines.append(f"| {row['reward']} | {row['obs_set']} | {row['mean']:.2f} ± {row['std']:.2f} | {row['n']} |")
        for name, v in extra.get("paired", {}).items():
            lines.append(f"\n`{name}`: {v['mean']:+.3f} [{v['ci_low']:+.3f}, {v['ci_high']:+.3f}], p {fmt_p(v['p'])} "
                         f"({v['n']} pairs)")
    stopped = (f", {meta['sittings_stopped']} of them stopped before the end (counted to their last finished job)"
               if meta["sittings_stopped"] else "")
    wall = (f"{meta['wall_seconds'] / 3600:.2f} h over {meta['sittings']} sitting(s){stopped}" if meta["sittings"]
            else "not recorded (the table has not been run here)")
    lines += ["", f"Wall time: {wall}; the cells' own time: {meta['cell_seconds'] / 3600:.2f} h, {args.workers} "
              f"at a time. Command: `{meta['command']}`."]
    return "\n".join(lines) + "\n"


def extra_summary(args: TableConfig, cells: list[dict[str, Any]]) -> dict[str, Any]:
    from evta.eval.stats import paired_comparison

    if not args.extra_task:
        return {}
    rows, by = [], {}
    for obs_set in (args.obs_set, args.extra_obs_set):
        for reward in args.extra_rewards:
            vals = {c["seed"]: c["final_success"] for c in cells if c["task"] == args.extra_task
                    and c["reward"] == reward and c["obs_set"] == obs_set}
            by[(reward, obs_set)] = vals
            if vals:
                v = list(vals.values())
                rows.append({"reward": reward, "obs_set": obs_set, "mean": float(np.mean(v)),
                             "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0, "n": len(v)})
    paired = {}
    pairs = [((args.extra_rewards[0], args.extra_obs_set), (args.extra_rewards[-1], args.extra_obs_set))]
    pairs += [((r, args.extra_obs_set), (r, args.obs_set)) for r in args.extra_rewards]
    for a, b in pairs:
        shared = sorted(set(by.get(a, {})) & set(by.get(b, {})))
        if a != b and len(shared) >= 2:
            paired[f"{a[0]}[{a[1]}] − {b[0]}[{b[1]}]"] = paired_comparison([by[a][s] for s in shared],
                                                                             [by[b][s] for s in shared])
    return {"task": args.extra_task, "obs_set": args.extra_obs_set, "rows": rows, "paired": paired}


def plot_task(cells: list[dict[str, Any]], task: str, obs_set: str, rewards: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for reward in rewards:
        curves = [c["curve"] for c in cells if c["task"] == task and c["reward"] == reward and c["obs_set"] == obs_set]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        x = [curves[0][i]["episodes"] for i in range(n)]
        y = np.array([[c[i]["eval_success"] for i in range(n)] for c in curves])
        ax.plot(x, y.mean(0), marker="o", label=f"{reward} (n={len(curves)})")
        if len(curves) > 1:
            ax.fill_between(x, y.min(0), y.max(0), alpha=0.12)
    ax.set_xlabel("interaction episodes")
    ax.set_ylabel("eval success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{task} (reward models: {obs_set})")
    if ax.get_legend_handles_labels()[0]:  # no finished cell of this task yet: an empty plot, no legend
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def dynamics(cells: list[dict[str, Any]], task: str, obs_set: str, reward: str) -> dict[str, list]:
    """Per iteration, the mean over seeds of the all-failure fraction and of the reward's failure ordering (the
    iterations every seed's cell has; an iteration without a measurable ordering is left out of its mean)."""
    rows = [c["dynamics"] for c in cells if c["task"] == task and c["obs_set"] == obs_set and c["reward"] == reward
            and c.get("dynamics")]
    if not rows:
        return {}
    n = min(len(r) for r in rows)

    def mean(key: str, i: int) -> float | None:
        vals = [r[i][key] for r in rows if r[i].get(key) is not None]
        return float(np.mean(vals)) if vals else None

    return {"episodes": [rows[0][i]["episodes"] for i in range(n)], "seeds": len(rows),
            **{key: [mean(key, i) for i in range(n)] for key in ("train_success", "all_failure_fraction",
                                                                   "failure_ordering")}}


def dynamics_markdown(dyn: dict[str, dict[str, list]]) -> list[str]:
    """What reached the optimiser along training, per ``task/obs set/reward`` of :func:`dynamics`: the share of
    all-failure groups and the reward's failure ordering inside the groups (means over iterations, an
    iteration without a measurable ordering left out), and the training success of the first and last
    quarter of the iterations."""
    def mean(values: list) -> float | None:
        vals = [v for v in values if v is not None]
        return float(np.mean(vals)) if vals else None

    rows = []
    for name, d in dyn.items():
        if not d:
            continue
        task, obs_set, reward = name.split("/")
        q = max(1, len(d["train_success"]) // 4)
        rows.append(f"| {task} | {obs_set} | {reward} | {d['seeds']} | {fmt(mean(d['all_failure_fraction']))} | "
                    f"{fmt(mean(d['failure_ordering']))} | {fmt(mean(d['train_success'][:q]), 3)} → "
                    f"{fmt(mean(d['train_success'][-q:]), 3)} |")
    if not rows:
        return []
    return ["", "Along training (means over seeds and iterations): the share of GRPO groups whose rollouts all "
            "failed, the reward's failure ordering inside the groups (where measurable), and the training success "
            "of the first and the last quarter of the iterations:", "",
            "| task | obs set | reward | seeds | all-failure groups | failure ordering in the groups | "
            "training success, first → last quarter |", "|---" * 7 + "|", *rows]


def plot_dynamics(cells: list[dict[str, Any]], task: str, obs_set: str, rewards: list[str], path: Path) -> None:
    """All-failure fraction and failure ordering along training, one line per reward (means over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for reward in rewards:
        d = dynamics(cells, task, obs_set, reward)
        for ax, key in zip(axes, ("all_failure_fraction", "failure_ordering")):
            if d and any(v is not None for v in d[key]):
                xy = [(x, v) for x, v in zip(d["episodes"], d[key]) if v is not None]
                ax.plot(*zip(*xy), label=f"{reward} (n={d['seeds']})")
    for ax, label in zip(axes, ("groups whose rollouts all fail", "failure ordering (Spearman)")):
        ax.set_xlabel("interaction episodes")
        ax.set_ylabel(label)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(f"{task} (reward models: {obs_set})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------------- pilot
def scan_task(task: str, args: TableConfig) -> dict[str, Any]:
    """The start rule over ``--pilot-demos`` for one task (:func:`evta.rl.starts.scan_starts`), cached."""
    import torch

    from evta.rl.starts import StartRule, StartScan, scan_starts

    torch.set_num_threads(1)
    by = "" if args.pilot_closeness == "closest" else f"_{args.pilot_closeness}"
    path = task_root(args, task) / f"start_scan_s{args.sigma}{by}.json"
    if path.exists():
        return json.loads(path.read_text())
    path.parent.mkdir(parents=True, exist_ok=True)
    scan = StartScan(task=task, sigma=args.sigma, gate_groups=args.gate_groups, group_size=args.group_size,
                     max_steps=args.max_steps, gate_seed=GATE_SEED, eval_episodes=args.eval_episodes,
                     layouts=args.eval_layouts)
    result = scan_starts(scan, args.pilot_demos, StartRule(closeness=args.pilot_closeness), log=log)
    write_json(path, result)
    return result


def pilot(args: TableConfig) -> None:
    """The start rule on candidate tasks: per demo count, the BC start's deterministic success on the
    evaluation layouts and its gate set's outcome structure at σ (nothing else is trained)."""
    from evta.rl.starts import StartRule

    results = run_jobs([("scan", (task, args)) for task in args.tasks], args.workers)
    lines = [f"Start rule: {StartRule(closeness=args.pilot_closeness).describe()}; gate set {args.gate_groups} layouts × {args.group_size} rollouts "
             f"at σ {args.sigma} ({args.eval_layouts} layouts), deterministic success on {args.eval_episodes} "
             "evaluation episodes.", "",
             "| task | demos | deterministic success | stochastic success | all-failure groups | mixed groups | "
             "groups with differing failures | rule |", "|---" * 8 + "|"]
    for task in args.tasks:
        r = results.get(("scan", task))
        for row in (r or {}).get("rows", []):
            verdict = "**passes**" if row["passes"] else "; ".join(row["fails"])
            lines.append(f"| {task} | {row['num_demos']} | {row['deterministic_success']:.2f} | "
                         f"{row['stochastic_success']:.3f} | {row['all_failure_fraction']:.2f} | "
                         f"{row['mixed_fraction']:.2f} | {row['closeness_groups']} / {row['groups']} | {verdict} |")
    md = "\n".join(lines) + "\n"
    (Path(args.out_dir) / "pilot.md").write_text(md)
    write_json(Path(args.out_dir) / "pilot.json", {"command": " ".join(["experiments/paper/rl_table.py",
                                                                         *run_options(sys.argv[1:])]),
                                                   "tasks": {t: results.get(("scan", t)) for t in args.tasks}})
    print(md)


def build_parser() -> ConfigParser:
    """The command line: :class:`TableConfig`'s options, then every algorithm's ``--<algo>-<field>``;
    ``parse_args`` gives a :class:`TableConfig`."""
    return ConfigParser(TableConfig, __doc__, algorithms=True)


def main() -> None:
    args = build_parser().parse_args()
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    if args.background:
        argv = [a for a in sys.argv[1:] if a != "--background"]
        logf = open(out_dir / "table.log", "a")  # noqa: SIM115 (handed to the child)
        proc = subprocess.Popen([sys.executable, "-W", "ignore", __file__, *argv], stdout=logf,
                                stderr=subprocess.STDOUT, start_new_session=True,
                                env={**os.environ, "OMP_NUM_THREADS": "1"})
        print(f"started pid {proc.pid}; log {out_dir / 'table.log'}")
        return
    if args.pilot:
        pilot(args)
        return

    if args.prepare_only:
        sets = [(task, args.obs_set, list(args.rewards)) for task in args.tasks]
        results = run_jobs([("prepare", (t, o, r, args)) for t, o, r in sets], args.workers)
        prepared = {(t, o): results[("prepare", t, o)] for t, o, _ in sets if ("prepare", t, o) in results}
        md = gate_markdown(prepared)
        (out_dir / "gate.md").write_text(md)
        print(md)
        return

    sittings = Sittings(out_dir / "runs.json")
    sets = [(task, args.obs_set, list(args.rewards)) for task in args.tasks]
    if args.extra_task:
        sets.append((args.extra_task, args.extra_obs_set, list(args.extra_rewards)))
    if not args.summary_only:
        main_sets, extra_sets = sets[:len(args.tasks)], sets[len(args.tasks):]

        def cells_of(some: list) -> list:  # seeds outermost: a table stopped early has every reward on the same seeds
            return [("cell", (t, o, r, s, args)) for s in args.seeds for t, o, rewards in some for r in rewards]

        sittings.start()
        run_jobs([("prepare", (t, o, r, args)) for t, o, r in main_sets], args.workers, sittings.tick)
        # the extra set's (slower, rendered) preparation runs beside the main cells; its cells come last
        run_jobs([("prepare", (t, o, r, args)) for t, o, r in extra_sets] + cells_of(main_sets), args.workers,
                 sittings.tick)
        run_jobs(cells_of(extra_sets), args.workers, sittings.tick)
        sittings.tick(finished=True)
    prepared = {(t, o): json.loads((obs_root(args, t, o) / "prepared.json").read_text())
                for t, o, _ in sets if (obs_root(args, t, o) / "prepared.json").exists()}
    cells = load_cells(args, sets)
    main_cells = [c for c in cells if c["obs_set"] == args.obs_set and c["task"] in args.tasks]
    summary = summarise(args, prepared, main_cells, args.tasks, list(args.rewards))
    extra = extra_summary(args, cells)
    meta = {"args": {k: v for k, v in option_values(args).items()
                     if k not in ("background", "summary_only", "pilot")},
            "command": " ".join(["experiments/paper/rl_table.py", *run_options(sys.argv[1:])]),
            **sittings.wall(),
            "cell_seconds": float(sum(c["seconds"] for c in cells))}
    summary["dynamics"] = {f"{t}/{o}/{r}": dynamics(cells, t, o, r) for t, o, rs in sets for r in rs}
    write_json(out_dir / "table.json", {"meta": meta, "summary": summary, "extra": extra,
                                        "prepared": {f"{t}/{o}": v for (t, o), v in prepared.items()}, "cells": cells})
    md = markdown(args, summary, prepared, extra, args.tasks, list(args.rewards), meta)
    (out_dir / "table.md").write_text(md)
    if args.doc:
        from evta.pipelines.benchmark import write_measured_block

        write_measured_block(args.doc, "rl_table", md)
    for task, obs_set, rewards in sets:
        plot_task(cells, task, obs_set, rewards, out_dir / f"curves_{task}_{obs_set}.png")
        plot_dynamics(cells, task, obs_set, rewards, out_dir / f"dynamics_{task}_{obs_set}.png")
    print(md)
    log(f"wrote {out_dir / 'table.json'}, {out_dir / 'table.md'} and the curves")


if __name__ == "__main__":
    main()
