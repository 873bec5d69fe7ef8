"""The MetaWorld reward-quality benchmark: presets, data splits, and the steps of ``evta demo``.

One benchmark run, per seed:

1. **collect** four stores with disjoint episode seeds (``evta.data.collect``): training rollouts (mixed
   outcomes; of the noisy expert, or with ``rollouts="bc"`` of a behaviour-cloned policy, the paper's
   protocol), expert training demos (for the progress baseline only), held-out expert demos (VOC/VROC)
   and held-out rollouts of the same policy (MSE/τ_a, Brier, ECE). Each split has its own
   collection seed (:func:`split_seed`), which also seeds the env construction, so held-out episodes
   come from object/goal layouts drawn independently of the training ones; the split is recorded as
   the store's ``round`` provenance and disjointness of episode seeds is checked after collection.
2. **augment** the training rollouts with soft failure targets (``evta.training.augment``) for ``td_soft``.
3. **train** each method with the same backbone, window and budget (epochs over its training set),
   each with early stopping on a validation split of *its own training data* (``val_fraction``).
4. **evaluate** every method on the same held-out demos and rollouts (``evta.eval.evaluate``).

Every step is resumable: stores skip episodes already collected, training continues from its
checkpoint, finished models and evaluations are reused when their configuration matches.

Frames: MetaWorld is rendered and stored every ``frame_skip`` = 2 env steps (an episode that first
succeeds between two stored steps runs on to the next stored step, and caps are multiples of 2, so every
gap is 2 steps whatever the outcome), and the protocol stride is s = 2 env steps, so a window's 5 frames
are 5 consecutive stored frames spanning 8 env steps, as in the paper. Evaluation anchors are every
``every`` stored frames (default 3 = every 6 env steps; the paper's k = 5 frames is 5 env steps at
frame_skip 1).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from evta.config import (
    add_dataclass_arguments,
    dataclass_from_args,
    flat_dict,
    flat_fields,
    nested,
    opt,
    required,
    same_as,
)
from evta.data.collect import COLLECTION_VERSION, CollectConfig, collect, describe_version, outdated_episode
from evta.data.observations import DEFAULT_OBS_SET
from evta.data.store import EpisodeStore, open_store, write_atomic
from evta.envs.tasks import difficulty_of, resolve_tasks
from evta.eval import report
from evta.eval.evaluate import evaluate
from evta.eval.report import PAPER_METAWORLD, _num
from evta.models.reward_model import CONV_CHANNELS, RewardModel
from evta.parallel import run_jobs
from evta.results import write_json
from evta.training.augment import augment_store
from evta.training.config import TrainConfig
from evta.training.objectives import OBJECTIVES, get_objective
from evta.training.trainer import train

#: The training rollouts with soft failure targets (``evta.training.augment``), made from ``train_rollouts``.
SOFT_SPLIT = "train_rollouts_soft"

#: Goals for eVTA (TD) on the demo preset: (metric, comparison, threshold).
GOALS: tuple[tuple[str, str, float], ...] = (("voc", ">=", 0.90), ("vroc", ">=", 0.85), ("mse", "<=", 0.05),
                                            ("tau_a", ">=", 0.95))
#: Goals for eVTA (TD) on the policy preset (the paper's protocol; its MetaWorld row is 0.80 / 0.44 / 0.04 / 0.94),
#: and on how many of those metrics it must be ahead of each baseline (the paper's TD-vs-MC claim).
POLICY_GOALS: tuple[tuple[str, str, float], ...] = (("voc", ">=", 0.85), ("vroc", ">=", 0.80), ("mse", "<=", 0.06),
                                                   ("tau_a", ">=", 0.93))


class BenchmarkMethod(NamedTuple):
    """One method of the benchmark: a training objective (:mod:`evta.training.objectives`) on one data split."""

    result_name: str
    """Its name in results.json."""
    label: str
    """Its name in tables and plots."""
    objective: str
    """The training objective (``TrainConfig.method``)."""
    split: str
    """The split it trains on (:data:`SPLITS`, or :data:`SOFT_SPLIT`)."""
    cost: float = 0.0
    """Typical training cost (minutes of the ``demo`` main job): the costliest are handed to the training
    processes first, so that with ``--jobs 2`` the short ones fill in behind them."""
    goals: tuple[tuple[str, str, float], ...] = ()
    """``(metric, comparison, threshold)`` the report checks it against."""
    preset_goals: Mapping[str, tuple[tuple[str, str, float], ...]] | None = None
    """Goals of particular presets, in place of :attr:`goals` there."""
    ahead_of_baselines: Mapping[str, int] | None = None
    """Per preset, on at least how many of its goal metrics it must be ahead of each baseline."""
    goal_baseline: bool = False
    """Whether the goal lines compare the goal methods with it."""
    failures_option: str | None = None
    """A :class:`BenchmarkConfig` flag that adds the training rollouts' failures to its data (``include_failures``)."""

    def goals_for(self, preset: str | None) -> tuple[str, tuple[tuple[str, str, float], ...]]:
        """The preset whose goals apply (``preset`` where it has its own, else ``demo``) and those goals."""
        own = self.preset_goals or {}
        return (preset, own[preset]) if preset in own else ("demo", self.goals)


#: method id -> :class:`BenchmarkMethod`, in registration order (:func:`register_method`).
METHODS: dict[str, BenchmarkMethod] = {}


def register_method(name: str, method: BenchmarkMethod) -> BenchmarkMethod:
    """Add a method to the benchmark (its objective must be registered: :func:`evta.training.objectives.register_objective`)."""
    get_objective(method.objective, where=f"benchmark method {name!r}")
    METHODS[name] = method
    return method


# Costs: per-method wall times of the `demo` main job, docs/PERFORMANCE.md; the progress baseline must not start last.
register_method("td", BenchmarkMethod("evta", "eVTA (TD)", "td", "train_rollouts", cost=14, goals=GOALS,
                                      preset_goals={"policy": POLICY_GOALS}, ahead_of_baselines={"policy": 3}))
register_method("td_soft", BenchmarkMethod("evta_soft", "eVTA (TD) + soft targets", "td", SOFT_SPLIT, cost=10))
register_method("mc", BenchmarkMethod("mc", "MC regression", "mc", "train_rollouts", cost=4.6, goal_baseline=True))
register_method("progress", BenchmarkMethod("progress", "progress from demos", "progress", "train_demos", cost=8.5,
                                            goal_baseline=True, failures_option="progress_failures"))


def method_names() -> list[str]:
    return list(METHODS)


def uses_train_demos(methods: Sequence[str]) -> bool:
    """Whether any of ``methods`` trains on the expert training demos (only the progress baseline does)."""
    return any(METHODS[m].split == "train_demos" for m in methods)


# split -> (policy, offset of its collection seed). Offsets keep every split's seeds apart.
SPLITS: dict[str, tuple[str, int]] = {
    "train_rollouts": ("noisy", 0),
    "train_demos": ("expert", 1),
    "eval_demos": ("expert", 2),
    "eval_rollouts": ("noisy", 3),
}

#: The optional second demonstrator (``cross_demos``): episodes of the policy the training rollouts do not come
#: from (the BC policy beside noisy-expert data, the noisy expert beside BC data); VOC/VROC on its successes.
CROSS_SPLIT, CROSS_OFFSET = "eval_cross_demos", 4

#: The training settings ``evta demo`` takes (the rest are TrainConfig's defaults, and each method's own).
TRAIN_OPTIONS = ("epochs", "threads", "window", "stride", "val_fraction", "val_split", "val_metric", "lr", "ema_every", "batch_size",
                 "chunk", "anchor_every", "terminal_weight", "context", "long_windows", "shift_pixels",
                 "weight_average", "precision", "patience", "patience_steps", "min_steps", "d_model", "n_layers",
                 "conv_channels", "image_encoder", "text_encoder", "obs_set", "cache_episodes")


def _benchmark_training() -> TrainConfig:
    return TrainConfig(epochs=2, threads=2, val_fraction=0.15, cache_episodes=512)


@flat_fields
@dataclasses.dataclass
class BenchmarkConfig:
    """Every option of ``evta demo``: its fields are the command line (``--name``), sizes are per task and per
    seed, and a preset (:data:`PRESETS`) only sets fields the command line did not give."""

    preset: str = "smoke"
    tasks: list[str] = opt(["smoke"], "MetaWorld env names, presets (smoke, demo, full) or levels (easy, medium, "
                                      "hard, very_hard)")
    seeds: list[int] = opt([0], "benchmark seeds (each gets its own data, training and evaluation)",
                           aliases=["--seed"])
    episodes: int = opt(8, "training rollouts per task (of the --rollouts policy)")
    train_demos: int | None = opt(None, "expert training demos per task for the progress baseline (default: "
                                        "--episodes, the same episode budget)")
    demos: int = opt(4, "held-out expert demos per task (VOC/VROC)")
    eval_rollouts: int = opt(6, "held-out rollouts per task (of the --rollouts policy; MSE, tau_a, Brier, ECE)")
    rollouts: str = opt("noisy", "the policy of the training and held-out rollouts: noisy (the calibrated noisy "
                                 "expert) or bc (a policy behaviour-cloned from a few expert demos, so that the "
                                 "evaluation demos come from another demonstrator than the training data)",
                        choices=["noisy", "bc"])
    bc_schedule: str | None = same_as(CollectConfig, "bc_schedule")
    cross_demos: int = opt(0, "episodes per task of a second demonstrator, the policy the training rollouts do not "
                              "come from (bc beside noisy-expert rollouts, noisy beside bc ones): VOC/VROC on its "
                              "successes are reported as voc_cross/vroc_cross (0: none)")
    methods: list[str] = opt(list(METHODS), "td (eVTA), td_soft (eVTA + soft targets), mc (MC regression), "
                                            "progress (from demos)", choices=method_names)
    workers: int = opt(2, "collection worker processes")
    jobs: int = opt(2, "methods trained at once, each in its own process with threads // jobs torch threads")
    size: int = opt(64, "image height and width")
    cameras: list[str] = opt(["corner", "gripperPOV"], "cameras to render")
    frame_skip: int = opt(2, "store every k-th env step (the stride must be a multiple)")
    layouts: str = same_as(CollectConfig, "layouts")
    every: int = opt(3, "evaluation anchor spacing in stored frames (3 = 6 env steps)")
    progress_failures: bool = opt(False, "progress baseline: also train on noisy-rollout failures with label 0")
    schedule: str | None = opt(None, "noise schedule JSON from `evta calibrate` (default: the one packaged "
                                     "with evta)")
    progress_bar: bool = True
    train: TrainConfig = nested(_benchmark_training, only=TRAIN_OPTIONS)
    """The training settings every method shares (the CLI sets :data:`TRAIN_OPTIONS`); :func:`train_config`
    adds each method's objective, seed and output directory."""

    def __post_init__(self) -> None:
        self.tasks = resolve_tasks(list(self.tasks))
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown method(s) {unknown}: choose from {list(METHODS)}")
        if not self.methods:
            raise ValueError("no methods given")
        if not self.seeds:
            raise ValueError("no seeds given")
        for name in ("episodes", "demos", "eval_rollouts", "workers", "jobs", "frame_skip", "every"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.train_demos is not None and self.train_demos < 1:
            raise ValueError(f"--train-demos must be >= 1, got {self.train_demos}")
        if self.epochs < 1:
            raise ValueError(f"--epochs must be >= 1, got {self.epochs}")
        if self.stride % self.frame_skip:
            raise ValueError(f"--stride {self.stride} must be a multiple of --frame-skip {self.frame_skip}")

    @property
    def n_train_demos(self) -> int:
        return self.train_demos if self.train_demos is not None else self.episodes

    def needed_splits(self) -> list[str]:
        """The splits this run collects: the expert training demos only when a method trains on them."""
        splits = [split for split in SPLITS if split != "train_demos" or uses_train_demos(self.methods)]
        return splits + ([CROSS_SPLIT] if self.cross_demos else [])

    def split_sizes(self) -> dict[str, int]:
        return {"train_rollouts": self.episodes, "train_demos": self.n_train_demos, "eval_demos": self.demos,
                "eval_rollouts": self.eval_rollouts, CROSS_SPLIT: self.cross_demos}

    @property
    def cross_policy(self) -> str:
        """The second demonstrator: the policy the training rollouts do not come from."""
        return "bc" if self.rollouts == "noisy" else "noisy"

    def to_dict(self) -> dict[str, Any]:
        """Flat, the training settings beside the rest (the layout benchmark.json has always had)."""
        return flat_dict(self)


#: Preset sizes (everything is overridable on the command line).
PRESETS: dict[str, dict[str, Any]] = {
    # one task, seconds of training: exercises every step end to end (tests use smaller overrides)
    "smoke": dict(tasks=["smoke"], seeds=[0], episodes=8, demos=4, eval_rollouts=6, epochs=2, d_model=64),
    # the main job: 6 tasks across the 4 difficulty levels; anchors every 16 env steps plus the terminal frame,
    # x_t+ read whole, patience 5 with at most 45 epochs, the TD target updated every K = 4 steps (the paper's
    # 16 does not converge within this budget); all chosen on the validation splits of the training rollouts:
    # docs/DESIGN-NOTES.md, "Training anchors", "The target update interval" and "Validation and early stopping"
    "demo": dict(tasks=["demo"], seeds=[0], episodes=40, demos=30, eval_rollouts=20, epochs=45, patience=5,
                 ema_every=4),
    # the paper's protocol: trained on a behaviour-cloned policy's own rollouts (35-65 % success per task, the BC
    # schedule), VOC/VROC on the scripted experts' demos (another demonstrator), MSE/tau_a on 40 held-out BC
    # rollouts a task on held-out layouts, 5 seeds; TD trained to its propagation floor with patience in steps
    "policy": dict(tasks=["demo"], seeds=[0, 1, 2, 3, 4], episodes=40, demos=30, eval_rollouts=40, epochs=45,
                   patience=0, patience_steps=500, min_steps=-1, weight_average=0.995, ema_every=4, rollouts="bc"),
    # hours, in the background: 11 tasks (>= 2 per level), 3 seeds
    "full": dict(tasks=["full"], seeds=[0, 1, 2], episodes=100, demos=50, eval_rollouts=40, epochs=45, patience=5,
                 ema_every=4),
}


def preset_config(name: str, **overrides: Any) -> BenchmarkConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: choose from {list(PRESETS)}")
    values = {**PRESETS[name], **{k: v for k, v in overrides.items() if v is not None}}
    return BenchmarkConfig(preset=name, **values)


def split_seed(seed: int, split: str) -> int:
    """The collection seed of one split of one benchmark seed (distinct for every (seed, split))."""
    return 10 * int(seed) + (SPLITS[split][1] if split in SPLITS else CROSS_OFFSET)


# ---------------------------------------------------------------------------------------------- timing
class Timings:
    """Wall seconds per step in ``DIR/timings.json``; a step skipped on resume keeps its earlier time."""

    def __init__(self, path: Path):
        self.path = path
        self.data: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}

    def record(self, key: str, seconds: float) -> None:
        # merge with what is on disk: several `evta demo --methods ...` processes may share one DIR
        if self.path.exists():
            self.data = {**self.data, **json.loads(self.path.read_text())}
        self.data[key] = round(float(seconds), 2)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_json(self.path, self.data, sort_keys=True)


def _log(message: str) -> None:
    print(f"[evta demo {time.strftime('%H:%M:%S')}] {message}", flush=True)


# ---------------------------------------------------------------------------------------------- collect
def collect_splits(cfg: BenchmarkConfig, seed: int, data_dir: Path, timings: Timings) -> dict[str, Path]:
    """Collect (or resume) every split of one seed; refuses data collected under older rules."""

    for split in (*SPLITS, CROSS_SPLIT):  # all of them before collecting any: a run must not mix old and new data
        path = data_dir / split
        if not (path / "evta-store.json").exists():
            continue
        outdated = outdated_episode(EpisodeStore(path))
        if outdated is not None:
            record, version = outdated
            raise RuntimeError(
                f"{data_dir}: the store {path} predates this evta's collection rules (episode {record['id']} has "
                f"{describe_version(version)}, this evta collects version {COLLECTION_VERSION}: successes run on to "
                "the next stored frame, observations carry proprio). Its data, and the models trained on it, are "
                "not comparable with new runs: use a new --out, or delete this output directory and rerun")

    paths = {}
    for split in cfg.needed_splits():
        policy, offset = SPLITS.get(split, (cfg.cross_policy, CROSS_OFFSET))
        if split in SPLITS and policy == "noisy":
            policy = cfg.rollouts  # rollouts of the chosen policy, demos of the expert
        path = data_dir / split
        paths[split] = path
        n = cfg.split_sizes()[split]
        start = time.perf_counter()
        before = len(EpisodeStore(path)) if (path / "evta-store.json").exists() else 0
        store = collect(path, cfg.tasks, policy=policy, episodes_per_task=n, seed=split_seed(seed, split),
                        workers=cfg.workers, frame_skip=cfg.frame_skip, cameras=cfg.cameras, size=cfg.size,
                        round=offset, progress=cfg.progress_bar, schedule=cfg.schedule, layouts=cfg.layouts,
                        bc_schedule=cfg.bc_schedule)
        elapsed = time.perf_counter() - start
        if len(store) > before:  # a resumed, already complete store keeps its earlier time
            timings.record(f"seed{seed}/collect/{split}", elapsed)
        _log(f"seed {seed}: {split}: {len(store)} episodes ({elapsed:.0f} s)")
    check_disjoint(paths)
    return paths


def check_disjoint(paths: Mapping[str, Path]) -> None:
    """Raise if two splits share an episode seed for the same task (held-out data must be held out)."""

    seen: dict[tuple[str, int], str] = {}
    for split, path in paths.items():
        for r in open_store(path).records:
            key = (str(r["provenance"].get("task")), int(r["provenance"].get("seed")))
            if key in seen and seen[key] != split:
                raise RuntimeError(f"{path}: episode {r['id']} (task {key[0]}, seed {key[1]}) is also in split "
                                   f"{seen[key]!r}: held-out and training data must not share episodes")
            seen[key] = split


def data_balance(paths: Mapping[str, Path], tasks: Sequence[str]) -> dict[str, dict[str, dict[str, int]]]:
    """``{split: {task: {episodes, successes, frames, steps}}}`` from the store indexes."""

    out: dict[str, dict[str, dict[str, int]]] = {}
    for split, path in paths.items():
        rows = {t: {"episodes": 0, "successes": 0, "frames": 0} for t in tasks}
        for r in open_store(path).records:
            task = str(r["provenance"].get("task"))
            if task not in rows:
                continue
            rows[task]["episodes"] += 1
            rows[task]["successes"] += int(bool(r["success"]))
            rows[task]["frames"] += int(r["num_frames"])
        out[split] = rows
    return out


def augment_split(src: Path, dst: Path, obs_set: str = DEFAULT_OBS_SET) -> bool:
    """Soft targets for the training rollouts, embedded from ``obs_set``'s keys; recomputed when the source
    store has grown or the set changed. True if it ran."""

    report_path = dst / "augment-report.json"
    n = len(open_store(src))
    if report_path.exists():
        report = json.loads(report_path.read_text())
        same_set = report.get("options", {}).get("obs_set", "privileged") == obs_set  # unrecorded: every key
        if same_set and len(report.get("assignments", [])) == n and len(open_store(dst)) == n:
            return False
        # derived data inside the benchmark's own directory: rebuild it for the grown source
        shutil.rmtree(dst)
    augment_store(src, dst, encoder="pixels", obs_set=obs_set)
    return True


# ---------------------------------------------------------------------------------------------- train
def train_config(cfg: BenchmarkConfig, method: str, seed: int, out_dir: Path) -> TrainConfig:
    """``cfg.train`` for one method: its objective, seed and output directory; the settings only other
    objectives read (:attr:`Objective.options`, e.g. TD's ``ema_every`` for MC) are left at their defaults."""
    spec = METHODS[method]
    objective = get_objective(spec.objective)
    defaults = TrainConfig()
    values = {name: getattr(defaults, name) for other in OBJECTIVES.values() if other is not objective
              for name in other.options if name not in objective.options}
    values.update(method=spec.objective, seed=seed, progress_bar=cfg.progress_bar, out_dir=str(out_dir),
                  include_failures=bool(spec.failures_option and getattr(cfg, spec.failures_option)))
    if not objective.reports_outcome:  # no outcome to score a terminal error on: its own validation score
        values["val_metric"] = defaults.val_metric
    return dataclasses.replace(cfg.train, **values)


def training_data(cfg: BenchmarkConfig, method: str, paths: Mapping[str, Path]):
    spec = METHODS[method]
    split = spec.split
    store = open_store(paths[split])
    if spec.failures_option and getattr(cfg, spec.failures_option):
        rollouts = open_store(paths["train_rollouts"])
        failures = [rollouts[i] for i, r in enumerate(rollouts.records) if not r["success"]]
        return [*store, *failures], f"{split} + {len(failures)} noisy-rollout failures"
    return store, split


def train_method(cfg: BenchmarkConfig, method: str, seed: int, paths: Mapping[str, Path], run_dir: Path,
                 timings: Timings):
    """Train (or resume, or reload) one method; returns the model (best validation epoch)."""

    out = run_dir / method
    tcfg = train_config(cfg, method, seed, out)
    data, described = training_data(cfg, method, paths)
    fingerprint = {"data": described, "episodes": len(data)}
    marker = out / "data.json"
    if marker.exists() and json.loads(marker.read_text()) != fingerprint:
        raise RuntimeError(f"{marker}: this run was trained on {json.loads(marker.read_text())}, but the "
                           f"training data is now {fingerprint}; delete {out} (or use another --out) to retrain")
    log_path = out / "train_log.json"
    # a finished run is reused when it is what this config would train; otherwise train() resumes from the
    # run's checkpoint where it can (a larger --epochs continues a run that reached its cap), refuses where not
    finished = log_path.exists() and (out / "model" / "model.safetensors").exists()
    if finished and tcfg.reproduces(json.loads(log_path.read_text())):
        return RewardModel.from_pretrained(out / "model")
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(fingerprint) + "\n")
    _log(f"seed {seed}: training {method} on {described} ({len(data)} episodes)")
    start = time.perf_counter()
    model = train(data, tcfg)
    timings.record(f"seed{seed}/train/{method}", time.perf_counter() - start)
    return model


class _Recorded:
    """Stands in for :class:`Timings` in a training process; the parent records what it kept."""

    def __init__(self) -> None:
        self.data: dict[str, float] = {}

    def record(self, key: str, seconds: float) -> None:
        self.data[key] = seconds


def _train_job(job: tuple[BenchmarkConfig, str, int, dict[str, str], str]) -> dict[str, float]:
    cfg, method, seed, paths, run_dir = job
    recorded = _Recorded()
    train_method(cfg, method, seed, {k: Path(v) for k, v in paths.items()}, Path(run_dir), recorded)
    return recorded.data


def training_order(methods: Sequence[str]) -> list[str]:
    """The order methods are handed to the training processes: the longest-running first
    (:attr:`BenchmarkMethod.cost`), so that with ``--jobs 2`` the short ones fill in behind them instead of one
    long run starting last."""
    return sorted(methods, key=lambda m: -METHODS[m].cost)


def train_in_parallel(cfg: BenchmarkConfig, seed: int, paths: Mapping[str, Path], run_dir: Path,
                      timings: Timings) -> None:
    """Train every method of one seed, ``cfg.jobs`` at a time in spawned processes (the models are then
    reloaded from their run directories), longest-running first (``training_order``). Each process gets
    ``cfg.threads // cfg.jobs`` torch threads."""
    values = dataclasses.replace(cfg, threads=max(1, cfg.threads // cfg.jobs), jobs=1)
    jobs = [(values, method, seed, {k: str(v) for k, v in paths.items()}, str(run_dir))
            for method in training_order(cfg.methods)]
    for recorded in run_jobs(_train_job, jobs, cfg.jobs, what=f"training seed {seed} into {run_dir}",
                             describe=lambda job: f"method {job[1]}"):
        for key, seconds in recorded.items():
            timings.record(key, seconds)


# ---------------------------------------------------------------------------------------------- evaluate
def evaluate_method(cfg: BenchmarkConfig, method: str, seed: int, model, paths: Mapping[str, Path],
                    run_dir: Path, timings: Timings) -> dict[str, Any]:

    path = run_dir / method / "eval.json"
    # version 3: the results count each task's distinct demo and rollout layouts
    key = {"version": 3, "every": cfg.every, "train_log_mtime": _mtime(run_dir / method / "train_log.json"),
           "demos": len(open_store(paths["eval_demos"])), "rollouts": len(open_store(paths["eval_rollouts"]))}
    if CROSS_SPLIT in paths:
        key["cross_demos"] = len(open_store(paths[CROSS_SPLIT]))
    if path.exists():
        cached = json.loads(path.read_text())
        if cached.get("key") == key:
            return cached["results"]
    start = time.perf_counter()
    suites = {t: difficulty_of(t) for t in cfg.tasks}
    results = evaluate(model, open_store(paths["eval_demos"]), open_store(paths["eval_rollouts"]),
                       every=cfg.every, suites=suites)
    if CROSS_SPLIT in paths:  # the second demonstrator's successes: VOC/VROC only, as columns of their own
        cross = evaluate(model, open_store(paths[CROSS_SPLIT]), [], every=cfg.every, suites=suites)
        for level, names in (("tasks", cross["tasks"]), ("suites", cross["suites"])):
            for name in names:
                if name in results[level]:
                    results[level][name].update(voc_cross=cross[level][name]["voc"],
                                                vroc_cross=cross[level][name]["vroc"],
                                                n_cross_demos=cross[level][name]["n_demos"])
        results["average"].update(voc_cross=cross["average"]["voc"], vroc_cross=cross["average"]["vroc"],
                                  n_cross_demos=cross["average"]["n_demos"])
    timings.record(f"seed{seed}/eval/{method}", time.perf_counter() - start)
    results = report.jsonable(results)
    path.write_text(json.dumps({"key": key, "results": results}, allow_nan=False) + "\n")
    return results


def _mtime(path: Path) -> float | None:
    return path.stat().st_mtime if path.exists() else None


# ---------------------------------------------------------------------------------------------- run
def run_benchmark(cfg: BenchmarkConfig, out: str | os.PathLike, command: str = "") -> dict[str, Any]:
    """Every step for every seed; writes ``results.json``, ``benchmark.json``, ``REPORT.md`` and plots."""

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    timings = Timings(out / "timings.json")
    wall = time.perf_counter()
    per_seed: dict[int, dict[str, Any]] = {}
    balance: dict[int, Any] = {}
    selected: dict[int, dict[str, Any]] = {}
    for seed in cfg.seeds:
        data_dir = out / "data" / f"seed{seed}"
        run_dir = out / "runs" / f"seed{seed}"
        paths = collect_splits(cfg, seed, data_dir, timings)
        if any(METHODS[m].split == SOFT_SPLIT for m in cfg.methods):
            start = time.perf_counter()
            if augment_split(paths["train_rollouts"], data_dir / SOFT_SPLIT, cfg.obs_set):
                timings.record(f"seed{seed}/augment", time.perf_counter() - start)
            paths[SOFT_SPLIT] = data_dir / SOFT_SPLIT
        balance[seed] = data_balance({k: v for k, v in paths.items() if k in SPLITS}, cfg.tasks)
        per_seed[seed], selected[seed] = {}, {}
        if cfg.jobs > 1 and len(cfg.methods) > 1:
            train_in_parallel(cfg, seed, paths, run_dir, timings)
        for method in cfg.methods:
            model = train_method(cfg, method, seed, paths, run_dir, timings)
            log = model.training_log if model.training_log is not None else \
                json.loads((run_dir / method / "train_log.json").read_text())  # a model reloaded from its run
            selected[seed][method] = {"best_epoch": log.get("best_epoch"), "best_val_score": log.get("best_score"),
                                      "train_episodes": log.get("train_episodes"),
                                      "val_episodes": log.get("val_episodes"), "history": log.get("history")}
            results = evaluate_method(cfg, method, seed, model, paths, run_dir, timings)
            per_seed[seed][METHODS[method].result_name] = results
            avg = results["average"]
            _log(f"seed {seed}: {method}: " + " ".join(
                f"{k}={report.format_value(avg.get(k), digits=3)}" for k in ("voc", "vroc", "mse", "tau_a")))
            del model
    results_by_method = combine_seeds(per_seed, cfg)
    report.write_json(out / "results.json", results_by_method)
    for seed, res in per_seed.items():
        report.write_json(out / "runs" / f"seed{seed}" / "results.json", res)
    info = {"config": cfg.to_dict(), "command": command, "balance": {str(s): b for s, b in balance.items()},
            "selection": {str(s): v for s, v in selected.items()},
            "split_seeds": {str(s): {k: split_seed(s, k) for k in SPLITS} for s in cfg.seeds},
            "difficulty": {t: difficulty_of(t) for t in cfg.tasks}, "timings": timings.data,
            "last_wall_s": round(time.perf_counter() - wall, 1), "cpu_count": os.cpu_count(),
            "load_average": [round(x, 2) for x in os.getloadavg()]}
    (out / "benchmark.json").write_text(json.dumps(report.jsonable(info), indent=1) + "\n")
    write_report(out)
    return results_by_method


def combine_seeds(per_seed: Mapping[int, Mapping[str, Any]], cfg: BenchmarkConfig) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for method in cfg.methods:
        name = METHODS[method].result_name
        runs = [per_seed[s][name] for s in cfg.seeds if name in per_seed.get(s, {})]
        res = report.aggregate_seeds(runs) if len(runs) > 1 else dict(runs[0], n_seeds=1)
        res["seeds"] = list(cfg.seeds)
        out[name] = res
    return out


# ---------------------------------------------------------------------------------------------- report
def wall_sentence(info: Mapping[str, Any], cfg: Mapping[str, Any]) -> str:
    """How long the last invocation took end to end, and on how loaded a machine."""
    parts = []
    if info.get("last_wall_s") is not None:
        parts.append(f"The last invocation of the command ran {info['last_wall_s'] / 60:.1f} min end to end (steps "
                     "reused from an earlier invocation cost nothing there)")
    if info.get("load_average"):
        one, five, fifteen = info["load_average"]
        parts.append(f"load average {one:.1f} / {five:.1f} / {fifteen:.1f} (1 / 5 / 15 min) at its end on "
                     f"{info.get('cpu_count')} cores")
    text = "; ".join(parts) + "." if parts else ""
    if cfg.get("jobs", 1) > 1:
        text += (f" With --jobs {cfg['jobs']}, {cfg['jobs']} methods train at once in separate processes, so their "
                 "training times overlap.")
    return text.strip()


def label_of(name: str) -> str:
    for method in METHODS.values():
        if method.result_name == name:
            return method.label
    return name


def goal_methods() -> list[BenchmarkMethod]:
    """The methods with goals (:attr:`BenchmarkMethod.goals`): eVTA (TD)."""
    return [m for m in METHODS.values() if m.goals]


def goal_lines(results_by_method: Mapping[str, Any], preset: str | None = None) -> list[str]:
    """The goals of each method that has them (eVTA (TD)) for ``preset`` (:meth:`BenchmarkMethod.goals_for`),
    checked against the measured averages and compared with the baselines (:attr:`BenchmarkMethod.goal_baseline`),
    with the count of metrics on which it is ahead of each and, where the preset sets one, that count's goal."""
    lines = []
    for method in goal_methods():
        lines += _goal_lines_of(method, results_by_method, preset)
    return lines


def _goal_lines_of(method: BenchmarkMethod, results_by_method: Mapping[str, Any], preset: str | None) -> list[str]:
    measured = results_by_method.get(method.result_name)
    if measured is None:
        return [f"{method.label} was not run: no goal check."]
    baselines = [m.result_name for m in METHODS.values() if m.goal_baseline and m.result_name in results_by_method]
    _, goals = method.goals_for(preset)
    lines, ahead = [], dict.fromkeys(baselines, 0)
    for key, op, threshold in goals:
        value = _num(measured["average"].get(key))
        met = (value >= threshold) if op == ">=" else (value <= threshold)
        beats = []
        for other in baselines:
            o = _num(results_by_method[other]["average"].get(key))
            better = value > o if op == ">=" else value < o
            ahead[other] += bool(better)
            beats.append(f"{'beats' if better else 'does not beat'} {label_of(other)} ({o:.3f})")
        status = "met" if met else "MISSED"
        lines.append(f"- {key}: {value:.3f} (goal {op} {threshold}) — {status}" + (f"; {', '.join(beats)}"
                                                                                 if beats else ""))
    need = (method.ahead_of_baselines or {}).get(preset)
    for other, count in ahead.items():
        goal = "" if need is None else f" (goal >= {need}) — {'met' if count >= need else 'MISSED'}"
        lines.append(f"- ahead of {label_of(other)} on {count} of {len(goals)} metrics{goal}")
    return lines


def balance_markdown(info: Mapping[str, Any]) -> str:
    lines = ["| seed | task | level | training rollouts: successes / episodes | frames | training demos | "
             "held-out demos | held-out rollouts: successes / episodes |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for seed, splits in info["balance"].items():
        for task in info["config"]["tasks"]:
            tr = splits["train_rollouts"][task]
            share = tr["successes"] / tr["episodes"] if tr["episodes"] else math.nan
            lines.append(f"| {seed} | {task} | {info['difficulty'][task]} | {tr['successes']} / {tr['episodes']} "
                         f"({share:.0%}) | {tr['frames']} | "
                         + (f"{splits['train_demos'][task]['episodes']} ({splits['train_demos'][task]['frames']} "
                            "frames)" if "train_demos" in splits else "— (not collected)")
                         + " | "
                         f"{splits['eval_demos'][task]['successes']} / {splits['eval_demos'][task]['episodes']} | "
                         f"{splits['eval_rollouts'][task]['successes']} / "
                         f"{splits['eval_rollouts'][task]['episodes']} |")
    return "\n".join(lines) + "\n"


def selection_markdown(info: Mapping[str, Any]) -> str:
    max_epochs = info.get("config", {}).get("epochs")
    lines = ["| seed | method | trained on (episodes) | validation episodes | epochs run | optimizer steps | "
             "selected epoch | validation score | stopped by |", "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for seed, methods in info["selection"].items():
        for method, sel in methods.items():
            score = sel.get("best_val_score")
            history = sel.get("history") or []
            epochs = len(history)
            steps = history[-1].get("step") if history else None
            best = sel.get("best_epoch")
            if not history or best is None:
                stopped = "n/a"
            elif max_epochs is not None and epochs < max_epochs:
                stopped = "patience"
            else:
                stopped = "epoch cap" + (" (best epoch = last: not converged)" if best == history[-1]["epoch"] else "")
            lines.append(f"| {seed} | {label_of(METHODS[method].result_name)} | {sel.get('train_episodes')} | "
                         f"{sel.get('val_episodes')} | {epochs} | {steps if steps is not None else 'n/a'} | "
                         f"{'n/a' if best is None else best + 1} | {'n/a' if score is None else f'{score:.4f}'} | "
                         f"{stopped} |")
    return "\n".join(lines) + "\n"


def plot_methods(results_by_method: Mapping[str, Any], path: Path) -> Path:
    """Bars of each method's average VOC, VROC, τ_a and 1 − MSE (std over seeds as error bars)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keys = [("voc", "VOC"), ("vroc", "VROC"), ("tau_a", "τ_a"), ("mse", "1 − MSE")]
    fig = Figure(figsize=(7.5, 3.6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    names = list(results_by_method)
    width = 0.8 / (len(names) + 1)
    x = np.arange(len(keys))
    for j, name in enumerate(names):
        res = results_by_method[name]
        vals = [_num(res["average"].get(k)) for k, _ in keys]
        stds = [_num(res.get("std", {}).get("average", {}).get(k)) for k, _ in keys]
        vals[3] = 1.0 - vals[3]
        spread = None if all(math.isnan(s) for s in stds) else [0 if math.isnan(s) else s for s in stds]
        ax.bar(x + j * width, vals, width, yerr=spread, capsize=2, label=label_of(name))
    paper = [PAPER_METAWORLD["voc"], PAPER_METAWORLD["vroc"], PAPER_METAWORLD["tau_a"], 1 - PAPER_METAWORLD["mse"]]
    ax.bar(x + len(names) * width, paper, width, color="lightgrey", hatch="//", edgecolor="grey",
           label="paper eVTA₀ (other tasks/backbone)")
    ax.set_xticks(x + width * len(names) / 2, [lab for _, lab in keys])
    ax.set_ylim(min(0.0, np.nanmin([_num(results_by_method[n]["average"].get(k)) for n in names
                                    for k in ("voc", "vroc", "tau_a")] + [0.0])), 1.05)
    ax.axhline(0, color="black", lw=0.6)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right", framealpha=0.85)
    ax.set_title("reward quality, average over tasks (higher is better)", fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


def write_report(out: str | os.PathLike) -> Path:
    """``REPORT.md`` and ``plots/*.png`` from ``results.json`` and ``benchmark.json`` in ``out``."""

    out = Path(out)
    results_by_method = report.load_results(out / "results.json")
    info = json.loads((out / "benchmark.json").read_text())
    plots_dir = out / "plots"
    for name, res in results_by_method.items():  # file names by result id, titles by label
        report.plot_rollout_curves(res, plots_dir / f"rollouts_{name}.png", label_of(name))
        report.plot_demo_curves(res, plots_dir / f"demos_{name}.png", label_of(name))
    report.plot_reliability({label_of(n): r for n, r in results_by_method.items()}, plots_dir / "reliability.png")
    plot_methods(results_by_method, plots_dir / "methods.png")
    text = report_markdown(results_by_method, info, image_dir="plots")
    (out / "REPORT.md").write_text(text)
    return out / "REPORT.md"


def report_markdown(results_by_method: Mapping[str, Any], info: Mapping[str, Any], image_dir: str = "plots",
                    heading: str = "#", compact: bool = False) -> str:
    """The report. ``compact``: only the setup, the average table, the goal check and the MSE split."""

    cfg = info["config"]
    labelled = {label_of(n): r for n, r in results_by_method.items()}
    seeds = cfg["seeds"]
    h2 = heading + "#"
    rollout_kind = "behaviour-cloned-policy" if cfg.get("rollouts") == "bc" else "noisy-expert"
    # the second demonstrator's columns, where this run measured them
    cross = report.CROSS_KEYS if any("voc_cross" in r.get("average", {}) for r in results_by_method.values()) else ()
    parts = [
        f"{heading} MetaWorld reward-quality benchmark — preset `{cfg['preset']}`\n",
        f"Command: `{info.get('command') or 'evta demo'}`\n",
        _data_paragraph(info, cfg, rollout_kind),
        _backbone_paragraph(cfg),
        _timings_paragraph(info, cfg, seeds),
        f"{h2} Average over tasks\n",
        report.method_comparison_markdown(labelled, metrics=("voc", "vroc", "mse", "tau_a", "brier", "ece", *cross)),
        "Seeds: " + (f"mean ± sample std over {len(seeds)} seeds." if len(seeds) > 1 else "one seed (no spread)."),
        "",
        f"{h2} Goals for {', '.join(m.label for m in goal_methods())} (set for the "
        f"`{goal_methods()[0].goals_for(cfg['preset'])[0] if goal_methods() else 'demo'}` preset)\n",
        "\n".join(goal_lines(results_by_method, cfg["preset"])) + "\n",
        f"{h2} Where the terminal MSE comes from\n",
        report.terminal_breakdown_markdown(labelled)
        or "Not in these results (written before the split existed).\n",
    ]
    if compact:
        return "\n".join(parts).rstrip()
    parts += [
        f"{h2} Per difficulty level and per task\n",
        report.results_table_markdown(labelled, metrics=(*report.METRIC_KEYS, *cross)),
        f"{h2} Data: success balance per task\n",
        balance_markdown(info),
        f"{h2} Model selection (early stopping on training data)\n",
        selection_markdown(info),
        f"{h2} Plots\n",
        f"![methods]({image_dir}/methods.png)\n",
        f"![reliability]({image_dir}/reliability.png)\n",
    ]
    for name in results_by_method:
        parts.append(f"![{label_of(name)} rollouts]({image_dir}/rollouts_{name}.png)\n")
        parts.append(f"![{label_of(name)} demos]({image_dir}/demos_{name}.png)\n")
    same = "behaviour-cloned policy" if cfg.get("rollouts") == "bc" else "calibrated noisy experts"
    other = ("the noisy experts' successes" if cfg.get("rollouts") == "bc" else
             "a behaviour-cloned policy's successes")
    parts.append(f"{h2} Notes\n\n" + report.PAPER_NOTE + f" Here the held-out rollouts come from the same {same} "
                 "as the training rollouts (on independently drawn layouts and seeds), the demonstrations from "
                 "MetaWorld's scripted experts"
                 + (f", and the 'other demonstrator' columns from {other}, a policy the training data did not "
                    "come from" if cross else "")
                 + ". Episodes end at the first success. MSE and τ_a compare the terminal p̂ with the hard "
                 "outcome.\n")
    return "\n".join(parts)


def _data_paragraph(info: Mapping[str, Any], cfg: Mapping[str, Any], rollout_kind: str) -> str:
    """The report's tasks, seeds, splits, observations and protocol."""
    seeds = cfg["seeds"]
    return (
        f"Tasks ({len(cfg['tasks'])}): " + ", ".join(f"{t} ({info['difficulty'][t]})" for t in cfg["tasks"])
        + f". Seeds: {seeds}. Per task and seed: {cfg['episodes']} {rollout_kind} training rollouts, "
        + (f"{cfg['train_demos'] or cfg['episodes']} expert training demos (progress baseline only), "
           if uses_train_demos(cfg["methods"]) else "")
        + f"{cfg['demos']} held-out expert demos, {cfg['eval_rollouts']} held-out {rollout_kind} rollouts; "
        + ("a new object/goal layout every episode. " if cfg.get("layouts") == "fresh" else
           "object/goal layouts drawn from MetaWorld's 50 per split and seed. ")
        + f"Stored observations: cameras {', '.join(cfg['cameras'])} at {cfg['size']}×{cfg['size']}, the hand "
        f"position and gripper (`proprio`) and the 39-d simulator state, every {cfg['frame_skip']} env steps; "
        f"the models read `{cfg.get('obs_set', 'privileged')}`"
        f"{' (cameras + proprio, no object poses)' if cfg.get('obs_set') == 'cameras+proprio' else ''}; window w={cfg['window']}, stride s={cfg['stride']} env "
        f"steps; evaluation anchors every {cfg['every']} stored frames "
        f"(= {cfg['every'] * cfg['frame_skip']} env steps).\n")


def _backbone_paragraph(cfg: Mapping[str, Any]) -> str:
    """The report's backbone and training settings, shared by every method."""
    return (
        f"Backbone (all methods): small conv encoder (channels "
        f"{'-'.join(str(c) for c in cfg.get('conv_channels') or CONV_CHANNELS)}) + {cfg['n_layers']}-layer temporal "
        "transformer, "
        f"d={cfg['d_model']}, {cfg['text_encoder']} task text, temporal context `{cfg.get('context', 'window')}`; "
        + (f"up to {cfg['epochs']} epochs with patience {cfg['patience']}" if cfg.get("patience")
           else f"{cfg['epochs']} epochs")
        + (f", anchors every {cfg['anchor_every']} env steps plus the terminal frame" if cfg.get("anchor_every")
           else f", every stored frame an anchor (chunks of {cfg['chunk']})")
        + (f", terminal tuples weighted {cfg['terminal_weight']}" if cfg.get("terminal_weight", 1.0) != 1.0 else "")
        + (f", {cfg['long_windows']:.0%} of chunks on w+1-frame windows" if cfg.get("long_windows") else "")
        + (f", images randomly shifted by up to {cfg['shift_pixels']} px" if cfg.get("shift_pixels") else "")
        + (f", weights averaged (EMA, decay {cfg['weight_average']}) for validation and the returned model"
           if cfg.get("weight_average") else "")
        + f", batch {cfg['batch_size']}, lr {cfg['lr']}, TD target update every K={cfg.get('ema_every', 16)} steps; "
        f"each method keeps the epoch with the best score on a {cfg['val_fraction']:.0%} "
        + ("validation split of whole layouts of its own training episodes (none of them trained on; "
           if cfg.get("val_split", "episode") == "layout" else "validation split of its own training episodes (")
        + "Brier score for TD/MC, time-label MSE for progress) — "
        "never the evaluation data.\n")


def _timings_paragraph(info: Mapping[str, Any], cfg: Mapping[str, Any], seeds: Sequence[Any]) -> str:
    """The report's step wall times and the last invocation's."""
    timings = info.get("timings", {})
    total = sum(v for v in timings.values() if isinstance(v, (int, float)))
    return (
        f"Step wall times (timings.json) sum to {total / 60:.1f} min: " + ", ".join(
            f"{k.split('/', 1)[1] if len(seeds) == 1 else k} {v / 60:.1f}" for k, v in sorted(timings.items()) if isinstance(v, (int, float)))
        + " min. " + wall_sentence(info, cfg) + "\n")


# ---------------------------------------------------------------------------------------------- docs
def update_results_doc(doc: str | os.PathLike, name: str, run_dir: str | os.PathLike,
                       image_dir: str | os.PathLike, plots: Sequence[str] = ("methods", "reliability", "rollouts_evta",
                                                                                "demos_evta", "rollouts_mc",
                                                                                "demos_progress"),
                       compact: bool = False) -> Path:
    """Replace the block between ``<!-- measured:NAME:start -->`` and ``<!-- measured:NAME:end -->`` in
    ``doc`` with the tables of ``run_dir`` (from its results.json / benchmark.json, nothing typed by hand)
    and copy the named plots to ``image_dir`` as ``NAME_<plot>.png``. Prose outside the block is kept.
    ``compact``: only the setup, the average table, the goal check and the MSE split (no per-task tables,
    no plots)."""

    doc, run_dir, image_dir = Path(doc), Path(run_dir), Path(image_dir)
    results_by_method = report.load_results(run_dir / "results.json")
    info = json.loads((run_dir / "benchmark.json").read_text())
    image_dir.mkdir(parents=True, exist_ok=True)
    relative = os.path.relpath(image_dir, doc.parent)
    if compact:
        plots = ()
    for plot in plots:
        source = run_dir / "plots" / f"{plot}.png"
        if source.exists():
            shutil.copyfile(source, image_dir / f"{name}_{plot}.png")
    body = report_markdown(results_by_method, info, image_dir=relative, heading="###", compact=compact)
    # point the plot links at the copies; plots that were not copied are dropped from the doc
    kept = []
    for line in body.splitlines():
        if line.startswith("![") and f"]({relative}/" in line:
            file = line.split(f"]({relative}/", 1)[1].rstrip(")")
            if Path(file).stem not in plots:
                continue
            line = line.replace(f"]({relative}/{file})", f"]({relative}/{name}_{file})")
        kept.append(line)
    return write_measured_block(doc, name, "\n".join(kept))


def write_measured_block(doc: str | os.PathLike, name: str, body: str) -> Path:
    """Put ``body`` between ``<!-- measured:NAME:start -->`` and ``<!-- measured:NAME:end -->`` in ``doc``,
    replacing what was there (appended at the end when the markers are missing); the rest is kept."""
    doc = Path(doc)
    start, end = f"<!-- measured:{name}:start -->", f"<!-- measured:{name}:end -->"
    block = f"{start}\n{body.rstrip()}\n{end}"
    text = doc.read_text() if doc.exists() else ""
    if start in text and end in text:
        text = text[:text.index(start)] + block + text[text.index(end) + len(end):]
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    write_atomic(doc, text.encode())
    return doc


@dataclasses.dataclass
class DocConfig:
    """``python -m evta.pipelines.benchmark doc``: write a run's measured tables into a markdown document."""

    name: str = required("block name, e.g. demo or full")
    run: str = required("an `evta demo --out` directory")
    doc: str = opt("docs/RESULTS.md", "markdown document to write the block into")
    images: str = opt("docs/images", "directory the block's plots are copied to")
    compact: bool = opt(False, "only the setup, the average table, the goal check and the MSE split")


@dataclasses.dataclass
class ReportConfig:
    """``python -m evta.pipelines.benchmark report``: rewrite DIR/REPORT.md and DIR/plots from DIR/results.json."""

    run: str = required("an `evta demo --out` directory")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m evta.pipelines.benchmark doc --name demo --run DIR [--doc docs/RESULTS.md] [--images docs/images]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m evta.pipelines.benchmark")
    # sub-commands: the dataclass generator makes options, not sub-parsers; each one's options are a config
    sub = parser.add_subparsers(dest="command", required=True)
    add_dataclass_arguments(sub.add_parser("doc", help="write a run's measured tables into a markdown document"),
                            DocConfig)
    add_dataclass_arguments(sub.add_parser("report", help="rewrite DIR/REPORT.md and DIR/plots from "
                                                          "DIR/results.json"), ReportConfig)
    args = parser.parse_args(argv)
    if args.command == "doc":
        cfg = dataclass_from_args(DocConfig, args)
        print(update_results_doc(cfg.doc, cfg.name, cfg.run, cfg.images, compact=cfg.compact))
    else:
        print(write_report(dataclass_from_args(ReportConfig, args).run))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
