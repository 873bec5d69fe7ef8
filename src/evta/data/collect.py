"""``evta collect``: roll out scripted MetaWorld policies in worker processes and append to a store.

Reproducibility: episode ``i`` of task ``t`` uses the seed ``episode_seed(seed, t, i)`` (a hash, so it
does not depend on how work is split), and every worker builds its env with the same construction
seed, so an episode is a pure function of (seed, task, i, policy, cap, cameras, size, frame_skip).
The parent process is the only writer and appends in (task, i) order whatever order the workers
finish in, so a store is byte-for-byte the same for any number of workers.

Resuming: episodes whose (task, seed, policy) provenance is already in the store are skipped, so an
interrupted collection picks up where it stopped (the crash-safe store never shows a half-written one).

Versions: every episode records ``collection_version`` (:data:`COLLECTION_VERSION`) in its provenance,
and appending to a store that holds MetaWorld episodes of another (or no) version is refused: episodes
collected under different rules must not be mixed in one training set.

Schedules: the noisy expert's setting and every task's cap come from a noise schedule file, the
packaged one unless ``--schedule PATH`` names one made by ``evta calibrate``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from evta.config import opt, required
from evta.data.schema import Feature, ObservationSchema
from evta.data.store import EpisodeStore
from evta.parallel import run_jobs
from evta.progress import progress_bar, set_postfix

POLICIES = ("noisy", "expert", "bc")
POLICY_NAMES = {"noisy": "noisy-expert", "expert": "expert", "bc": "bc-policy"}  # as stored in provenance
DEFAULT_EXPERT_CAP = 150  # experts on the preset tasks succeed within ~120 steps
#: The rules MetaWorld episodes are collected by, recorded in each one's provenance. 2: a success between
#: two stored steps runs on to the next one (stored timing says nothing of the outcome) and observations
#: carry ``proprio``. Episodes without the field predate it (version 1).
COLLECTION_VERSION = 2
#: Names of :data:`evta.envs.metaworld.CAMERA_CONFIGS` (kept here so that ``--help`` does not import MetaWorld).
CAMERA_CONFIG_NAMES = ("rlinf-metaworld",)


def episode_seed(seed: int, task: str, index: int, namespace: str = "collect") -> int:
    """A seed for episode ``index`` of ``task``: stable across processes, Python versions and runs."""
    digest = hashlib.sha256(f"evta/{namespace}/{int(seed)}/{task}/{int(index)}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def episode_cap(task: str, policy: str, max_steps: int | None, schedule: str | os.PathLike | None = None,
                bc_schedule: str | os.PathLike | None = None) -> int:
    """The step cap: as given, else the one calibrated in ``schedule`` (default: the packaged schedule; for
    the BC policy its BC schedule entry's), else DEFAULT_EXPERT_CAP (the expert only; the noisy expert and
    the BC policy need a calibrated entry)."""
    if max_steps is not None:
        return int(max_steps)
    from evta.envs.policies import load_schedule, schedule_entry

    if policy == "bc":
        from evta.envs.bc import bc_entry

        return int(bc_entry(task, bc_schedule).max_steps)

    if policy == "noisy":
        return int(schedule_entry(task, schedule)["max_steps"])
    entry = load_schedule(schedule).get(task)
    return int(entry["max_steps"]) if entry is not None else DEFAULT_EXPERT_CAP


def collection_version(store: EpisodeStore, record: dict[str, Any]) -> int | None:
    """The collection version of one stored episode (None: collected before versions were recorded)."""
    provenance = record.get("provenance") or {}
    if "collection_version" in provenance:
        return provenance["collection_version"]
    # Index records written before collection_version joined store.PROVENANCE_FIELDS lack the key; the
    # episode file's header holds all of its meta. Read only that member: decoding frames would be slow.
    with np.load(store.root / "episodes" / record["file"], allow_pickle=False) as npz:
        header = json.loads(npz["header"].tobytes().decode())
    return (header.get("meta") or {}).get("collection_version")


def outdated_episode(store: EpisodeStore) -> tuple[dict[str, Any], int | None] | None:
    """The first MetaWorld episode of ``store`` not collected under :data:`COLLECTION_VERSION`, with its
    version; None if there is none."""
    for record in store.records:
        if (record.get("provenance") or {}).get("source") != "metaworld":
            continue
        version = collection_version(store, record)
        if version != COLLECTION_VERSION:
            return record, version
    return None


def describe_version(version: int | None) -> str:
    if version is None:
        return "no collection version (collected before versions were recorded)"
    return f"collection version {version}"


# ---------------------------------------------------------------------- worker side
_WORKER: dict[str, Any] = {}


def _setup(config: dict[str, Any]) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER.clear()
    _WORKER.update(config=config, envs={}, policies={})


def _worker_init(config: dict[str, Any]) -> None:
    """Initialise a spawned collection worker: one process per core, each numeric library on one thread."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # libraries loaded from here on
    # numpy (and its BLAS) is already loaded when this runs: unpickling this function imported the module.
    threadpool_limits(1)
    _setup(config)


def _run_one(job: tuple[str, int, int]):
    """Run one episode in a worker (the env for each task is built once per worker)."""
    from evta.envs.metaworld import MetaWorldEnv
    from evta.envs.policies import make_policy, rollout

    task, index, seed = job
    cfg = _WORKER["config"]
    if task not in _WORKER["envs"]:
        cap = episode_cap(task, cfg["policy"], cfg["max_steps"], cfg["schedule"], cfg.get("bc_schedule"))
        _WORKER["envs"][task] = MetaWorldEnv(task, cameras=cfg["cameras"], size=cfg["size"], max_steps=cap,
                                             seed=cfg["seed"], render_every=cfg["frame_skip"],
                                             layouts=cfg["layouts"], camera_config=cfg.get("camera_config"))
        if cfg["policy"] == "bc":  # trained once in the parent; every worker acts with the same weights
            from evta.envs.bc import BCEntry, BCPolicy

            entry, net_config, weights = cfg["bc_policies"][task]
            _WORKER["policies"][task] = BCPolicy.from_weights(task, BCEntry(**entry), net_config, weights)
        else:
            _WORKER["policies"][task] = make_policy(cfg["policy"], task, seed=seed, schedule=cfg["schedule"])
    env, policy = _WORKER["envs"][task], _WORKER["policies"][task]
    episode = rollout(env, policy, seed=seed, frame_skip=cfg["frame_skip"])
    episode.meta["index"] = index
    return episode


# ---------------------------------------------------------------------- parent side
def collection_schema(camera_config: str | None, cameras: Sequence[str] | None,
                      size: int | None) -> tuple[ObservationSchema, tuple[str, ...] | None, int | None]:
    """The observations a collection stores, declared (as :class:`evta.envs.metaworld.MetaWorldEnv` renders
    them), and the cameras and size it renders them with (None, None under a camera config)."""
    from evta.envs.metaworld import PROPRIO_DIM, STATE_DIM
    from evta.envs.metaworld import camera_config as find_camera_config

    if camera_config is not None:
        config_spec = find_camera_config(camera_config)
        given = [name for name, value in (("cameras", cameras), ("size", size)) if value is not None]
        if given:
            raise ValueError(f"camera config {camera_config!r} sets the camera and the image size; leave "
                             f"{' and '.join(given)} unset")
        images = {config_spec.key: Feature.image(*config_spec.size)}
    else:
        cameras = ("corner", "gripperPOV") if cameras is None else tuple(cameras)
        size = 64 if size is None else size
        images = {cam: Feature.image(int(size), int(size)) for cam in cameras}
    schema = ObservationSchema({**images, "proprio": Feature.vector(PROPRIO_DIM), "state": Feature.vector(STATE_DIM)})
    return schema, cameras, size


def _check_arguments(policy: str, episodes_per_task: int, workers: int, frame_skip: int, layouts: str) -> None:
    from evta.envs.metaworld import LAYOUTS

    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}: choose one of {POLICIES}")
    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task must be >= 1, got {episodes_per_task}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if frame_skip < 1:
        raise ValueError(f"frame_skip must be >= 1, got {frame_skip}")
    if layouts not in LAYOUTS:
        raise ValueError(f"unknown layouts {layouts!r}: choose one of {LAYOUTS}")


def _check_tasks(tasks: Sequence[str], policy: str, max_steps: int | None, schedule: str | None,
                 bc_schedule: str | None, frame_skip: int, camera_config: str | None, reset_steps: int) -> None:
    """Fail before any worker starts: unknown tasks, caps past MetaWorld's limit or off the frame grid."""
    from evta.envs.metaworld import MAX_PATH_LENGTH, task_text

    for task in tasks:
        task_text(task)
        cap = episode_cap(task, policy, max_steps, schedule, bc_schedule)
        if cap + reset_steps > MAX_PATH_LENGTH:
            raise ValueError(f"task {task}: the episode cap {cap} and camera config {camera_config!r}'s "
                             f"{reset_steps} reset steps exceed MetaWorld's {MAX_PATH_LENGTH} steps; give "
                             f"--max-steps {MAX_PATH_LENGTH - reset_steps} or less")
        if cap % frame_skip:
            source = "given as max_steps" if max_steps is not None else "from the noise schedule"
            raise ValueError(f"task {task}: the episode cap {cap} ({source}) is not a multiple of frame_skip "
                             f"{frame_skip}: failures would end with a short last gap that successes never have, "
                             f"so the stored timing would give the outcome away; give a cap that is a multiple of "
                             f"{frame_skip} (--max-steps) or calibrate with `evta calibrate --frame-skip {frame_skip}`")
        if policy == "noisy":
            from evta.envs.policies import schedule_entry
            schedule_entry(task, schedule)


def _check_store(store: EpisodeStore, schema: ObservationSchema, layouts: str) -> None:
    """Refuse to mix collection versions, observation specs or layout kinds in one store."""
    outdated = outdated_episode(store)
    if outdated is not None:
        record, version = outdated
        raise ValueError(f"{store.root}: episode {record['id']} has {describe_version(version)}, but this evta "
                         f"collects version {COLLECTION_VERSION}; episodes collected under different rules must not "
                         "be mixed in one store (use another --out)")
    expected = schema.spec()
    for r in store.records:
        if r["provenance"].get("source") != "metaworld":
            continue
        if r["spec"] != expected:
            raise ValueError(f"{store.root}: episode {r['id']} has observations {r['spec']}, but this collection "
                             f"would add {expected}; one store holds one observation spec (use another --out)")
        stored_layouts = r["provenance"].get("layouts") or "mt1"  # records from before the field: MT1's
        if stored_layouts != layouts:
            raise ValueError(f"{store.root}: episode {r['id']} has layouts {stored_layouts!r}, but this collection "
                             f"draws {layouts!r}; one store holds one kind of layouts (use another --out, or "
                             f"--layouts {stored_layouts})")


def _pending_jobs(store: EpisodeStore, tasks: Sequence[str], policy: str, episodes_per_task: int,
                  seed: int) -> list[tuple[str, int, int]]:
    """``(task, index, seed)`` of every episode not yet in the store (resuming skips the others)."""
    policy_name = POLICY_NAMES[policy]
    done = {(r["provenance"].get("task"), r["provenance"].get("seed"), r["provenance"].get("policy"))
            for r in store.records}
    jobs = []
    for task in tasks:
        for i in range(episodes_per_task):
            s = episode_seed(seed, task, i)
            if (task, s, policy_name) not in done:
                jobs.append((task, i, s))
    return jobs


def _run_jobs(jobs: list[tuple[str, int, int]], config: dict[str, Any], workers: int, write, store_root) -> None:
    """Roll out ``jobs`` (in this process with one worker) and ``write`` each episode in job order."""
    if not jobs:
        return
    if workers == 1:
        _setup(config)
        try:
            for episode in map(_run_one, jobs):
                write(episode)
        finally:
            for env in _WORKER.get("envs", {}).values():
                env.close()
            _WORKER.clear()
        return
    # in job order, whichever worker finishes first: the store's order does not depend on --workers
    for episode in run_jobs(_run_one, jobs, workers, ordered=True, initializer=_worker_init,
                            initargs=(config,), what=f"collecting into {store_root}",
                            describe=lambda job: f"{job[0]} episode {job[1]} (seed {job[2]})"):
        write(episode)


def collect(store_path: str | os.PathLike, tasks: Sequence[str], policy: str = "noisy",
            episodes_per_task: int = 50, seed: int = 0, workers: int = 2, frame_skip: int = 1,
            cameras: Sequence[str] | None = None, size: int | None = None, max_steps: int | None = None,
            round: int | None = None, progress: bool = True,
            schedule: str | os.PathLike | None = None, layouts: str = "mt1",
            camera_config: str | None = None, bc_schedule: str | os.PathLike | None = None) -> EpisodeStore:
    """Collect ``episodes_per_task`` rollouts of ``policy`` for each task into the store at ``store_path``.

    Caps and noise settings come from the noise schedule file ``schedule`` (default: the packaged one).
    ``layouts``: ``"mt1"`` (MetaWorld's 50 object/goal layouts per collection seed) or ``"fresh"`` (a new
    layout every episode; see :mod:`evta.envs.metaworld`). One store holds one kind.
    ``cameras`` (default corner and gripperPOV) and ``size`` (default 64) pick evta's fast-rendered cameras;
    ``camera_config`` names a camera configuration instead (:data:`evta.envs.metaworld.CAMERA_CONFIGS`, e.g.
    ``"rlinf-metaworld"``), which sets the camera, the image size and the reset; each episode's meta records it.
    ``policy="bc"`` rolls out each task's behaviour-cloned policy from the BC schedule ``bc_schedule``
    (default: the packaged one; :mod:`evta.envs.bc`), trained here once and handed to the workers.
    The observations are declared once (:func:`collection_schema`) and the store records the declaration.
    """
    from evta.envs.metaworld import camera_config as find_camera_config
    from evta.envs.tasks import resolve_tasks

    schema, cameras, size = collection_schema(camera_config, cameras, size)
    reset_steps = find_camera_config(camera_config).reset_steps if camera_config is not None else 0
    _check_arguments(policy, episodes_per_task, workers, frame_skip, layouts)
    tasks = resolve_tasks(list(tasks))
    schedule = str(schedule) if schedule is not None else None
    bc_schedule = str(bc_schedule) if bc_schedule is not None else None
    _check_tasks(tasks, policy, max_steps, schedule, bc_schedule, frame_skip, camera_config, reset_steps)

    store = EpisodeStore(store_path)
    _check_store(store, schema, layouts)
    jobs = _pending_jobs(store, tasks, policy, episodes_per_task, seed)
    skipped = len(tasks) * episodes_per_task - len(jobs)
    config = {"policy": policy, "max_steps": max_steps, "cameras": None if cameras is None else tuple(cameras),
              "size": None if size is None else int(size), "seed": int(seed), "frame_skip": int(frame_skip),
              "schedule": schedule, "layouts": layouts, "camera_config": camera_config, "bc_schedule": bc_schedule}
    if policy == "bc" and jobs:
        from evta.envs.bc import make_bc_policy

        config["bc_policies"] = {}
        for task in sorted({job[0] for job in jobs}):
            bc = make_bc_policy(task, bc_schedule)
            config["bc_policies"][task] = (dataclasses.asdict(bc.entry), bc.net_config(), bc.weights())
    # Recorded in each episode's meta only where one is used, so default collections stay byte for byte as before.
    extra_meta = {"camera_config": camera_config} if camera_config is not None else {}
    bar = progress_bar(total=len(jobs), desc=f"collect {policy}", unit="ep", disable=not progress,
                       postfix={"skipped": skipped})
    successes = frames = 0

    def write(episode) -> None:
        nonlocal successes, frames
        store.append(episode, source="metaworld", policy=POLICY_NAMES[policy], round=round,
                     seed=episode.meta["seed"], collection_version=COLLECTION_VERSION, layouts=layouts, **extra_meta)
        successes += int(episode.success)
        frames += episode.num_frames
        bar.update(1)
        set_postfix(bar, success=f"{successes}/{bar.n}", frames=frames, skipped=skipped)

    try:
        _run_jobs(jobs, config, workers, write, store.root)
    finally:
        bar.close()
    return store


# ---------------------------------------------------------------------- CLI
@dataclasses.dataclass
class CollectConfig:
    """Every option of ``evta collect``."""

    out: str = required("episode store directory (created or resumed)")
    tasks: list[str] = opt(["smoke"], "MetaWorld env names (push-v3 ...), presets (smoke, demo, full) or levels "
                                      "(easy ...)", nargs="+")
    policy: str = opt("noisy", "noisy: the calibrated noisy expert (mixed outcomes); expert: the scripted expert; "
                               "bc: a policy behaviour-cloned from a few expert demos, rolled out stochastically "
                               "(the demo count per task from --bc-schedule)", choices=list(POLICIES))
    episodes: int = opt(50, "episodes per task")
    workers: int = opt(2, "worker processes (results do not depend on it)")
    seed: int = opt(0, "collection seed (episode seeds derive from it)")
    frame_skip: int = opt(1, "store (and render) every k-th env step; episodes end on a stored step (a success "
                             "between two runs on to the next), so the cap must be a multiple of k")
    size: int = opt(64, "image height and width")
    cameras: list[str] = opt(["corner", "gripperPOV"], "cameras to render; none for state only")
    camera_config: str | None = opt(None, "render another framework's view instead of --cameras/--size: "
                                          "rlinf-metaworld (RLinf's MetaWorld env: camera 2 moved, 480x480, rotated "
                                          "180 degrees, stored as 'main', first observation after 16 zero-action "
                                          "steps)", choices=list(CAMERA_CONFIG_NAMES), metavar="NAME")
    max_steps: int | None = opt(None, "episode cap, a multiple of --frame-skip (default: the calibrated cap of each "
                                      "task)")
    schedule: str | None = opt(None, "noise schedule JSON from `evta calibrate` (default: the one packaged with "
                                     "evta)", metavar="PATH")
    bc_schedule: str | None = opt(None, "BC schedule JSON from `evta calibrate-bc` for --policy bc (default: the one "
                                        "packaged with evta)", metavar="PATH")
    layouts: str = opt("mt1", "object/goal layouts: mt1 (MetaWorld's 50 per collection seed) or fresh (a new one "
                              "every episode, from the episode seed)", choices=["mt1", "fresh"])
    round: int | None = opt(None, "round number recorded in provenance")
    progress: bool = opt(True, "show a progress bar (--no-progress: none, for logs)")
