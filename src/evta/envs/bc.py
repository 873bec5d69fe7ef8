"""A behaviour-cloned policy as a data source: rollouts of a policy's own, not of a noisy scripted expert.

The paper trains its reward model on rollouts of a supervised (SFT) policy that succeeds about half of the
time and judges it on data that policy did not produce. ``evta collect --policy bc`` does the same on
MetaWorld: per task, a Gaussian MLP policy is cloned from ``num_demos`` scripted-expert demonstrations
(:mod:`evta.rl.bc`) and rolled out stochastically, ``a = clip(μ(s) + σ·ε)``. The number of demos is
chosen per task by ``evta calibrate-bc`` so that the stochastic success lands in a band (35–65 % by
default, the paper's SFT policy is ~55 %), and recorded, with everything the policy was made from, in a BC
schedule (``bc_schedule.json``; a packaged one covers the ``demo`` tasks).

Layouts: the demonstrations are recorded on MT1's layouts for construction seed ``demo_layout_seed``
(default 1000) and the calibration rollouts on those of ``calibration_layout_seed`` (default 2000); a
collection draws its own from ``--seed`` (0, 1, ... by default), so none of them shares the demos'
layouts. The policy reads the simulator's full state (it is a policy, not the reward model: nothing of it
reaches the stored observations, which are the cameras and the robot's state as for every collection).

A policy is a pure function of its schedule entry (demo seeds, layouts, BC epochs and seed): collection
trains it once in the parent process and hands its weights to the workers.
"""

from __future__ import annotations

import dataclasses
import json
import math
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import opt

BC_SCHEDULE_PATH = Path(__file__).with_name("bc_schedule.json")
BC_SCHEDULE_FORMAT = "evta-bc-schedule"
ENTRY_FIELDS = ("num_demos", "sigma", "bc_epochs", "demo_seed", "demo_layout_seed", "max_steps")
POLICY_NAME = "bc-policy"


@dataclasses.dataclass(frozen=True)
class BCEntry:
    """What one task's BC policy is made from (and what it measured)."""

    num_demos: int
    sigma: float
    bc_epochs: int = 200
    demo_seed: int = 0
    demo_layout_seed: int = 1000
    max_steps: int = 120
    success_rate: float | None = None
    """Stochastic success measured on fresh episode seeds after the choice (``evta calibrate-bc``)."""

    def params(self) -> dict[str, Any]:
        """What an episode's meta records of its policy."""
        return {"bc_num_demos": self.num_demos, "bc_sigma": self.sigma, "bc_epochs": self.bc_epochs,
                "bc_demo_seed": self.demo_seed, "bc_demo_layout_seed": self.demo_layout_seed}


# ---------------------------------------------------------------------- schedule
def _entry(path: Path, task: str, raw: Any) -> BCEntry:
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: task {task!r}: entry must be a mapping, got {type(raw).__name__}")
    for field in ENTRY_FIELDS:
        if field not in raw:
            raise ValueError(f"{path}: task {task!r}: missing field {field!r}")
    try:
        entry = BCEntry(**{f.name: raw[f.name] for f in dataclasses.fields(BCEntry) if f.name in raw})
    except TypeError as exc:
        raise ValueError(f"{path}: task {task!r}: {exc}") from exc
    if int(entry.num_demos) < 1 or not (math.isfinite(entry.sigma) and entry.sigma > 0):
        raise ValueError(f"{path}: task {task!r}: fields 'num_demos' (>= 1) and 'sigma' (> 0) out of range: "
                         f"{entry.num_demos}, {entry.sigma}")
    return entry


@lru_cache(maxsize=8)
def _read(path: str) -> dict[str, BCEntry]:
    from evta.envs.policies import read_schedule_tasks

    p = Path(path)
    tasks = read_schedule_tasks(p, BC_SCHEDULE_FORMAT, "BC schedule",
                                f"run `evta calibrate-bc --tasks TASK ... --out {p}`")
    return {task: _entry(p, task, raw) for task, raw in tasks.items()}


def bc_entry(task: str, path: str | Path | None = None) -> BCEntry:
    """``task``'s entry in BC schedule ``path`` (default: the packaged one)."""
    p = Path(path) if path is not None else BC_SCHEDULE_PATH
    entries = _read(str(p.resolve()))
    if task not in entries:
        raise ValueError(f"BC schedule {p}: no entry for task {task!r} (it has {', '.join(sorted(entries)) or 'none'}); "
                         f"run `evta calibrate-bc --tasks {task} --out bc_schedule.json` and pass "
                         "`--bc-schedule bc_schedule.json`")
    return entries[task]


# ---------------------------------------------------------------------- the policy
def train_policy(task: str, entry: BCEntry):
    """The task's cloned policy (:class:`evta.rl.policies.GaussianPolicy`, exploring with ``entry.sigma``)."""
    import torch

    from evta.rl.bc import BCConfig, clone_demos, collect_demos

    demos = collect_demos(task, entry.num_demos, seed=entry.demo_seed, max_steps=entry.max_steps,
                          layout_seed=entry.demo_layout_seed)
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the same weights whatever the machine's default thread count
    try:
        policy, _ = clone_demos(demos, BCConfig(epochs=entry.bc_epochs, seed=entry.demo_seed))
    finally:
        torch.set_num_threads(before)
    return policy.with_std(entry.sigma)


class BCPolicy:
    """:class:`evta.envs.policies.Policy` of a cloned policy: ``clip(μ(s) + σ·ε)``, ``ε`` seeded per episode."""

    name = POLICY_NAME

    def __init__(self, task: str, net, entry: BCEntry):
        from evta.rl.policies import EnvPolicy

        self.task, self.entry = task, entry
        self._act = EnvPolicy(net, deterministic=False, name=POLICY_NAME)

    def reset(self, seed: int) -> None:
        self._act.reset(seed)

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self._act.act(obs)

    def params(self) -> dict[str, Any]:
        return self.entry.params()

    def weights(self) -> dict[str, np.ndarray]:
        """The policy's tensors as arrays (what a collection worker is handed)."""
        net = self._act.net
        return {k: v.detach().cpu().numpy() for k, v in net.state_dict().items()}

    @classmethod
    def from_weights(cls, task: str, entry: BCEntry, config: dict[str, Any], weights: dict[str, np.ndarray]):
        import torch

        from evta.rl.policies import GaussianPolicy, PolicyConfig

        net = GaussianPolicy(PolicyConfig(**config))
        net.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in weights.items()})
        return cls(task, net, entry)

    def net_config(self) -> dict[str, Any]:
        return dataclasses.asdict(self._act.net.config)


def make_bc_policy(task: str, path: str | Path | None = None) -> BCPolicy:
    entry = bc_entry(task, path)
    return BCPolicy(task, train_policy(task, entry), entry)


# ---------------------------------------------------------------------- calibration
def stochastic_success(task: str, policy: BCPolicy, seeds: range, layout_seed: int, max_steps: int,
                       layouts: str = "mt1") -> float:
    """Success rate of ``policy`` over state-only rollouts with episode seeds ``seeds``, on MT1's layouts for
    construction seed ``layout_seed`` or (``layouts="fresh"``) a new layout drawn from each episode seed."""
    from evta.envs.metaworld import make_env
    from evta.envs.policies import rollout

    env = make_env(task, cameras=(), max_steps=max_steps, seed=layout_seed, layouts=layouts)
    try:
        return float(np.mean([rollout(env, policy, seed=s).success for s in seeds]))
    finally:
        env.close()


def calibrate_task(task: str, candidates: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20),
                   sigma: float = 0.1, episodes: int = 40, band: tuple[float, float] = (0.35, 0.65),
                   bc_epochs: int = 200, demo_seed: int = 0, demo_layout_seed: int = 1000,
                   calibration_layout_seed: int = 2000, max_steps: int | None = None, attempts: int = 6,
                   calibration_layouts: str = "mt1", log=print) -> dict[str, Any]:
    """Try ``candidates`` demo counts in order; take the first whose stochastic success over ``episodes``
    rollouts lies in ``band`` (else the one closest to the band's middle), then measure it again on as many
    fresh episode seeds: that independent measurement is what the schedule records. A fresh measurement
    above the band widens the exploration (σ × 2, which lowers success without another count: success often
    jumps between neighbouring counts), and once widened, σ is bisected geometrically between a setting
    above the band and one below it; a measurement below the band before any widening moves to the next
    larger count. Each step is measured on new seeds, at most ``attempts`` times.

    ``calibration_layouts="fresh"`` measures every rollout on its own layout (drawn from its episode seed), so
    the rate is that of the task's layout distribution rather than of one construction seed's 50 layouts
    (which can differ a lot: a collection draws its own 50)."""
    from evta.envs.policies import load_schedule

    if max_steps is None:
        entry = load_schedule().get(task)
        max_steps = int(entry["max_steps"]) if entry else 150

    def measure(n: int, sd: float, seeds: range) -> tuple[BCEntry, float]:
        entry = BCEntry(num_demos=int(n), sigma=float(sd), bc_epochs=bc_epochs, demo_seed=demo_seed,
                        demo_layout_seed=demo_layout_seed, max_steps=int(max_steps))
        return entry, stochastic_success(task, BCPolicy(task, train_policy(task, entry), entry), seeds,
                                         calibration_layout_seed, max_steps, calibration_layouts)

    tried = []
    for n in candidates:
        _, rate = measure(n, sigma, range(episodes))
        tried.append({"num_demos": int(n), "sigma": float(sigma), "success_rate": rate})
        log(f"calibrate-bc {task}: {n} demos -> stochastic success {rate:.2f}")
        if band[0] <= rate <= band[1]:
            break
    middle = sum(band) / 2
    chosen = next((t for t in tried if band[0] <= t["success_rate"] <= band[1]),
                  min(tried, key=lambda t: abs(t["success_rate"] - middle)))
    n, sd, order = chosen["num_demos"], float(sigma), list(candidates)
    low = high = None  # the exploration bracket once it has been widened: too-high success at low, too-low at high
    for attempt in range(attempts):
        entry, again = measure(n, sd, range((attempt + 1) * episodes, (attempt + 2) * episodes))
        log(f"calibrate-bc {task}: {n} demos, sigma {sd:.3g}, on fresh seeds -> {again:.2f}")
        if band[0] <= again <= band[1]:
            break
        if again > band[1]:
            low = sd
            sd = math.sqrt(low * high) if high is not None else sd * 2
        elif low is not None:  # widened too far: back between the two (geometric bisection)
            high = sd
            sd = math.sqrt(low * high)
        else:
            larger = [c for c in order if c > n]
            if not larger:
                break
            n = larger[0]
        sd = round(sd, 4)
    return {**dataclasses.asdict(entry), "success_rate": again, "in_band": bool(band[0] <= again <= band[1]),
            "episodes": episodes, "calibration_layout_seed": calibration_layout_seed,
            "calibration_layouts": calibration_layouts, "band": list(band),
            "tried": tried}


def write_schedule(entries: dict[str, dict[str, Any]], out: str | Path, start: str | Path | None = None) -> Path:
    """Merge ``entries`` into the schedule at ``start`` (or ``out`` if it exists) and write ``out``."""
    out = Path(out)
    base = Path(start) if start is not None else out
    tasks = json.loads(base.read_text())["tasks"] if base.exists() else {}
    tasks.update(entries)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"format": BC_SCHEDULE_FORMAT, "tasks": dict(sorted(tasks.items()))}, indent=1) + "\n")
    _read.cache_clear()
    return out


@dataclasses.dataclass
class BCCalibrateConfig:
    """Every option of ``evta calibrate-bc``."""

    tasks: list[str] = opt(["demo"], "MetaWorld env names, presets (smoke, demo, full) or levels", nargs="+")
    out: str = opt("bc_schedule.json", "schedule file to write (merged into if it exists)", metavar="PATH")
    schedule: str | None = opt(None, "BC schedule to start from (its other tasks are kept), e.g. the packaged one",
                                metavar="PATH")
    candidates: list[int] = opt([1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20], "demo counts to try, in order", nargs="+")
    sigma: float = opt(0.1, "exploration std of the rollouts (the RL start policy's default)")
    episodes: int = opt(40, "rollouts a candidate is measured on (and again on fresh seeds once chosen)")
    band: list[float] = opt([0.35, 0.65], "stochastic success to aim for", nargs=2)
    bc_epochs: int = opt(200, "behaviour-cloning epochs")
    demo_seed: int = opt(0, "first episode seed of the demonstrations (and the BC seed)")
    demo_layout_seed: int = opt(1000, "MT1 construction seed of the demonstrations' layouts")
    calibration_layout_seed: int = opt(2000, "MT1 construction seed of the calibration rollouts' layouts")
    calibration_layouts: str = opt("mt1", "layouts of the calibration rollouts: mt1 (the 50 of "
                                          "--calibration-layout-seed) or fresh (a new one every rollout, so the rate "
                                          "is the task's over its whole layout distribution)",
                                   choices=["mt1", "fresh"])
    max_steps: int | None = opt(None, "episode cap (default: each task's calibrated cap in the noise schedule)")
    attempts: int = opt(6, "fresh measurements after the scan (each moves the count or sigma towards the band)")


def calibrate_bc(cfg: BCCalibrateConfig, log=print) -> dict[str, dict[str, Any]]:
    """Calibrate every task of ``cfg`` and merge the entries into ``cfg.out``; returns the new entries."""
    from evta.envs.tasks import resolve_tasks

    entries = {}
    for task in resolve_tasks(list(cfg.tasks)):
        entries[task] = calibrate_task(task, tuple(cfg.candidates), cfg.sigma, cfg.episodes, tuple(cfg.band),
                                       cfg.bc_epochs, cfg.demo_seed, cfg.demo_layout_seed,
                                       cfg.calibration_layout_seed, cfg.max_steps, cfg.attempts,
                                       cfg.calibration_layouts, log=log)
    write_schedule(entries, cfg.out, cfg.schedule)
    return entries
