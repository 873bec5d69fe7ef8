"""LIBERO environments as evta sees them: the paper's horizons, two cameras, episodes that end at success.

Needs LIBERO and its scene assets (``pip install libero`` installs the code only; the assets come from
LIBERO's repository). Where they are missing, :func:`make_env` raises :class:`LiberoUnavailable` saying
what to install; nothing here imports LIBERO until an environment is made, and the pure helpers (horizon
lookup, image flip, observation mapping) work without it.

Observations follow what LIBERO policies (OpenVLA, openpi, RLinf) feed their models:

* ``main``  — ``agentview_image`` rotated by 180° (LIBERO renders upside down and mirrored)
* ``wrist`` — ``robot0_eye_in_hand_image`` rotated by 180°
* ``state`` — ``[eef_pos (3), eef axis-angle (3), gripper_qpos (2)]``, float32 [8]
* ``proprio`` — the same 8 values: all of ``state`` is the robot's own state, so the default observation
  set (``cameras+proprio``) reads it; ``privileged`` reads both keys and learns nothing more from them

Importing LIBERO asks a question on stdin when ``$LIBERO_CONFIG_PATH/config.yaml`` is missing; the adapter
writes that file first (pointing at the installed package), so import never blocks.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from evta.data.episode import Episode
from evta.data.observations import PROPRIO_KEY
from evta.data.schema import Feature, ObservationSchema

# Maximum episode lengths of the paper's RL and evaluation configurations (Tables policy-training-config
# and policy-eval-config): LIBERO-Spatial / Object / Goal / Long.
HORIZONS = {"libero_spatial": 240, "libero_object": 240, "libero_goal": 320, "libero_10": 480}
ALIASES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "long": "libero_10",
           "libero_long": "libero_10", "10": "libero_10", "libero-spatial": "libero_spatial",
           "libero-object": "libero_object", "libero-goal": "libero_goal", "libero-long": "libero_10",
           "libero-10": "libero_10"}
DUMMY_ACTION = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]  # hold still, gripper open: lets objects settle
SETTLE_STEPS = 10
CAMERA_KEYS = {"agentview_image": "main", "robot0_eye_in_hand_image": "wrist"}


class LiberoUnavailable(RuntimeError):
    """LIBERO (or its assets) is not installed; the message says what is missing and how to get it."""


def suite_name(suite: str) -> str:
    """Canonical suite name (``libero_spatial``, ``libero_object``, ``libero_goal``, ``libero_10``)."""
    key = suite.strip().lower()
    name = ALIASES.get(key, key)
    if name not in HORIZONS:
        raise ValueError(f"unknown LIBERO suite {suite!r}; choose one of {sorted(HORIZONS)} "
                         f"(aliases {sorted(ALIASES)})")
    return name


def horizon(suite: str) -> int:
    """The paper's maximum episode length for a suite: 240 / 240 / 320 / 480 steps."""
    return HORIZONS[suite_name(suite)]


def flip_image(image: np.ndarray) -> np.ndarray:
    """Rotate ``[..., H, W, 3]`` images by 180° (LIBERO's renders are upside down and mirrored)."""
    return np.ascontiguousarray(image[..., ::-1, ::-1, :])


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """``(x, y, z, w)`` quaternion -> axis-angle vector (robosuite's convention, as LIBERO policies use)."""
    quat = np.asarray(quat, dtype=np.float64).copy()
    quat[3] = np.clip(quat[3], -1.0, 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if np.isclose(den, 0.0):
        return np.zeros(3, dtype=np.float32)
    return (quat[:3] * 2.0 * np.arccos(quat[3]) / den).astype(np.float32)


def map_observation(raw: dict[str, Any], flip: bool = True) -> dict[str, np.ndarray]:
    """One raw LIBERO observation -> ``{"main", "wrist": uint8 [H, W, 3], "state", "proprio": float32 [8]}``
    (``proprio`` is a copy of ``state``)."""
    out = {}
    for raw_key, key in CAMERA_KEYS.items():
        if raw_key not in raw:
            raise KeyError(f"LIBERO observation: field {raw_key!r} missing (have {sorted(raw)}); was the env "
                           "made with camera observations?")
        image = np.asarray(raw[raw_key])
        if image.dtype != np.uint8:
            image = np.clip(image * (255.0 if image.max(initial=0) <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        out[key] = flip_image(image) if flip else np.ascontiguousarray(image)
    for field in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"):
        if field not in raw:
            raise KeyError(f"LIBERO observation: field {field!r} missing (have {sorted(raw)})")
    out["state"] = np.concatenate([np.asarray(raw["robot0_eef_pos"], np.float32),
                                   quat2axisangle(raw["robot0_eef_quat"]),
                                   np.asarray(raw["robot0_gripper_qpos"], np.float32)]).astype(np.float32)
    out[PROPRIO_KEY] = out["state"].copy()
    return out


def stack_observations(frames: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([f[k] for f in frames]) for k in frames[0]}


def observation_schema(frame: dict[str, np.ndarray]) -> ObservationSchema:
    """What :func:`map_observation` gives, declared: the cameras as RGB images of the rendered size, the
    state vectors at their length."""
    cameras = set(CAMERA_KEYS.values())
    return ObservationSchema({k: Feature.image(*np.shape(v)[:2]) if k in cameras else Feature.vector(np.shape(v)[0])
                              for k, v in frame.items()})


# ---------------------------------------------------------------------------------------------- LIBERO itself
def libero_package_dir() -> Path:
    spec = importlib.util.find_spec("libero")
    if spec is None or not spec.submodule_search_locations:
        raise LiberoUnavailable("LIBERO is not installed: pip install libero (then install its assets; see "
                                "https://github.com/Lifelong-Robot-Learning/LIBERO)")
    return Path(list(spec.submodule_search_locations)[0]) / "libero"


def ensure_libero_config(config_dir: str | os.PathLike | None = None, package_dir: Path | None = None) -> Path:
    """Write ``config.yaml`` LIBERO reads at import (so it does not prompt on stdin); returns its path.

    An existing file is kept. Paths point into the installed package (LIBERO's own defaults).
    """
    config_dir = Path(config_dir or os.environ.get("LIBERO_CONFIG_PATH") or Path.home() / ".libero")
    os.environ["LIBERO_CONFIG_PATH"] = str(config_dir)
    path = config_dir / "config.yaml"
    if path.exists():
        return path
    root = package_dir or libero_package_dir()
    paths = {"benchmark_root": root, "bddl_files": root / "bddl_files", "init_states": root / "init_files",
             "datasets": root.parent / "datasets", "assets": root / "assets"}
    config_dir.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{k}: {v}\n" for k, v in paths.items()))
    return path


def _import_libero() -> tuple[Any, Any, Any]:
    ensure_libero_config()
    try:
        from libero.libero import benchmark, get_libero_path
        from libero.libero.envs import OffScreenRenderEnv
    except ImportError as exc:
        raise LiberoUnavailable(f"LIBERO cannot be imported ({exc}): pip install libero robosuite==1.4.0") from exc
    assets = Path(get_libero_path("assets"))
    if not assets.is_dir() or not any(assets.iterdir()):
        raise LiberoUnavailable(f"LIBERO's scene assets are missing at {assets}: LIBERO's pip package ships "
                                "code only; get the assets from https://github.com/Lifelong-Robot-Learning/LIBERO "
                                f"(libero/libero/assets) or point 'assets' in {os.environ['LIBERO_CONFIG_PATH']}"
                                "/config.yaml at them")
    return benchmark, get_libero_path, OffScreenRenderEnv


@dataclasses.dataclass
class LiberoEnv:
    """One LIBERO task: ``reset(init_index) -> obs``, ``step(action) -> (obs, success, done)``."""

    suite: str
    task_id: int
    image_size: int = 128
    seed: int = 0
    flip: bool = True
    settle_steps: int = SETTLE_STEPS
    max_steps: int | None = None

    def __post_init__(self) -> None:
        self.suite = suite_name(self.suite)
        self.max_steps = self.max_steps or horizon(self.suite)
        benchmark, get_libero_path, offscreen = _import_libero()
        task_suite = benchmark.get_benchmark_dict()[self.suite]()
        if not 0 <= self.task_id < task_suite.n_tasks:
            raise ValueError(f"{self.suite}: task_id {self.task_id} outside [0, {task_suite.n_tasks})")
        task = task_suite.get_task(self.task_id)
        self.task = str(task.language)
        self.init_states = task_suite.get_task_init_states(self.task_id)
        bddl = Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
        self.env = offscreen(bddl_file_name=str(bddl), camera_heights=self.image_size,
                             camera_widths=self.image_size)
        self.env.seed(self.seed)
        self.steps = 0

    def reset(self, init_index: int = 0) -> dict[str, np.ndarray]:
        self.env.reset()
        raw = self.env.set_init_state(self.init_states[init_index % len(self.init_states)])
        for _ in range(self.settle_steps):
            raw, _, _, _ = self.env.step(DUMMY_ACTION)
        self.steps = 0
        return map_observation(raw, self.flip)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        raw, _, done, _ = self.env.step(np.asarray(action, dtype=np.float64).tolist())
        self.steps += 1
        success = bool(done) or bool(self.env.check_success())
        return map_observation(raw, self.flip), success, success or self.steps >= self.max_steps

    def close(self) -> None:
        self.env.close()


def rollout(env: LiberoEnv, policy: Callable[[dict[str, np.ndarray], str], np.ndarray],
            init_index: int = 0) -> Episode:
    """Run ``policy(obs, task) -> action`` until the first success or the suite's horizon."""
    frames = [env.reset(init_index)]
    actions: list[np.ndarray] = []
    success = False
    done = False
    while not done:
        action = np.asarray(policy(frames[-1], env.task), dtype=np.float32)
        obs, success, done = env.step(action)
        frames.append(obs)
        actions.append(action)
    return Episode(task=env.task, observations=stack_observations(frames), success=success,
                   actions=np.stack(actions), meta={"source": "libero", "suite": env.suite, "task_id": env.task_id,
                                                    "init_index": init_index, "seed": env.seed},
                   name=f"{env.suite}/{env.task_id}/{init_index}", schema=observation_schema(frames[0]))


def make_env(suite: str, task_id: int, **kwargs: Any) -> LiberoEnv:
    """A :class:`LiberoEnv`, or :class:`LiberoUnavailable` naming what is missing."""
    return LiberoEnv(suite, task_id, **kwargs)
