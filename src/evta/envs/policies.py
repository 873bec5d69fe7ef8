"""Scripted MetaWorld policies (expert, noisy expert) and the rollout that turns one into an Episode.

A noisy expert takes, at every step, a uniform random action with probability ``random_action_prob``
and otherwise the scripted expert's action plus Gaussian noise of std ``noise_std`` (clipped to the
action box).

It can also suffer a *perception fault*: with probability ``fault_prob`` per episode, from a step drawn
uniformly in ``[0, fault_onset]`` on, the expert sees every object and goal position shifted by one
horizontal offset (length uniform in ``[fault_scale/2, fault_scale]`` metres, direction uniform), so it
goes on acting, confidently, on a wrong picture of the scene: it misses the handle, presses beside the
button, pushes the puck to the wrong place, drops what it held. Such failures end in a state that
differs from success, like a learned policy's failures. Action noise alone mostly fails by running out
of time a little short of success, an outcome the last few frames cannot tell from a late success.

``NoisyExpertPolicy.calibrated(task)`` reads the per-task setting that ``evta calibrate`` measured to
give mixed (~50% success) rollouts, from a schedule file: by default the packaged ``noise_schedule.json``
next to this file, or one a user calibrated (``--schedule PATH`` on the command line).
"""

from __future__ import annotations

import json
import warnings
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from evta.data.episode import Episode

SCHEDULE_PATH = Path(__file__).with_name("noise_schedule.json")
SCHEDULE_FORMAT = "evta-noise-schedule"


@runtime_checkable
class Policy(Protocol):
    """What :func:`rollout` drives: seeded per episode, maps an observation dict to a float32[4] action."""

    name: str

    def reset(self, seed: int) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray: ...


def _expert_for(task: str):
    from metaworld.policies import ENV_POLICY_MAP

    if task not in ENV_POLICY_MAP:
        raise ValueError(f"no scripted MetaWorld expert for task {task!r}")
    # MetaWorld's experts warn on most steps that their gains exceed the action box; the actions are
    # clipped to the box below, so the warning says nothing (a narrow, process-wide filter).
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
    return ENV_POLICY_MAP[task]()


def _state(obs: dict[str, np.ndarray], who: str) -> np.ndarray:
    if "state" not in obs:
        raise ValueError(f"{who}: the scripted expert needs obs['state'], got keys {sorted(obs)}")
    return np.asarray(obs["state"], dtype=np.float64)


class ExpertPolicy:
    """MetaWorld's scripted expert for one task (deterministic given the state)."""

    name = "expert"

    def __init__(self, task: str):
        self.task = task
        self._expert = _expert_for(task)

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        action = self._expert.get_action(_state(obs, f"ExpertPolicy({self.task})"))
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def params(self) -> dict[str, Any]:
        return {"noise_std": 0.0, "random_action_prob": 0.0}


# Where MetaWorld's 39-d state holds object and goal positions (current frame, previous frame, goal):
# the entries a perception fault shifts. The hand (0:3, 18:21) is perceived correctly.
POSITION_SLICES = (slice(4, 7), slice(11, 14), slice(22, 25), slice(29, 32), slice(36, 39))


class NoisyExpertPolicy:
    """The scripted expert with random-action, Gaussian-noise and perception-fault corruption."""

    name = "noisy-expert"

    def __init__(self, task: str, noise_std: float = 0.0, random_action_prob: float = 0.0, seed: int = 0,
                 fault_prob: float = 0.0, fault_scale: float = 0.1, fault_onset: int = 0):
        if not np.isfinite(noise_std) or noise_std < 0:
            raise ValueError(f"NoisyExpertPolicy({task}): noise_std must be >= 0, got {noise_std}")
        for name, value in (("random_action_prob", random_action_prob), ("fault_prob", fault_prob)):
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"NoisyExpertPolicy({task}): {name} must be in [0, 1], got {value}")
        if not np.isfinite(fault_scale) or fault_scale < 0:
            raise ValueError(f"NoisyExpertPolicy({task}): fault_scale must be >= 0, got {fault_scale}")
        if int(fault_onset) < 0:
            raise ValueError(f"NoisyExpertPolicy({task}): fault_onset must be >= 0, got {fault_onset}")
        self.task = task
        self.noise_std = float(noise_std)
        self.random_action_prob = float(random_action_prob)
        self.fault_prob = float(fault_prob)
        self.fault_scale = float(fault_scale)
        self.fault_onset = int(fault_onset)
        self._expert = _expert_for(task)
        self.reset(seed)

    @classmethod
    def calibrated(cls, task: str, seed: int = 0, path: str | Path | None = None) -> NoisyExpertPolicy:
        """The noise setting measured by ``evta calibrate`` for ``task`` (in schedule ``path``, default
        the packaged one)."""
        entry = schedule_entry(task, path)
        return cls(task, noise_std=entry["noise_std"], random_action_prob=entry["random_action_prob"], seed=seed,
                   fault_prob=entry.get("fault_prob", 0.0), fault_scale=entry.get("fault_scale", 0.1),
                   fault_onset=entry.get("fault_onset", 0))

    def reset(self, seed: int) -> None:
        # Streams separate from the env's (which is seeded with the same episode seed); the fault has its
        # own, so the per-step noise is the same with and without faults.
        self._rng = np.random.default_rng([int(seed), 0x5EED])
        fault_rng = np.random.default_rng([int(seed), 0xFA17])
        draw = fault_rng.random()
        onset = fault_rng.integers(0, self.fault_onset + 1)
        length = fault_rng.uniform(0.5, 1.0) * self.fault_scale
        angle = fault_rng.uniform(0.0, 2 * np.pi)
        self.fault_step = int(onset) if draw < self.fault_prob else None
        self.fault_offset = np.array([length * np.cos(angle), length * np.sin(angle), 0.0])
        self._step = 0

    def perceived(self, state: np.ndarray) -> np.ndarray:
        """The state as the expert sees it at the current step (shifted once a fault has begun)."""
        if self.fault_step is None or self._step < self.fault_step:
            return state
        state = state.copy()
        for part in POSITION_SLICES:
            state[part] += self.fault_offset
        return state

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        state = self.perceived(_state(obs, f"NoisyExpertPolicy({self.task})"))
        self._step += 1
        expert = np.clip(self._expert.get_action(state), -1.0, 1.0)
        # Draw both random parts every step so the stream does not depend on which branch was taken.
        coin = self._rng.random()
        uniform = self._rng.uniform(-1.0, 1.0, size=4)
        gauss = self._rng.normal(0.0, 1.0, size=4) * self.noise_std
        action = uniform if coin < self.random_action_prob else np.clip(expert + gauss, -1.0, 1.0)
        return action.astype(np.float32)

    def params(self) -> dict[str, Any]:
        return {"noise_std": self.noise_std, "random_action_prob": self.random_action_prob,
                "fault_prob": self.fault_prob, "fault_scale": self.fault_scale, "fault_onset": self.fault_onset,
                "fault_step": self.fault_step}


def make_policy(kind: str, task: str, seed: int = 0, schedule: str | Path | None = None,
                bc_schedule: str | Path | None = None) -> Policy:
    """``"expert"``, ``"noisy"`` (the noisy expert calibrated in ``schedule``, default the packaged one) or
    ``"bc"`` (the behaviour-cloned policy of ``bc_schedule``'s entry, default the packaged BC schedule)."""
    if kind == "expert":
        return ExpertPolicy(task)
    if kind == "noisy":
        return NoisyExpertPolicy.calibrated(task, seed=seed, path=schedule)
    if kind == "bc":
        from evta.envs.bc import make_bc_policy

        return make_bc_policy(task, bc_schedule)
    raise ValueError(f"unknown policy {kind!r}: choose 'expert', 'noisy' or 'bc'")


# ---------------------------------------------------------------------- schedule
def read_schedule_tasks(p: Path, fmt: str, what: str, how_to_make: str) -> dict[str, Any]:
    """The ``tasks`` mapping of a schedule file (``{"format": fmt, "tasks": {...}}``), with errors naming the file."""
    if not p.exists():
        raise FileNotFoundError(f"{p}: no {what} file; {how_to_make}")
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{p}: not valid JSON ({exc})") from exc
    if data.get("format") != fmt or not isinstance(data.get("tasks"), dict):
        raise ValueError(f"{p}: not an evta {what} (field 'format' must be {fmt!r}, field 'tasks' a mapping)")
    return data["tasks"]


@lru_cache(maxsize=8)
def _read_schedule(path: str) -> dict[str, dict[str, Any]]:
    p = Path(path)
    tasks = read_schedule_tasks(p, SCHEDULE_FORMAT, "noise schedule",
                                f"run `evta calibrate --tasks TASK ... --out {p}` to make one")
    for task, entry in tasks.items():
        for field in ("max_steps", "noise_std", "random_action_prob"):
            if field not in entry:
                raise ValueError(f"{p}: task {task!r}: missing field {field!r}")
    return tasks


def load_schedule(path: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """``{task: {max_steps, noise_std, random_action_prob, success_rate, ...}}`` from the schedule file
    ``path`` (an error if it does not exist), or from the packaged one ({} if it is missing)."""
    if path is None:
        if not SCHEDULE_PATH.exists():
            return {}
        path = SCHEDULE_PATH
    return dict(_read_schedule(str(Path(path).resolve())))


def calibrate_hint(task: str, path: str | Path | None = None) -> str:
    """The command that adds ``task`` to schedule ``path`` (the packaged one: to a user copy of it)."""
    p = Path(path) if path is not None else SCHEDULE_PATH
    if p.resolve() == SCHEDULE_PATH.resolve():
        return (f"run `evta calibrate --tasks {task} --schedule {SCHEDULE_PATH} --out noise_schedule.json` and "
                "pass `--schedule noise_schedule.json` to collect/demo")
    return f"run `evta calibrate --tasks {task} --out {p}` (it merges into the file)"


def schedule_entry(task: str, path: str | Path | None = None) -> dict[str, Any]:
    """The calibrated entry of ``task`` in schedule ``path`` (default the packaged one)."""
    p = Path(path) if path is not None else SCHEDULE_PATH
    tasks = _read_schedule(str(p.resolve()))
    if task not in tasks:
        raise ValueError(f"noise schedule {p}: no calibrated entry for task {task!r} (it has "
                         f"{', '.join(sorted(tasks)) or 'none'}); {calibrate_hint(task, p)}")
    return tasks[task]


# ---------------------------------------------------------------------- rollout
def rollout(env, policy: Policy, seed: int, max_steps: int | None = None, frame_skip: int = 1) -> Episode:
    """Run one episode until its first success (then on to the next stored step) or ``max_steps``.

    Every action is recorded (``float32 [T, 4]``); observations are stored at steps 0, k, 2k, ...
    (k = ``frame_skip``). ``max_steps`` must be a multiple of k, so a failure ends on a stored step; an
    episode that first succeeds between two stored steps runs on (the policy keeps acting) to the next
    one, so every episode's stored frames are evenly spaced whatever its outcome. Without the run-on a
    success would end with a short last gap, and MetaWorld's state, which repeats the previous step's
    positions in ``state[18:36]``, would show that gap in the last frame: a label in the timing
    (docs/DATA.md, "Episodes that store every k-th frame"). The outcome is still decided at the first success.

    ``meta["frame_steps"]`` lists the env step of every stored observation, ``meta["steps"]`` the steps
    run (run-on included), ``meta["success_step"]`` the first success's step (None for a failure). An env
    that ends an episode on its own (terminated without success, truncated) ends it at that step.
    """
    if not isinstance(frame_skip, int) or frame_skip < 1:
        raise ValueError(f"rollout: frame_skip must be a positive int, got {frame_skip!r}")
    render_every = getattr(env, "render_every", 1)
    if frame_skip % render_every != 0:
        raise ValueError(f"rollout: frame_skip={frame_skip} stores frames the env does not render "
                         f"(render_every={render_every}); use a multiple of render_every")
    cap = getattr(env, "max_steps", None)
    if max_steps is None:
        max_steps = cap
    if max_steps is None or max_steps < 1:
        raise ValueError(f"rollout: max_steps must be a positive int, got {max_steps!r}")
    if cap is not None and max_steps > cap:
        raise ValueError(f"rollout: max_steps={max_steps} exceeds the env's cap of {cap} steps")
    if max_steps % frame_skip != 0:
        task = getattr(env, "task", getattr(policy, "task", "unknown"))
        raise ValueError(f"rollout({task}): the cap max_steps={max_steps} is not a multiple of frame_skip="
                         f"{frame_skip}; failures would end between stored steps (a short last gap, unlike "
                         f"successes). Use a cap that is a multiple of {frame_skip}")

    obs, _ = env.reset(seed=int(seed))
    policy.reset(int(seed))
    frames: dict[str, list[np.ndarray]] = {k: [v] for k, v in obs.items()}
    frame_steps = [0]
    actions: list[np.ndarray] = []
    success_step: int | None = None
    for t in range(1, max_steps + 1):
        action = np.asarray(policy.act(obs), dtype=np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        if success_step is None and info.get("success", False):
            success_step = t
        if success_step is not None:
            # Run on to the next stored step (never past the cap: it is a multiple of frame_skip).
            done = t % frame_skip == 0 or truncated
        else:
            done = terminated or truncated or t == max_steps
        if t % frame_skip == 0 or done:
            for k, v in obs.items():
                frames[k].append(v)
            frame_steps.append(t)
        if done:
            break
    steps = len(actions)
    success = success_step is not None
    env_name = getattr(env, "task", getattr(policy, "task", "unknown"))
    params = policy.params() if hasattr(policy, "params") else {}
    instruction = getattr(env, "instruction", None)
    if instruction is None:
        from evta.envs.metaworld import task_text
        instruction = task_text(env_name)
    meta = {"source": "metaworld", "policy": policy.name, "seed": int(seed), "task": env_name,
            "env_name": env_name, **params, "steps": steps, "max_steps": int(max_steps),
            "layout_seed": getattr(env, "seed_value", None), "frame_steps": frame_steps,
            "success_step": success_step}
    return Episode(task=instruction, observations={k: np.stack(v) for k, v in frames.items()},
                   success=success, actions=np.stack(actions).astype(np.float32), meta=meta,
                   frame_skip=frame_skip, name=f"{env_name}/seed{int(seed)}", schema=getattr(env, "schema", None))
