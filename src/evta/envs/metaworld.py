"""MetaWorld v3 as a gymnasium env with dict observations and a fast offscreen renderer.

Observations are ``{"corner": uint8[H,W,3], "gripperPOV": uint8[H,W,3], "proprio": float32[4],
"state": float32[39]}`` (the cameras are configurable; ``cameras=()`` gives the vectors alone and never
touches the renderer). ``proprio`` is what the robot senses of itself, ``state[0:4]``: hand position and
gripper opening. ``state`` is MetaWorld's full, privileged state: besides the hand it holds object and
goal poses, and in ``state[18:36]`` the previous step's ``state[0:18]``.

Why a renderer of our own: gym's ``render_mode="rgb_array"`` uses MuJoCo's defaults (multisampling,
shadows, reflections) and runs at ~12 frames/s on CPU (Mesa llvmpipe). Switching multisampling and
shadow maps off before the renderer is made, and the shadow/reflection flags off in its scene, is about ten
times faster: one 64x64 corner-camera render then takes 11.4 ms, ~90 renders/s, on the same CPU renderer
(measured by ``bench/bench_render.py``; docs/PERFORMANCE.md, "Where the main job's time goes"). Some MetaWorld cameras come out upside down; those are flipped upright.

Seeding: ``Meta-World/MT1`` builds 50 object/goal layouts from the ``seed`` given at construction and
draws one per reset from the env's RNG. ``reset(seed=s)`` re-seeds that RNG, so one episode is a pure
function of (construction seed, episode seed, actions). MetaWorld itself ignores ``reset(seed=...)``.

Layouts (``layouts=``): ``"mt1"`` (the default) draws each episode's object/goal layout from MT1's 50 for
the construction seed, so a few dozen episodes repeat layouts and two collections with different seeds
share none. ``"fresh"`` draws a new layout at every reset from the same ranges MT1 samples its 50 from,
with the env's RNG, so it is still a pure function of the seeds; episodes repeat a layout only by chance.

Camera configurations (``camera_config=``, ``evta collect --camera-config``): a named setup that renders
what another framework's MetaWorld env shows its policy, in place of ``cameras``/``size``. They render with
MetaWorld's own ``render()`` (gymnasium's ``MujocoRenderer``: MuJoCo's default multisampling, shadows and
reflections), not the fast renderer, so the pixels are the other framework's, at its speed.
:data:`CAMERA_CONFIGS` lists them; ``rlinf-metaworld`` is RLinf's MetaWorld env (:data:`RLINF_METAWORLD`).
"""

from __future__ import annotations

import dataclasses
import functools
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first mujoco import

from collections.abc import Sequence  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import metaworld  # noqa: E402, F401  (registers the Meta-World/* ids)
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # noqa: E402

from evta.data.schema import Feature, ObservationSchema  # noqa: E402

LAYOUTS = ("mt1", "fresh")
CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
# Cameras whose raw render is upside down (checked by eye on saved frames).
FLIPPED_CAMERAS = frozenset({"corner", "corner2"})
STATE_DIM = 39
PROPRIO = slice(0, 4)  # hand xyz + gripper opening: the robot's own senses
PROPRIO_DIM = 4
MAX_PATH_LENGTH = 500  # MetaWorld raises past this many steps

# One instruction per task: the text the reward model is conditioned on.
TASK_TEXT: dict[str, str] = {
    "assembly-v3": "put the ring on the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "move the cube from one bin to the other",
    "box-close-v3": "put the lid on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button behind the wall from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "take the ring off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "faucet-close-v3": "turn the faucet handle to close it",
    "faucet-open-v3": "turn the faucet handle to open it",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "pick-out-of-hole-v3": "pick the peg out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side-v3": "slide the plate back into the cabinet from the side",
    "plate-slide-back-v3": "slide the plate back into the cabinet",
    "plate-slide-side-v3": "slide the plate into the cabinet from the side",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck to the goal behind the wall",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "stick-push-v3": "grasp the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "slide the window closed",
    "window-open-v3": "slide the window open",
}


def task_text(task: str) -> str:
    """The instruction for a MetaWorld env name (``"push-v3"`` -> ``"push the puck to the goal"``)."""
    if task not in TASK_TEXT:
        raise ValueError(f"unknown MetaWorld task {task!r}; known: {', '.join(sorted(TASK_TEXT))}")
    return TASK_TEXT[task]


@functools.lru_cache(maxsize=32)
def _mt1_layouts(task: str, seed: int) -> tuple:
    """MT1's 50 object/goal layouts for ``(task, seed)``: building them resets a fresh env 50 times
    (~90 % of an env's construction time), and they depend on nothing else, so a process builds them once."""
    return tuple(metaworld.MT1(task, seed=seed).train_tasks)


def make_mt1(task: str, seed: int, max_steps: int, **render: Any) -> gym.Env:
    """The env ``gym.make("Meta-World/MT1", env_name=task, seed=seed, max_episode_steps=max_steps)`` builds,
    wrapper for wrapper, with its layouts built once per process (a test compares the two step by step).
    ``render``: MetaWorld's own rendering arguments (``render_mode``, ``camera_id``, ``width``, ``height``).
    Falls back to ``gym.make`` if MetaWorld's env builder is not where this expects it."""
    init_env = getattr(metaworld, "_init_each_env", None)
    if init_env is None or task not in ALL_V3_ENVIRONMENTS:
        return gym.make("Meta-World/MT1", env_name=task, seed=seed, max_episode_steps=max_steps,
                        disable_env_checker=True, **render)
    env = init_env(env_cls=ALL_V3_ENVIRONMENTS[task], tasks=list(_mt1_layouts(task, seed)), seed=seed,
                   num_tasks=1, **render)
    return gym.wrappers.TimeLimit(gym.wrappers.OrderEnforcing(env), max_steps)


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """A named camera setup that reproduces another framework's MetaWorld observations.

    The image is MetaWorld's own ``render()`` of camera ``camera_id`` (MuJoCo's default render quality),
    stored under ``key``; the episode's first observation comes after ``reset_steps`` zero-action steps.
    """

    name: str
    description: str
    key: str
    """Observation key of the image."""
    camera_id: int
    """MuJoCo camera index, as MetaWorld's ``camera_id=`` takes it."""
    camera_pos: tuple[float, float, float] | None
    """Where the camera is moved to (``model.cam_pos``); None: where MetaWorld's model puts it."""
    size: tuple[int, int]
    """(height, width) of the image."""
    rotate_180: bool
    """Rotate the rendered image by 180 degrees (flip rows and columns)."""
    reset_steps: int
    """Zero-action env steps between reset and the first observation; they do not count as episode steps."""
    action_dtype: str = "float64"
    """The dtype actions step MetaWorld in (its arithmetic differs in the last bits between float32 and float64)."""


RLINF_METAWORLD = CameraConfig(
    name="rlinf-metaworld",
    description="RLinf's MetaWorld env: camera 2 moved to (0.75, 0.075, 0.7), 480x480, rotated 180 degrees, "
                "MuJoCo's default rendering; stored as 'main' (RLinf's main_images) beside 'proprio' (RLinf's "
                "states, state[0:4]); the first observation after 16 zero-action steps",
    key="main",
    camera_id=2,
    camera_pos=(0.75, 0.075, 0.7),
    size=(480, 480),  # MetaWorld's default render size, which RLinf does not change
    rotate_180=True,
    reset_steps=16,  # RLinf's reset: 15 zero-action steps, then one more before its first observation
    action_dtype="float32",  # RLinf steps MetaWorld with its policies' float32 actions, as given
)
"""What RLinf 0.3.0's ``rlinf.envs.metaworld.MetaWorldEnv`` gives its policy and reward model."""

CAMERA_CONFIGS: dict[str, CameraConfig] = {RLINF_METAWORLD.name: RLINF_METAWORLD}


def camera_config(name: str | CameraConfig) -> CameraConfig:
    """The camera configuration called ``name`` (a :class:`CameraConfig` is returned as it is)."""
    if isinstance(name, CameraConfig):
        return name
    if name not in CAMERA_CONFIGS:
        raise ValueError(f"unknown camera config {name!r}; choose from {sorted(CAMERA_CONFIGS)}")
    return CAMERA_CONFIGS[name]


class FastRenderer:
    """Offscreen renderer for one image size with the expensive effects switched off."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        # These must be set before the GL context / framebuffers are created.
        model.vis.quality.offsamples = 0
        model.vis.quality.shadowsize = 0
        try:
            self.renderer = mujoco.Renderer(model, height, width)
        except Exception as exc:  # mujoco.FatalError, or GLFW's errors without a display
            raise RuntimeError(
                f"cannot create an offscreen MuJoCo renderer ({type(exc).__name__}: {exc}); MUJOCO_GL="
                f"{os.environ.get('MUJOCO_GL')!r}. Set MUJOCO_GL=egl (or osmesa) before anything imports "
                "mujoco or metaworld, and install libegl1 libgl1-mesa-dri (or libosmesa6)") from exc
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def render_raw(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """The image exactly as MuJoCo renders it (some cameras upside down)."""
        self.renderer.update_scene(data, camera=camera)
        return self.renderer.render()

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        image = self.render_raw(data, camera)
        if camera in FLIPPED_CAMERAS:
            image = image[::-1]
        return np.ascontiguousarray(image)

    def close(self) -> None:
        self.renderer.close()


class MetaWorldEnv(gym.Env):
    """One MetaWorld task with dict observations (camera images, 4-d proprio, 39-d state).

    ``render_every=k`` renders the cameras only on reset, every k-th step and the steps an episode can
    end on (its first success, the cap); on other steps the image entries are all-zero frames and
    ``info["rendered"]`` is False. ``terminated`` is True from the first success on (episodes end there,
    see DESIGN.md); ``truncated`` at the cap ``max_steps`` (unless already terminated).

    Stepping on after the first success is allowed up to the cap (``rollout`` does so to reach its next
    stored step): ``terminated`` stays True, ``info["success"]`` is the current step's flag, and those
    steps render only on multiples of ``render_every``. :attr:`success_step` is the first success's step.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: str, cameras: Sequence[str] | None = None, size: int | tuple[int, int] | None = None,
                 max_steps: int | None = None, seed: int = 0, render_every: int = 1,
                 terminate_on_success: bool = True, layouts: str = "mt1",
                 camera_config: str | CameraConfig | None = None):
        self.task = task
        if layouts not in LAYOUTS:
            raise ValueError(f"MetaWorld task {task!r}: unknown layouts {layouts!r}; choose from {LAYOUTS}")
        self.layouts = layouts
        self.instruction = task_text(task)
        self.camera_config = camera_config if camera_config is None else _env_camera_config(task, camera_config)
        if self.camera_config is not None:
            if cameras is not None or size is not None:
                raise ValueError(f"MetaWorld task {task!r}: camera_config {self.camera_config.name!r} sets the camera "
                                 f"and the image size; leave cameras and size unset")
            self.cameras: tuple[str, ...] = ()  # the fast renderer's cameras: none
            self.image_keys: tuple[str, ...] = (self.camera_config.key,)
            size = self.camera_config.size
        else:
            self.cameras = tuple(cameras) if cameras is not None else ("corner", "gripperPOV")
            self.image_keys = self.cameras
            size = 64 if size is None else size
        for cam in self.cameras:
            if cam not in CAMERAS:
                raise ValueError(f"MetaWorld task {task!r}: unknown camera {cam!r}; choose from {CAMERAS}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"MetaWorld task {task!r}: cameras listed twice: {self.cameras}")
        self.height, self.width = (size, size) if isinstance(size, int) else tuple(size)
        if self.height < 1 or self.width < 1:
            raise ValueError(f"MetaWorld task {task!r}: image size must be positive, got {size!r}")
        if not isinstance(render_every, int) or render_every < 1:
            raise ValueError(f"MetaWorld task {task!r}: render_every must be a positive int, got {render_every!r}")
        self.reset_steps = self.camera_config.reset_steps if self.camera_config is not None else 0
        limit = MAX_PATH_LENGTH - self.reset_steps
        self.max_steps = int(max_steps) if max_steps is not None else limit
        if not 1 <= self.max_steps <= limit:
            after = f" (MetaWorld stops after {MAX_PATH_LENGTH} steps and camera_config " \
                    f"{self.camera_config.name!r} spends {self.reset_steps} of them on its reset)" if self.reset_steps else ""
            raise ValueError(f"MetaWorld task {task!r}: max_steps must be in [1, {limit}]{after}, got {max_steps}")
        self.render_every = render_every
        self.terminate_on_success = terminate_on_success
        self.seed_value = int(seed)
        if self.camera_config is None:
            self._env = make_mt1(task, self.seed_value, self.max_steps)
        else:
            self._env = make_mt1(task, self.seed_value, self.max_steps + self.reset_steps, render_mode="rgb_array",
                                 camera_id=self.camera_config.camera_id, width=self.width, height=self.height)
        self._sim = self._env.unwrapped
        if self.camera_config is not None and self.camera_config.camera_pos is not None:
            self._sim.model.cam_pos[self.camera_config.camera_id] = self.camera_config.camera_pos
        self._renderer: FastRenderer | None = None
        self._steps = 0
        self._success_step: int | None = None

        spaces: dict[str, gym.Space] = {
            key: gym.spaces.Box(0, 255, (self.height, self.width, 3), np.uint8) for key in self.image_keys}
        # What each observation key is, declared here once; rollouts hand it to the episode and the store.
        self.schema = ObservationSchema({**{key: Feature.image(self.height, self.width) for key in self.image_keys},
                                         "proprio": Feature.vector(PROPRIO_DIM), "state": Feature.vector(STATE_DIM)})
        spaces["proprio"] = gym.spaces.Box(-np.inf, np.inf, (PROPRIO_DIM,), np.float32)
        spaces["state"] = gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    # ------------------------------------------------------------------ rendering
    @property
    def renderer(self) -> FastRenderer:
        if self.camera_config is not None:
            # The fast renderer switches the model's multisampling and shadows off for every renderer.
            raise ValueError(f"MetaWorld task {self.task!r}: camera_config {self.camera_config.name!r} renders with "
                             "MetaWorld's own renderer; render() gives its image")
        if self._renderer is None:
            self._renderer = FastRenderer(self._sim.model, self.height, self.width)
        return self._renderer

    def render_camera(self, camera: str, raw: bool = False) -> np.ndarray:
        """Render one camera now (``raw=True``: without the upright flip)."""
        if raw:
            return self.renderer.render_raw(self._sim.data, camera).copy()
        return self.renderer.render(self._sim.data, camera)

    def _render_config(self) -> np.ndarray:
        """The camera config's image: MetaWorld's own render of its camera, rotated as the config says."""
        image = self._sim.render()
        if self.camera_config.rotate_180:
            image = image[::-1, ::-1]
        return np.ascontiguousarray(image)

    def render(self) -> np.ndarray | None:
        if self.camera_config is not None:
            return self._render_config()
        return self.render_camera(self.cameras[0]) if self.cameras else None

    def _observation(self, state: np.ndarray, rendered: bool) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        for cam in self.cameras:
            obs[cam] = (self.renderer.render(self._sim.data, cam) if rendered
                        else np.zeros((self.height, self.width, 3), np.uint8))
        if self.camera_config is not None:
            obs[self.camera_config.key] = (self._render_config() if rendered
                                           else np.zeros((self.height, self.width, 3), np.uint8))
        state = np.asarray(state, dtype=np.float32)
        obs["proprio"] = state[PROPRIO].copy()
        obs["state"] = state
        return obs

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            # MetaWorld ignores reset(seed=...); its layout choice and any reset noise use this RNG.
            self._sim.seed(int(seed))
        state, info = self._env.reset()
        if self.layouts == "fresh":
            # MT1's reset has just frozen one of its 50 layouts; reset the simulation once more with a new one
            # drawn from the env's (seeded) RNG. The wrappers' episode bookkeeping is that of the first reset.
            self._sim._freeze_rand_vec = False
            self._sim.seeded_rand_vec = True
            state, info = self._sim.reset()
        self._steps = 0
        self._success_step = None
        if self.reset_steps:
            # The camera config's reset: zero actions, not episode steps. Each step ends on a forward pass, so
            # the scene is current; a forward pass of our own here would change MuJoCo's solver warm start and
            # so the physics, which would no longer be the other framework's.
            for _ in range(self.reset_steps):
                state, *_ = self._env.step(np.zeros(4))
        else:
            # MetaWorld's reset moves objects/goals after its last forward pass, so a renderer would see the
            # previous episode's scene. Done with or without cameras so that state-only rollouts (used for
            # calibration) follow the same physics as rendered ones, bit for bit.
            mujoco.mj_forward(self._sim.model, self._sim.data)
        info = dict(info)
        info["rendered"] = bool(self.image_keys)
        return self._observation(state, rendered=True), info

    def step(self, action):
        dtype = np.float64 if self.camera_config is None else self.camera_config.action_dtype
        action = np.clip(np.asarray(action, dtype=dtype), -1.0, 1.0)
        state, reward, terminated, truncated, info = self._env.step(action)
        self._steps += 1
        success = bool(info.get("success", 0.0) >= 1.0)
        first_success = success and self._success_step is None
        if first_success:
            self._success_step = self._steps
        info = dict(info)
        info["success"] = success
        if self.terminate_on_success:
            terminated = terminated or self._success_step is not None
        at_cap = self._steps >= self.max_steps
        truncated = bool(truncated or at_cap) and not terminated
        # Steps after the first success render on the regular grid only: a rollout running on to its next
        # stored step keeps that one, not the ones in between.
        rendered = bool(self.image_keys) and (self._steps % self.render_every == 0 or first_success or at_cap)
        info["rendered"] = rendered
        return self._observation(state, rendered), float(reward), bool(terminated), truncated, info

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def sim(self):
        """The MetaWorld env itself (``SawyerXYZEnv``): ``sim.model`` and ``sim.data`` are MuJoCo's."""
        return self._sim

    @property
    def success_step(self) -> int | None:
        """The step of this episode's first success (None before it)."""
        return self._success_step

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()


def _env_camera_config(task: str, name: str | CameraConfig) -> CameraConfig:
    try:
        return camera_config(name)
    except ValueError as exc:
        raise ValueError(f"MetaWorld task {task!r}: {exc}") from None


def make_env(task: str, cameras: Sequence[str] | None = None, size: int | None = None,
             max_steps: int | None = None, seed: int = 0, render_every: int = 1,
             schedule: str | os.PathLike | None = None, layouts: str = "mt1",
             camera_config: str | CameraConfig | None = None) -> MetaWorldEnv:
    """A :class:`MetaWorldEnv`; ``max_steps=None`` takes the task's calibrated cap from ``schedule``
    (default: the packaged schedule), else 500 (less a camera config's reset steps)."""
    if max_steps is None:
        from evta.envs.policies import load_schedule
        entry = load_schedule(schedule).get(task)
        max_steps = int(entry["max_steps"]) if entry else None
    return MetaWorldEnv(task, cameras=cameras, size=size, max_steps=max_steps, seed=seed,
                        render_every=render_every, layouts=layouts, camera_config=camera_config)
