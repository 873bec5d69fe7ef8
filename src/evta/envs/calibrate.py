"""``evta calibrate``: find, per task, an episode cap and a noise setting that give mixed rollouts.

For each task:

1. The scripted expert runs ``episodes`` state-only rollouts with a 500-step cap; the episode cap is
   1.5x the 90th percentile of its first-success steps, rounded up to 10 and clipped to [50, 200], then
   rounded up to a multiple of ``frame_skip`` (the one collection will store frames at, 2 for the
   benchmark): ``rollout`` refuses other caps, so that every episode ends on a stored step.
2. Bisection over one knob on ``episodes`` rollouts per candidate, always on the same episode seeds
   (common random numbers keep the success curve nearly monotone), until a candidate lands within
   ``tolerance`` of the target rate. The knob depends on ``mode``:

   * ``fault`` (default): mild action noise (``random_action_prob`` 0.1, ``noise_std`` 0.1) and the
     per-episode chance ``fault_prob`` of a perception fault (``evta.envs.policies``) of size
     ``fault_scale`` = 0.2 m, beginning by ``fault_onset`` = 0.6x the expert's median steps. Failures
     then end away from success, as a learned policy's do.
   * ``random``: the per-step random-action chance (Gaussian std 0); if even a chance of 1 leaves
     success above the band, the Gaussian std is bisected as a second knob on top of it. Failures are
     then mostly a slowed-down expert running out of time just short of success.
3. The chosen setting is measured again on fresh seeds; that independent measurement is what the
   schedule records (choosing the best of several noisy estimates would otherwise bias the rate
   toward the target). If it is not within ``validate_tolerance`` of the target (and inside the band),
   the setting is nudged from the pooled estimate and measured again on new seeds.

Rollouts are state-only (no rendering). They follow the same physics as rendered ones bit for bit
(see ``MetaWorldEnv.reset``), so the schedule holds for image collection too. They store every step:
the outcome is decided at the first success, so it does not depend on the frame skip.

Output: ``evta calibrate`` writes ``noise_schedule.json`` in the current directory unless ``--out``
says otherwise, never the packaged schedule unless asked to by name; ``--schedule`` names a schedule
to start from (its other tasks are kept), e.g. the packaged one, to extend it with new tasks.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import opt, same_as
from evta.data.collect import CollectConfig
from evta.envs.policies import SCHEDULE_FORMAT, SCHEDULE_PATH, ExpertPolicy, NoisyExpertPolicy, rollout
from evta.parallel import run_jobs

#: Where ``evta calibrate`` writes by default: the current directory, never the installed package.
DEFAULT_OUT = "noise_schedule.json"
#: The frame skip caps are made a multiple of by default: the benchmark's (``BenchmarkConfig.frame_skip``).
DEFAULT_FRAME_SKIP = 2
EXPERT_CAP = 500
MODES = ("fault", "random")
#: The fixed part of a ``fault``-mode setting (the knob, ``fault_prob``, is calibrated).
FAULT_DEFAULTS = {"random_action_prob": 0.1, "noise_std": 0.1, "fault_scale": 0.2}
FAULT_ONSET_FRACTION = 0.6


def _seeds(seed: int, task: str, count: int, namespace: str) -> list[int]:
    from evta.data.collect import episode_seed

    return [episode_seed(seed, task, i, namespace=namespace) for i in range(count)]


def _success_rate(env, policy, seeds: list[int], max_steps: int) -> tuple[float, list[int | None]]:
    """Success fraction, and the first-success step of each episode (None for a failure)."""
    steps: list[int | None] = []
    for s in seeds:
        ep = rollout(env, policy, seed=s, max_steps=max_steps)
        steps.append(ep.meta["success_step"])
    return sum(x is not None for x in steps) / len(seeds), steps


@dataclasses.dataclass
class _Calibration:
    """One task's calibration: the env, the search settings and every measurement so far (``history``)."""

    task: str
    env: Any
    target: float
    band: tuple[float, float]
    tolerance: float
    validate_tolerance: float
    max_iters: int
    max_steps: int
    log: Any
    history: list[dict[str, Any]] = dataclasses.field(default_factory=list)

    def measure(self, setting: dict[str, float], seeds: list[int], stage: str) -> float:
        policy = NoisyExpertPolicy(self.task, **setting)
        rate, _ = _success_rate(self.env, policy, seeds, self.max_steps)
        self.history.append({"stage": stage, **{k: round(v, 6) for k, v in setting.items()},
                             "success_rate": rate, "episodes": len(seeds)})
        shown = " ".join(f"{k}={v:.4g}" for k, v in setting.items())
        self.log(f"  {stage:9s} {shown}: {rate:.0%}")
        return rate

    def bisect(self, knob: str, lo: float, hi: float, fixed: dict[str, float],
               seeds: list[int]) -> tuple[dict[str, float], float]:
        best = None
        for _ in range(self.max_iters):
            setting = {**fixed, knob: 0.5 * (lo + hi)}
            rate = self.measure(setting, seeds, "search")
            if best is None or abs(rate - self.target) < abs(best[1] - self.target):
                best = (setting, rate)
            if abs(rate - self.target) <= self.tolerance:
                break
            lo, hi = (setting[knob], hi) if rate > self.target else (lo, setting[knob])
        assert best is not None
        return best

    def search(self, mode: str, base: dict[str, float], seeds: list[int]) -> tuple[str, dict[str, float], float]:
        """The knob tuned last, and the setting and rate the bisection found."""
        if mode == "fault":
            knob = "fault_prob"
            setting, rate = self.bisect(knob, 0.0, 1.0, base, seeds)
        else:
            knob = "random_action_prob"
            setting, rate = self.bisect(knob, 0.0, 1.0, base, seeds)
            if rate > self.band[1]:
                # Random actions alone do not break this task often enough: add Gaussian noise on top.
                fixed = {**base, "random_action_prob": max(setting[knob], 0.9)}
                knob = "noise_std"
                setting, rate = self.bisect(knob, 0.0, 5.0, fixed, seeds)
        return knob, setting, rate

    def validate(self, knob: str, setting: dict[str, float], rate: float, search_seeds: list[int],
                 seed: int, episodes: int) -> tuple[dict[str, float], float, list[int]]:
        """Measure the setting on fresh seeds until it lands in the band, nudging the knob between tries;
        the final setting, its measured rate and the seeds it was measured on."""
        band, target = self.band, self.target
        validation_seeds = _seeds(seed, self.task, episodes, "validate")
        pooled_n, pooled_wins = len(search_seeds), rate * len(search_seeds)
        attempts = 4
        for attempt in range(attempts):
            seeds = validation_seeds if attempt == 0 else _seeds(seed, self.task, episodes, f"validate{attempt}")
            measured = self.measure(setting, seeds, "validate")
            # Ask for margin inside the band on all but the last try: a rate of 0.30 on 30 episodes is
            # as likely to be 0.25 as 0.35 next time.
            margin = self.validate_tolerance if attempt < attempts - 1 else max(target - band[0], band[1] - target)
            if band[0] <= measured <= band[1] and abs(measured - target) <= margin:
                return setting, measured, seeds
            # Nudge the knob that was tuned last, using everything measured at this setting; every knob
            # lowers success as it grows.
            pooled_wins += measured * len(seeds)
            pooled_n += len(seeds)
            step = 0.5 * (pooled_wins / pooled_n - target)
            if knob == "noise_std":  # unbounded above: scale it
                value = max(0.0, setting[knob] * (1 + step))
            else:  # a probability: shift it, at least a little when it is near 0
                value = float(np.clip(setting[knob] + step * max(setting[knob], 0.05), 0.0, 1.0))
            setting = {**setting, knob: value}
            pooled_n, pooled_wins = 0, 0.0
        shown = ", ".join(f"{k}={v:.3f}" for k, v in setting.items())
        raise RuntimeError(f"calibrate {self.task}: could not land the noisy expert's success in "
                           f"[{band[0]}, {band[1]}] (last measured {measured:.0%} at {shown})")


def _expert_run(env, task: str, seed: int, episodes: int, band: tuple[float, float], max_steps: int | None,
                frame_skip: int, log) -> tuple[float, list[int], int]:
    """The scripted expert's success rate, its first-success steps and the cap they imply (unless given)."""
    expert_rate, expert_steps = _success_rate(env, ExpertPolicy(task), _seeds(seed, task, episodes, "expert"),
                                              EXPERT_CAP)
    ok = [s for s in expert_steps if s is not None]
    if expert_rate < band[1]:
        raise RuntimeError(f"calibrate {task}: the scripted expert succeeds only {expert_rate:.0%} of "
                           f"{episodes} episodes; a noisy version cannot be tuned to a mixed rate")
    if max_steps is None:
        p90 = float(np.percentile(ok, 90))
        max_steps = int(min(200, max(50, math.ceil(1.5 * p90 / 10) * 10)))
        max_steps = math.ceil(max_steps / frame_skip) * frame_skip
    log(f"{task}: expert {expert_rate:.0%} success, median {np.median(ok):.0f} steps -> cap {max_steps}")
    return expert_rate, ok, max_steps


def calibrate_task(task: str, episodes: int = 30, seed: int = 0, target: float = 0.5,
                   band: tuple[float, float] = (0.3, 0.7), tolerance: float = 0.1, validate_tolerance: float = 0.15,
                   max_iters: int = 8, max_steps: int | None = None, mode: str = "fault",
                   frame_skip: int = DEFAULT_FRAME_SKIP, log=print) -> dict[str, Any]:
    """Measure a schedule entry for one task (see the module docstring); its cap is a multiple of
    ``frame_skip``."""
    from evta.envs.metaworld import MetaWorldEnv

    if mode not in MODES:
        raise ValueError(f"calibrate {task}: unknown mode {mode!r}; choose from {MODES}")
    check_cap(task, max_steps, frame_skip)

    started = time.time()
    env = MetaWorldEnv(task, cameras=(), max_steps=EXPERT_CAP, seed=seed)
    try:
        expert_rate, ok, max_steps = _expert_run(env, task, seed, episodes, band, max_steps, frame_skip, log)
        run = _Calibration(task, env, target, band, tolerance, validate_tolerance, max_iters, max_steps, log)
        search_seeds = _seeds(seed, task, episodes, "search")
        if mode == "fault":
            base = {**FAULT_DEFAULTS, "fault_onset": int(round(FAULT_ONSET_FRACTION * float(np.median(ok))))}
        else:
            base = {"random_action_prob": 0.0, "noise_std": 0.0}
        knob, setting, rate = run.search(mode, base, search_seeds)
        setting, measured, validation_seeds = run.validate(knob, setting, rate, search_seeds, seed, episodes)
    finally:
        env.close()
    return {
        "max_steps": max_steps, "frame_skip": frame_skip, "mode": mode,
        **{k: (round(v, 6) if isinstance(v, float) else v) for k, v in setting.items()},
        "success_rate": measured, "episodes": len(validation_seeds), "validation_seeds": validation_seeds,
        "expert_success_rate": expert_rate, "expert_median_steps": float(np.median(ok)),
        "expert_p90_steps": float(np.percentile(ok, 90)), "search": run.history,
        "seconds": round(time.time() - started, 1),
    }


def check_cap(task: str, max_steps: int | None, frame_skip: int) -> None:
    """Refuse a frame skip that is not a positive int, or a given cap that is not a multiple of it."""
    if not isinstance(frame_skip, int) or frame_skip < 1:
        raise ValueError(f"calibrate {task}: frame_skip must be a positive int, got {frame_skip!r}")
    if max_steps is not None and max_steps % frame_skip:
        raise ValueError(f"calibrate {task}: the cap --max-steps {max_steps} is not a multiple of --frame-skip "
                         f"{frame_skip}; collection with that frame skip would refuse it (episodes must end on "
                         "a stored step). Give a multiple, or the frame skip collection will use")


def _calibrate_job(job: tuple[str, dict[str, Any]]) -> tuple[str, dict[str, Any], list[str]]:
    task, kwargs = job
    lines: list[str] = []
    entry = calibrate_task(task, log=lines.append, **kwargs)
    return task, entry, lines


def _read_start(path: Path, role: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} ({role}): not valid JSON ({exc}); refusing to overwrite it") from exc
    if data.get("format") != SCHEDULE_FORMAT or not isinstance(data.get("tasks"), dict):
        raise ValueError(f"{path} ({role}): exists and is not an evta noise schedule; refusing to overwrite it")
    return data


def calibrate(tasks: list[str], episodes: int = 30, seed: int = 0, out: str | Path = DEFAULT_OUT,
              workers: int = 1, schedule: str | Path | None = None, **kwargs: Any) -> dict[str, Any]:
    """Calibrate each task and write the schedule file ``out``: the entries of ``schedule`` (default:
    ``out`` itself if it exists; an existing ``out`` is replaced when ``schedule`` is given) with these
    tasks' entries added or replaced."""
    from evta.envs.tasks import resolve_tasks

    tasks = resolve_tasks(tasks)
    for task in tasks:  # before hours of rollouts
        check_cap(task, kwargs.get("max_steps"), kwargs.get("frame_skip", DEFAULT_FRAME_SKIP))
    out = Path(out)
    if out.exists():
        data = _read_start(out, "--out")
    if schedule is not None:
        start = Path(schedule)
        if not start.exists():
            raise FileNotFoundError(f"{start}: no such noise schedule to start from (--schedule)")
        data = _read_start(start, "--schedule")
    elif not out.exists():
        data = {"format": SCHEDULE_FORMAT, "version": 1, "tasks": {}}
    settings = {"episodes": episodes, "seed": seed, **kwargs}
    jobs = [(t, settings) for t in tasks]
    if workers > 1:
        for task, entry, lines in run_jobs(_calibrate_job, jobs, workers, ordered=True, what="calibrating",
                                           describe=lambda job: f"task {job[0]}"):
            print("\n".join(lines), flush=True)
            data["tasks"][task] = entry
    else:
        for task, s in jobs:
            data["tasks"][task] = calibrate_task(task, **s)
    data["calibration"] = {
        "method": "bisection over fault_prob (mode fault) or random_action_prob then noise_std (mode random) "
                  "on state-only rollouts; the recorded success_rate is an independent re-measurement on "
                  "validation_seeds",
        "episodes_per_setting": episodes, "seed": seed, "target": kwargs.get("target", 0.5),
        "band": list(kwargs.get("band", (0.3, 0.7))),
        "frame_skip": kwargs.get("frame_skip", DEFAULT_FRAME_SKIP),
        "seed_rule": "evta.data.collect.episode_seed(seed, task, i, namespace) for namespace in expert, search, "
                     "validate (validate1, validate2, ... for re-measurements); the env is built with MetaWorld "
                     "MT1 seed=seed",
    }
    data["tasks"] = dict(sorted(data["tasks"].items()))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(data, indent=1) + "\n")
    from evta.envs import policies

    policies._read_schedule.cache_clear()
    return data


@dataclasses.dataclass
class CalibrateConfig:
    """Every option of ``evta calibrate``."""

    tasks: list[str] = same_as(CollectConfig, "tasks", default=["full"])
    episodes: int = opt(30, "rollouts per candidate setting")
    seed: int = opt(0, "calibration seed: the episode seeds of every phase derive from it, and the env is built "
                       "with it")
    target: float = opt(0.5, "success rate to aim for")
    band: tuple[float, float] = opt((0.3, 0.7), "acceptable success range", nargs=2)
    max_steps: int | None = opt(None, "episode cap, a multiple of --frame-skip (default: from the expert)")
    frame_skip: int = opt(DEFAULT_FRAME_SKIP, "the frame skip collection will use: caps are made a multiple of it "
                                              "(the default is the benchmark's)")
    mode: str = opt("fault", "fault: perception faults on a mildly noisy expert; random: random actions",
                    choices=list(MODES))
    workers: int = opt(1, "tasks calibrated in parallel")
    out: str = opt(DEFAULT_OUT, "schedule JSON to write, merged into if it exists (by default in the current "
                                "directory); the packaged schedule is written only if named here")
    schedule: str | None = opt(None, "schedule to start from: its entries for other tasks are kept (default: --out "
                                     f"if it exists, else none). To extend the packaged one: --schedule "
                                     f"{SCHEDULE_PATH}", metavar="PATH")

    def __post_init__(self) -> None:
        if not 0 < self.band[0] < self.target < self.band[1] < 1:
            raise ValueError(f"--band {list(self.band)} must bracket --target {self.target} inside (0, 1)")
