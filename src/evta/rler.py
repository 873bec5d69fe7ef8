"""``evta rler``: RL with Evolving Rewards — the closed loop, and the fixed-reward baseline at matched budgets.

    evta rler --task push-v3 --rounds 2 --episodes-per-round 50 --algo iql --reward-data new --out runs/rler
    evta rler ... --baseline fixed        # then the matched fixed-reward baseline on the same rollouts

The loop (policy ``π_0`` = few-shot BC from expert demos; round ``k = 0 … R−1``):

1. ``collect``: ``N`` stochastic rollouts of ``π_k`` (the data ``D_k``), appended to the run's store
   with provenance ``source="rollout", round=k, policy=name(π_k)``;
2. ``reward``: the reward model ``M_k`` = ``M_{k−1}`` trained further (fresh for ``k = 0``) on ``D_k``
   (``--reward-data new``) or ``D_0 … D_k`` (``all``); before that, ``M_{k−1}`` is scored on ``D_k``
   (the *drift*: how the previous model reads the new policy's behaviour);
3. ``relabel``: step rewards ``p̂ − 1`` of ``M_k`` on the policy's training data (IQL only);
4. ``policy``: ``π_{k+1}`` = ``π_k`` improved with ``M_k``'s reward: IQL offline on ``D_0 … D_k``
   (``--policy-data all``, default) or ``D_k``; or PPO / GRPO online for ``--policy-episodes``;
5. ``eval``: ``π_{k+1}`` on fixed in-distribution and out-of-distribution episodes (deterministic
   actions), stored too (``source="eval-id"`` / ``"eval-ood"``); ``M_k`` is scored on ``π_k``'s
   evaluation rollouts (held out from its training data).

The fixed baseline (the paper's matched comparison, appendix "real-world evaluation"): one reward model
trained once, from scratch, on the same rollouts ``D_0 … D_{R−1}`` with the same number of optimizer
steps the loop's reward models took in total; then ``π_0`` optimised once with the same policy budget
(``R`` × the per-round IQL steps, or ``R`` × the per-round interaction episodes).

Resumable: ``DIR/state.json`` records every finished step (written atomically); a rerun of the same
command skips finished steps, the store is append-only and collection/evaluation skip the episodes whose
``(source, seed, policy)`` is already stored, reward training resumes from its own checkpoint, and the
policy and reward checkpoints are safetensors. A rerun with a different configuration is refused.
Out of distribution (``--ood``): ``shift-x:D`` moves every object and goal of each layout by ``D`` metres
along x (beyond the range the start policy saw), ``layouts:S`` uses the 50 layouts of construction seed
``S`` instead of seed 0's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .observations import DEFAULT_OBS_SET, OBS_SETS, RENAMED
from .rl.run import ALGOS, EVAL_SEED
from .store import EpisodeStore, write_atomic

STATE_FORMAT = "evta-rler-state"
STATE_VERSION = 1
ROLLOUT, EVAL_ID, EVAL_OOD = "rollout", "eval-id", "eval-ood"
STEPS = ("collect", "reward", "relabel", "policy", "eval")
FIXED_STEPS = ("reward", "relabel", "policy", "eval")


class StopRequested(RuntimeError):
    """Raised after the step named by ``stop_after`` finished (and was recorded)."""


@dataclasses.dataclass
class RLERConfig:
    task: str
    """MetaWorld task, e.g. push-v3."""
    out: str
    """Run directory (store, checkpoints, state.json, REPORT.md)."""
    rounds: int = 2
    """Reward/policy rounds R."""
    episodes_per_round: int = 50
    """Rollouts collected from the current policy each round (N)."""
    algo: str = "iql"
    """Policy optimiser: iql (offline, default), ppo or grpo (online)."""
    reward_data: str = "new"
    """Reward adaptation data: new (this round's rollouts) or all (every round so far)."""
    policy_data: str = "all"
    """IQL data: all (accumulated rollouts) or new (this round's)."""
    seed: int = 0
    obs: str = DEFAULT_OBS_SET
    """Reward-model observation set: cameras+proprio (the cameras + the hand/gripper ``proprio``), cameras, or
    privileged (no cameras are rendered; every stored vector, the 39-d simulator state included). The policy
    reads the state either way."""
    cameras: tuple[str, ...] = ("corner", "gripperPOV")
    size: int = 64
    max_steps: int | None = None
    """Episode cap (default: the task preset of ``evta rl``)."""
    num_demos: int | None = None
    """Expert demos for the BC start (default: the task preset)."""
    bc_epochs: int = 100
    eval_episodes: int = 20
    """Fixed evaluation episodes, per split (in and out of distribution)."""
    ood: str = "shift-x:0.1"
    """Out-of-distribution variant: shift-x:D or layouts:S."""
    reward_method: str = "td"
    reward_epochs: int = 5
    """Epochs of each round's reward adaptation."""
    reward_lr: float = 3e-4
    window: int = 5
    stride: int = 2
    text_encoder: str = "hash"
    d_model: int = 128
    n_layers: int = 2
    iql_steps: int = 2000
    """IQL gradient steps per round (the fixed baseline gets R times as many)."""
    iql_batch: int = 256
    policy_episodes: int = 64
    """Online (ppo/grpo) interaction episodes per round (the fixed baseline gets R times as many)."""
    policy_lr: float | None = None
    threads: int = 1
    baseline: str = "none"
    """none, or fixed: after the loop, run the matched fixed-reward baseline."""
    stop_after: str | None = None
    """Stop after this step, e.g. r0.reward or fixed.policy (for stepping through a run, and tests)."""

    def __post_init__(self) -> None:
        from .rl.run import DEFAULT_PRESET, TASK_PRESETS

        self.cameras = tuple(self.cameras)
        if self.obs in RENAMED:
            raise ValueError(f"--obs {self.obs!r} was renamed: use --obs {RENAMED[self.obs]} (observation sets are "
                             f"{', '.join(OBS_SETS)}; the default {DEFAULT_OBS_SET} reads the cameras and proprio)")
        choices = {"algo": ALGOS, "reward_data": ("new", "all"), "policy_data": ("new", "all"),
                   "obs": OBS_SETS, "baseline": ("none", "fixed"), "reward_method": ("td", "mc")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"--{name.replace('_', '-')}: unknown {getattr(self, name)!r}; choose from {allowed}")
        for name in ("rounds", "episodes_per_round", "eval_episodes", "iql_steps", "policy_episodes", "bc_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.reward_epochs < 1:
            raise ValueError(f"--reward-epochs must be >= 1, got {self.reward_epochs}")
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
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()
                if k not in skip}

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
    sim = env._sim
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


def make_split_env(cfg: RLERConfig, split: str, cameras: tuple[str, ...] = ()) -> Any:
    from .envs.metaworld import make_env

    if split == "id":
        return make_env(cfg.task, cameras=cameras, size=cfg.size, max_steps=cfg.max_steps, seed=0)
    kind, value = parse_ood(cfg.ood)
    if kind == "layouts":
        return make_env(cfg.task, cameras=cameras, size=cfg.size, max_steps=cfg.max_steps, seed=int(value))
    return shift_layouts(make_env(cfg.task, cameras=cameras, size=cfg.size, max_steps=cfg.max_steps, seed=0), value)


def reward_quality(model: Any, episodes: Iterable[Any]) -> dict[str, Any]:
    """Terminal MSE, τ_a, Brier (every frame against the outcome) and the temporal-consistency residual.

    Streams: one episode in memory at a time (only its predictions are kept)."""
    from .metrics import brier, kendall_tau_a, temporal_consistency_residual, terminal_mse

    preds, tasks, successes, targets = [], [], [], []
    for ep in episodes:
        preds.append(model.predict(ep))
        tasks.append(ep.task)
        successes.append(bool(ep.success))
        targets.append(float(ep.target))
    if not preds:
        return {"n": 0}
    terminal = [float(p[-1]) for p in preds]
    outcomes = np.concatenate([np.full(len(p), float(ok)) for p, ok in zip(preds, successes)])
    return {"n": len(preds), "n_success": int(sum(successes)), "mse": terminal_mse(terminal, targets),
            "tau_a": kendall_tau_a(tasks, successes, terminal), "brier": brier(np.concatenate(preds), outcomes),
            "residual": temporal_consistency_residual(preds, step=int(model.stride)),
            "mean_p": float(np.mean(np.concatenate(preds)))}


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
        if state["config"] != self.cfg.key():
            diff = {k: (state["config"].get(k), v) for k, v in self.cfg.key().items() if state["config"].get(k) != v}
            raise ValueError(f"{self.state_path}: this run was started with another configuration "
                             f"{diff} (then, now); use another --out")
        return state

    def done(self, step: str) -> bool:
        return step in self.state["steps"]

    def result(self, step: str) -> dict[str, Any]:
        return self.state["steps"][step]

    def _finish(self, step: str, result: dict[str, Any]) -> None:
        self.state["steps"][step] = {**result, "finished": time.time()}
        write_atomic(self.state_path, (json.dumps(self.state, indent=2, default=float) + "\n").encode())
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
    def env(self, split: str) -> Any:
        if split not in self._envs:
            self._envs[split] = make_split_env(self.cfg, split, self.cfg.env_cameras)
        return self._envs[split]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def policy_dir(self, k: int | str) -> Path:
        return self.out / "policies" / (f"p{k}" if isinstance(k, int) else str(k))

    def reward_dir(self, k: int | str) -> Path:
        return self.out / ("fixed" if k == "fixed" else f"rounds/{k}") / "reward"

    def load_policy(self, k: int | str) -> Any:
        from .rl.policies import GaussianPolicy

        return GaussianPolicy.from_pretrained(self.policy_dir(k))

    def load_reward(self, k: int | str) -> Any:
        from .models.factory import load_model

        return load_model(self.reward_dir(k) / "model", expect={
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

    def _rollouts(self, env: Any, actor: Any, seeds: list[int], source: str, name: str, round_: int) -> list[int]:
        """Roll ``actor`` out on ``seeds`` into the store, skipping seeds already stored (resume)."""
        from .envs.policies import rollout

        have = {(r["provenance"].get("source"), r["provenance"].get("seed"), r["provenance"].get("policy")): i
                for i, r in enumerate(self.store.records)}
        ids = []
        for seed in seeds:
            key = (source, int(seed), name)
            if key not in have:
                ep = rollout(env, actor, seed=int(seed))
                have[key] = self.store.append(ep, source=source, policy=name, round=round_, seed=int(seed))
            ids.append(have[key])
        return ids

    # ------------------------------------------------------------------ steps
    def start(self) -> dict[str, Any]:
        from .rl.bc import BCConfig, bc_policy

        policy, info = bc_policy(self.cfg.task, self.cfg.num_demos, BCConfig(epochs=self.cfg.bc_epochs),
                                 max_steps=self.cfg.max_steps, env=self.env("id"))
        policy.save_pretrained(self.policy_dir(0), extra={"rler": {"round": 0, "bc": info}})
        return {"bc": info, **self.evaluate(policy, policy_name(0), 0)}

    def evaluate(self, policy: Any, name: str, round_: int) -> dict[str, Any]:
        seeds = list(range(EVAL_SEED, EVAL_SEED + self.cfg.eval_episodes))
        out: dict[str, Any] = {}
        for split, source in (("id", "eval-id"), ("ood", "eval-ood")):
            ids = self._rollouts(self.env(split), policy.as_env_policy(deterministic=True, name=name), seeds,
                                 source, name, round_)
            outcomes = [bool(self.store.records[i]["success"]) for i in ids]
            out[f"success_{split}"] = float(np.mean(outcomes))
            out[f"outcomes_{split}"] = outcomes
        return out

    def collect(self, k: int) -> dict[str, Any]:
        from .collect import episode_seed

        name = policy_name(k)
        seeds = [episode_seed(self.cfg.seed, self.cfg.task, i, namespace=f"rler/{k}")
                 for i in range(self.cfg.episodes_per_round)]
        actor = self.load_policy(k).as_env_policy(deterministic=False, name=name)
        ids = self._rollouts(self.env("id"), actor, seeds, ROLLOUT, name, k)
        return {"episodes": len(ids), "data_success": float(np.mean([self.store.records[i]["success"] for i in ids]))}

    def _train_reward(self, ids: list[int], out_dir: Path, init: Any, seed: int, epochs: int,
                      max_steps: int = 0) -> Any:
        from .training import TrainConfig, train

        # the policy needs the state in every stored observation; the reward model reads its set's keys only
        tcfg = TrainConfig(method=self.cfg.reward_method, window=self.cfg.window, stride=self.cfg.stride,
                           epochs=epochs, lr=self.cfg.reward_lr, seed=seed, text_encoder=self.cfg.text_encoder,
                           obs_set=self.cfg.obs, d_model=self.cfg.d_model, n_layers=self.cfg.n_layers,
                           max_steps=max_steps, progress_bar=False, out_dir=str(out_dir))
        model = train(self.store.subset(ids), tcfg, model=init)
        model.save_pretrained(out_dir / "model")  # also when stopped at max_steps (train saves only full runs)
        return model

    def reward(self, k: int) -> dict[str, Any]:
        new = self.ids(ROLLOUT, [k])
        previous = self.load_reward(k - 1) if k > 0 else None
        drift = reward_quality(previous, (self.store[i] for i in new)) if previous is not None else None
        ids = new if self.cfg.reward_data == "new" else self.ids(ROLLOUT, range(k + 1))
        model = self._train_reward(ids, self.reward_dir(k), previous, self.cfg.seed * 1000 + k, self.cfg.reward_epochs)
        return {"train_episodes": len(ids), "train_steps": int(model.training_log["step"]), "drift": drift}

    def _relabel(self, model_key: int | str, ids: list[int], path: Path) -> dict[str, Any]:
        from .rl.relabel import relabel

        relabel(self.load_reward(model_key), self.store.subset(ids), path,
                model_name=str(self.reward_dir(model_key).resolve()))
        return {"episodes": len(ids), "rewards": str(path.relative_to(self.out))}

    def policy_ids(self, k: int) -> list[int]:
        return self.ids(ROLLOUT, [k] if self.cfg.policy_data == "new" else range(k + 1))

    def relabel(self, k: int) -> dict[str, Any]:
        if self.cfg.algo != "iql":
            return {"skipped": f"{self.cfg.algo} is online: the reward enters per step"}
        return self._relabel(k, self.policy_ids(k), self.out / f"rounds/{k}/rewards.jsonl")

    def _optimise(self, start: Any, model_key: int | str, ids: list[int], rewards: Path | None, seed: int,
                  iql_steps: int, episodes: int, first_round: int = 0) -> tuple[Any, dict[str, Any]]:
        """``first_round``: where the run's GRPO layouts start in the one stream every arm shares (round k
        of the loop continues after rounds 0 … k−1; the fixed arm covers them all from round 0)."""
        if self.cfg.algo == "iql":
            from .rl.iql import IQLConfig, train_iql, transitions_from_store

            data = transitions_from_store(self.store, str(rewards), ids=ids)
            icfg = IQLConfig(steps=iql_steps, seed=seed, batch_size=self.cfg.iql_batch,
                             **({"actor_lr": self.cfg.policy_lr} if self.cfg.policy_lr else {}))
            policy, history, _ = train_iql(data, start, icfg)
            return policy, {"algo": "iql", "transitions": len(data), "updates": iql_steps, "history": history[-3:]}
        from .models.factory import observation_spec

        model = self.load_reward(model_key)
        cameras = tuple(k for k, v in observation_spec(model).items() if v["kind"] == "image")
        from .rl.run import make_task_env

        if self.cfg.algo == "grpo":
            from .rl.grpo import GRPOConfig, train_grpo
            from .rl.reward import episode_rewards

            gcfg = GRPOConfig(episodes=episodes, seed=seed, layout_seed=self.cfg.seed,
                              **({"lr": self.cfg.policy_lr} if self.cfg.policy_lr else {}))
            per_iter = gcfg.group_size * gcfg.groups
            gcfg.first_group = first_round * max(1, self.cfg.policy_episodes // per_iter) * gcfg.groups
            env = make_task_env(self.cfg.task, cameras=cameras, size=self.cfg.size, max_steps=self.cfg.max_steps)
            try:
                policy, history = train_grpo(env, start, lambda ep: episode_rewards(model, ep)[1], gcfg)
            finally:
                env.close()
            return policy, {"algo": "grpo", "episodes": history[-1]["episodes"], "history": history[-3:]}
        from .rl.ppo import PPOConfig, train_ppo
        from .rl.wrapper import StateObservation, SuccessRewardWrapper

        pcfg = PPOConfig(episodes=episodes, seed=seed, **({"lr": self.cfg.policy_lr} if self.cfg.policy_lr else {}))
        env_fns = [lambda: StateObservation(SuccessRewardWrapper(make_task_env(
            self.cfg.task, cameras=cameras, size=self.cfg.size, max_steps=self.cfg.max_steps), model))
            for _ in range(pcfg.n_envs)]
        policy, record = train_ppo(env_fns, start, pcfg)
        return policy, {"algo": "ppo", "episodes": record["episodes"], "timesteps": record["timesteps"]}

    def policy(self, k: int) -> dict[str, Any]:
        policy, info = self._optimise(self.load_policy(k), k, self.policy_ids(k),
                                      self.out / f"rounds/{k}/rewards.jsonl", self.cfg.seed * 1000 + k,
                                      self.cfg.iql_steps, self.cfg.policy_episodes, first_round=k)
        policy.save_pretrained(self.policy_dir(k + 1), extra={"rler": {"round": k, "from": f"p{k}"}})
        return info

    def eval_round(self, k: int) -> dict[str, Any]:
        result = self.evaluate(self.load_policy(k + 1), policy_name(k + 1), k + 1)
        held_out = (self.store[i] for i in self.ids(EVAL_ID, [k], policy_name(k)))
        return {**result, "quality": reward_quality(self.load_reward(k), held_out)}

    # ------------------------------------------------------------------ the fixed baseline
    def fixed_reward(self) -> dict[str, Any]:
        budget = sum(self.result(f"r{k}.reward")["train_steps"] for k in range(self.cfg.rounds))
        ids = self.ids(ROLLOUT, range(self.cfg.rounds))
        # as many epochs as the budget could need; training stops at exactly the loop's total step count.
        # Round 0's seed: the fixed model starts from the initialisation the loop's first model had.
        model = self._train_reward(ids, self.reward_dir("fixed"), None, self.cfg.seed * 1000,
                                   epochs=10_000, max_steps=budget)
        return {"train_episodes": len(ids), "train_steps": int(model.training_log["step"]), "budget": budget}

    def fixed_relabel(self) -> dict[str, Any]:
        if self.cfg.algo != "iql":
            return {"skipped": f"{self.cfg.algo} is online"}
        return self._relabel("fixed", self.ids(ROLLOUT, range(self.cfg.rounds)), self.out / "fixed/rewards.jsonl")

    def fixed_policy(self) -> dict[str, Any]:
        r = self.cfg.rounds
        # the seeds of the loop's round 0 (shared across arms): the same start, and for GRPO the same
        # layouts, in the same order, as the loop's rounds 0 … R−1
        policy, info = self._optimise(self.load_policy(0), "fixed", self.ids(ROLLOUT, range(r)),
                                      self.out / "fixed/rewards.jsonl", self.cfg.seed * 1000,
                                      r * self.cfg.iql_steps, r * self.cfg.policy_episodes, first_round=0)
        policy.save_pretrained(self.policy_dir("fixed"), extra={"rler": {"baseline": "fixed", "from": "p0"}})
        return info

    def fixed_eval(self) -> dict[str, Any]:
        result = self.evaluate(self.load_policy("fixed"), "fixed", self.cfg.rounds)
        model = self.load_reward("fixed")
        start = (self.store[i] for i in self.ids(EVAL_ID, [0], policy_name(0)))
        final = (self.store[i] for i in self.ids(EVAL_ID, [self.cfg.rounds], "fixed"))
        return {**result, "quality": reward_quality(model, start), "quality_final": reward_quality(model, final)}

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


def run_rler(cfg: RLERConfig) -> dict[str, Any]:
    """Run (or resume) the loop and, with ``baseline="fixed"``, the baseline; returns ``rounds.json``'s content."""
    return RLERRun(cfg).run()


# ---------------------------------------------------------------------- report
def summary(run: RLERRun) -> dict[str, Any]:
    cfg, get = run.cfg, run.state["steps"].get
    start = get("start")
    rows = []
    for k in range(cfg.rounds):
        row: dict[str, Any] = {"round": k, "data_policy": policy_name(k), "policy": policy_name(k + 1)}
        if get(f"r{k}.collect"):
            row["data_success"] = get(f"r{k}.collect")["data_success"]
        if get(f"r{k}.reward"):
            rw = get(f"r{k}.reward")
            row.update(reward_train_episodes=rw["train_episodes"], reward_train_steps=rw["train_steps"],
                       drift=rw["drift"])
        if get(f"r{k}.policy"):
            row["policy_update"] = {k2: v for k2, v in get(f"r{k}.policy").items() if k2 not in ("history", "finished")}
        if get(f"r{k}.eval"):
            ev = get(f"r{k}.eval")
            row.update(success_id=ev["success_id"], success_ood=ev["success_ood"], quality=ev["quality"])
        rows.append(row)
    fixed = None
    if get("fixed.eval"):
        ev = get("fixed.eval")
        fixed = {"success_id": ev["success_id"], "success_ood": ev["success_ood"], "quality": ev["quality"],
                 "quality_final": ev["quality_final"], "reward_train_steps": get("fixed.reward")["train_steps"],
                 "policy_update": {k2: v for k2, v in get("fixed.policy").items() if k2 not in ("history", "finished")}}
    return {"config": dataclasses.asdict(cfg), "start": None if start is None else {
        "success_id": start["success_id"], "success_ood": start["success_ood"], "bc": start["bc"]},
        "rounds": rows, "fixed": fixed, "store_episodes": len(run.store)}


def _f(value: Any, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def write_report(run: RLERRun) -> dict[str, Any]:
    data = summary(run)
    out = run.out
    write_atomic(out / "rounds.json", (json.dumps(data, indent=2, default=float) + "\n").encode())
    cfg = run.cfg
    lines = [f"# RLER on {cfg.task} (seed {cfg.seed})", "",
             f"{cfg.rounds} rounds × {cfg.episodes_per_round} rollouts, policy: {cfg.algo} "
             f"({'IQL steps ' + str(cfg.iql_steps) if cfg.algo == 'iql' else str(cfg.policy_episodes) + ' episodes'}"
             f" per round, data {cfg.policy_data}), reward: {cfg.reward_method} on {cfg.obs}, adapted on "
             f"{cfg.reward_data} data, {cfg.reward_epochs} epochs per round. Success over {cfg.eval_episodes} fixed "
             f"episodes per split (OOD: {cfg.ood}), deterministic actions.", "",
             "| policy | trained in | success ID | success OOD | data success | M_k MSE ↓ | M_k τ_a ↑ | "
             "M_k residual →0 | drift residual (M_{k−1} on D_k) | drift MSE |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    if data["start"]:
        lines.append(f"| bc (π_0) | start | {_f(data['start']['success_id'])} | {_f(data['start']['success_ood'])} "
                     "| | | | | | |")
    for row in data["rounds"]:
        q, d = row.get("quality") or {}, row.get("drift") or {}
        lines.append(f"| {row['policy']} (π_{row['round'] + 1}) | round {row['round']} | {_f(row.get('success_id'))} "
                     f"| {_f(row.get('success_ood'))} | {_f(row.get('data_success'))} | {_f(q.get('mse'), 3)} "
                     f"| {_f(q.get('tau_a'))} | {_f(q.get('residual'), 4)} | {_f(d.get('residual'), 4)} "
                     f"| {_f(d.get('mse'), 3)} |")
    if data["fixed"]:
        fx = data["fixed"]
        q = fx["quality"]
        lines.append(f"| fixed (matched) | once | {_f(fx['success_id'])} | {_f(fx['success_ood'])} | | "
                     f"{_f(q.get('mse'), 3)} | {_f(q.get('tau_a'))} | {_f(q.get('residual'), 4)} | | |")
    lines += ["", "M_k: round k's reward model scored on π_k's evaluation rollouts (held out; π_k generated its "
              "new training data). Drift: the previous round's model M_{k−1} on the new policy's rollouts D_k, "
              "before adaptation (Theorem 1: the residual mean(p̂_{t+s} − p̂_t) is 0 in expectation for a model "
              "calibrated to the rollout policy). The fixed row's reward columns: its model on π_0's evaluation "
              "rollouts.", ""]
    if data["fixed"]:
        fx = data["fixed"]
        lines.append(f"Matched budgets: fixed reward model {fx['reward_train_steps']} optimizer steps (the loop's "
                     f"total: {sum(r.get('reward_train_steps', 0) for r in data['rounds'])}); policy "
                     f"{fx['policy_update']}.")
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
    rows = [r for r in data["rounds"] if "success_id" in r]
    if data["start"]:
        xs = [0] + [r["round"] + 1 for r in rows]
        for split, marker in (("id", "o"), ("ood", "s")):
            ax.plot(xs, [data["start"][f"success_{split}"]] + [r[f"success_{split}"] for r in rows], marker=marker,
                    label=f"RLER {split.upper()}")
        if data["fixed"]:
            x = data["config"]["rounds"]
            for split, marker in (("id", "^"), ("ood", "v")):
                ax.scatter([x], [data["fixed"][f"success_{split}"]], marker=marker, s=60, zorder=3,
                           label=f"fixed {split.upper()}")
    ax.set_xticks(range(data["config"]["rounds"] + 1))
    ax.set_xlabel("policy π_k (k = rounds of optimisation)")
    ax.set_ylabel("success")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    ax.set_title("policy success")
    xs = [r["round"] for r in rows]
    ax2.plot(xs, [(r.get("quality") or {}).get("residual", math.nan) for r in rows], marker="o",
             label="M_k on π_k eval rollouts")
    ax2.plot(xs, [(r.get("drift") or {}).get("residual", math.nan) if r.get("drift") else math.nan for r in rows],
             marker="s", label="M_{k−1} on D_k (drift)")
    ax2.set_xticks(range(data["config"]["rounds"]))
    ax2.axhline(0.0, color="grey", lw=0.8)
    ax2.set_xlabel("round k")
    ax2.set_ylabel("mean(p̂_{t+s} − p̂_t)")
    ax2.set_title("temporal-consistency residual")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    write_atomic(path, buf.getvalue())


# ---------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = RLERConfig(task="push-v3", out="")
    parser.add_argument("--task", required=True, help="MetaWorld task, e.g. push-v3")
    parser.add_argument("--out", required=True, help="run directory (created, or resumed)")
    parser.add_argument("--rounds", type=int, default=d.rounds, help="reward/policy rounds R")
    parser.add_argument("--episodes-per-round", type=int, default=d.episodes_per_round,
                        help="rollouts collected from the current policy each round")
    parser.add_argument("--algo", choices=ALGOS, default=d.algo, help="policy optimiser (iql: offline)")
    parser.add_argument("--reward-data", choices=("new", "all"), default=d.reward_data,
                        help="adapt the reward model on this round's rollouts or on all so far")
    parser.add_argument("--policy-data", choices=("new", "all"), default=d.policy_data,
                        help="IQL on this round's rollouts or on all so far")
    parser.add_argument("--baseline", choices=("none", "fixed"), default=d.baseline,
                        help="fixed: also run the matched fixed-reward baseline after the loop")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--obs", default=d.obs, metavar="OBS_SET",
                        help=f"reward-model observation set: {', '.join(OBS_SETS)} (default {d.obs}; privileged "
                             "renders no cameras and reads the simulator state)")
    parser.add_argument("--cameras", nargs="+", default=list(d.cameras), help="cameras rendered for the reward model")
    parser.add_argument("--size", type=int, default=d.size, help="image size of the cameras")
    parser.add_argument("--max-steps", type=int, default=None, help="episode cap (default: task preset)")
    parser.add_argument("--num-demos", type=int, default=None, help="expert demos for BC (default: task preset)")
    parser.add_argument("--bc-epochs", type=int, default=d.bc_epochs)
    parser.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="evaluation episodes per split")
    parser.add_argument("--ood", default=d.ood, help="out-of-distribution variant: shift-x:D or layouts:S")
    parser.add_argument("--reward-method", choices=("td", "mc"), default=d.reward_method)
    parser.add_argument("--reward-epochs", type=int, default=d.reward_epochs, help="reward epochs per round")
    parser.add_argument("--reward-lr", type=float, default=d.reward_lr)
    parser.add_argument("--text-encoder", choices=("hash", "minilm"), default=d.text_encoder)
    parser.add_argument("--d-model", type=int, default=d.d_model)
    parser.add_argument("--n-layers", type=int, default=d.n_layers)
    parser.add_argument("--iql-steps", type=int, default=d.iql_steps, help="IQL gradient steps per round")
    parser.add_argument("--iql-batch", type=int, default=d.iql_batch)
    parser.add_argument("--policy-episodes", type=int, default=d.policy_episodes,
                        help="ppo/grpo interaction episodes per round")
    parser.add_argument("--policy-lr", type=float, default=None, help="policy learning rate (default: per algorithm)")
    parser.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads")
    parser.add_argument("--stop-after", default=None, help="stop after this step (e.g. r0.reward, fixed.policy)")


def config_from_args(args: argparse.Namespace) -> RLERConfig:
    names = {f.name for f in dataclasses.fields(RLERConfig)}
    values = {k: v for k, v in vars(args).items() if k in names}
    values["cameras"] = tuple(values["cameras"])
    return RLERConfig(**values)


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    try:
        data = run_rler(cfg)
    except StopRequested as exc:
        print(f"evta rler: {exc}; rerun the same command to continue")
        return 0
    start, last = data["start"], data["rounds"][-1]
    text = (f"{cfg.task} seed {cfg.seed}: success ID {start['success_id']:.2f} -> {last['success_id']:.2f}, "
            f"OOD {start['success_ood']:.2f} -> {last['success_ood']:.2f} after {cfg.rounds} rounds")
    if data["fixed"]:
        text += f"; fixed baseline ID {data['fixed']['success_id']:.2f}, OOD {data['fixed']['success_ood']:.2f}"
    print(f"{text}; wrote {Path(cfg.out) / 'REPORT.md'}")
    return 0
