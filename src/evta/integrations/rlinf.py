"""An RLinf embodied reward model backed by an evta checkpoint.

RLinf (``rlinf.models.embodiment.reward``) builds reward models as ``cls(cfg.reward.model)`` from a registry
keyed by ``reward.model.model_type``; its ``EmbodiedRewardWorker`` calls ``model.compute_reward(reward_input)``
with the batched observation dict of all environments and expects a float tensor ``[B]``. With
``reward.reward_mode: history_buffer`` the dict carries ``history_input[<buffer>][<obs key>][env]`` — the
list of that environment's recent frames — plus ``task_descriptions``, ``dones`` and ``env_infos``.

:class:`EvtaRewardModel` subclasses RLinf's ``BaseRewardModel`` when RLinf is importable (a plain
``nn.Module`` with the same constructor otherwise) and, per environment:

1. takes the window ``x_t = [o_{t-(w-1)s}, …, o_t]`` from the end of the history buffer (frames before the
   episode's start are left padding); without ``history_input`` it keeps its own per-env buffer of the
   current frames (``main_images``, ``wrist_images``, ``states``), reset at ``dones``;
2. scores every environment's window in one model call: ``p̂``;
3. returns ``r = p̂ − 1``, anchored at terminal success: the step at which an environment first reports
   success gets 0 (the environment's outcome under ``p − 1``) and its later steps get 0, until ``dones``
   resets it (:func:`evta.rl.reward.step_reward`).

Config keys (under ``reward.model``): ``model_type: evta``, ``model_path`` (an evta checkpoint directory),
``history_buffers`` (RLinf's; ``history_size`` must cover ``(w−1)·s+1`` frames), ``history_buffer_name``
(default: the first), ``obs_key_map`` (RLinf key -> evta key; default ``main_images -> main``,
``wrist_images -> wrist``, ``states -> state``, or ``states -> proprio`` for a checkpoint that reads the
robot's own state as ``proprio`` (observation set ``cameras+proprio``); only the keys the checkpoint reads are
mapped, the others are ignored), ``success_anchoring`` (default true), ``resize_images``
(default false: a frame size other than the checkpoint's is an error), ``device``.
See ``examples/rlinf/evta_reward.yaml``.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from ..observations import PROPRIO_KEY
from ..rl.reward import step_reward
from ..serve import ScoreJob, Scorer, ServeConfig, model_spec
from ..windows import window_indices

DEFAULT_KEY_MAP = {"main_images": "main", "wrist_images": "wrist", "states": "state"}
SUCCESS_KEYS = ("success", "success_once", "success_at_end")


def _rlinf_base() -> type[nn.Module]:
    try:
        from rlinf.models.embodiment.reward.base_reward_model import BaseRewardModel
    except ImportError:
        class BaseRewardModel(nn.Module):  # the constructor contract of RLinf's base, for use without RLinf
            def __init__(self, cfg: Any):
                super().__init__()
                self.cfg = cfg
    return BaseRewardModel


def _get(cfg: Any, key: str, default: Any = None) -> Any:
    if cfg is None:
        return default
    if isinstance(cfg, Mapping) or hasattr(cfg, "get"):
        return cfg.get(key, default)
    return getattr(cfg, key, default)


def _plain(value: Any) -> Any:
    """DictConfig / ListConfig -> dict / list (without requiring omegaconf)."""
    if hasattr(value, "items"):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)) or type(value).__name__ == "ListConfig":
        return [_plain(v) for v in value]
    return value


def to_numpy_frame(frame: Any, kind: str) -> np.ndarray:
    """One frame from RLinf (tensor or array; HWC or CHW; uint8 or float in [0, 1]) as evta expects it."""
    if isinstance(frame, torch.Tensor):
        frame = frame.detach().cpu().numpy()
    frame = np.asarray(frame)
    if kind == "vector":
        return frame.astype(np.float32).reshape(-1)
    if frame.ndim == 3 and frame.shape[0] in (1, 3) and frame.shape[-1] not in (1, 3):
        frame = np.moveaxis(frame, 0, -1)
    if frame.dtype != np.uint8:
        scale = 255.0 if frame.size and float(frame.max()) <= 1.0 else 1.0
        frame = np.clip(np.rint(frame * scale), 0, 255).astype(np.uint8)
    if frame.shape[-1] == 1:
        frame = np.repeat(frame, 3, axis=-1)
    return frame


def _flags(value: Any, batch: int) -> np.ndarray | None:
    if value is None:
        return None
    array = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
    array = array.reshape(batch, -1) if array.size and array.size % batch == 0 else None
    return None if array is None else array.astype(bool).any(axis=1)


def env_success(reward_input: Mapping[str, Any], batch: int) -> np.ndarray:
    """Per-env success this step from ``env_infos`` (RLinf's keys, also under ``episode``/``final_info``)."""
    infos = reward_input.get("env_infos")
    if not isinstance(infos, Mapping):
        return np.zeros(batch, dtype=bool)
    final = infos.get("final_info") if isinstance(infos.get("final_info"), Mapping) else {}
    for info in (infos, infos.get("episode"), final, final.get("episode") if final else None):
        if not isinstance(info, Mapping):
            continue
        for key in SUCCESS_KEYS:
            flags = _flags(info.get(key), batch)
            if flags is not None:
                return flags
    return np.zeros(batch, dtype=bool)


class EvtaRewardModel(_rlinf_base()):  # type: ignore[misc]
    """RLinf reward model: ``compute_reward(reward_input) -> r [B]`` with ``r = p̂ − 1`` anchored at success."""

    def __init__(self, cfg: Any, model: Any = None):
        super().__init__(cfg)
        if model is None:
            path = _get(cfg, "model_path")
            if not path:
                raise ValueError("reward.model.model_path: set it to an evta checkpoint directory "
                                 "(RewardModel.save_pretrained)")
            from ..models.reward_model import RewardModel

            model = RewardModel.from_pretrained(path, map_location=str(_get(cfg, "device", "cpu")))
        self.model = model.eval()
        self.spec = model_spec(model)
        self.window, self.stride = int(model.window), int(model.stride)
        self.history_frames = (self.window - 1) * self.stride + 1
        defaults = dict(DEFAULT_KEY_MAP)
        if PROPRIO_KEY in self.spec and "state" not in self.spec:  # RLinf's states: the robot's own state
            defaults["states"] = PROPRIO_KEY
        key_map = {**defaults, **(_plain(_get(cfg, "obs_key_map")) or {})}
        self.key_map = {src: dst for src, dst in key_map.items() if dst in self.spec}
        missing = sorted(set(self.spec) - set(self.key_map.values()))
        if missing:
            obs_set = getattr(getattr(model, "config", None), "obs_set", None)
            raise ValueError(f"reward.model.obs_key_map: no RLinf observation maps to the model's keys {missing} "
                             f"(map is {key_map}; the checkpoint's obs_set is {obs_set!r})")
        self.success_anchoring = bool(_get(cfg, "success_anchoring", True))
        self.resize_images = bool(_get(cfg, "resize_images", False))
        buffers = _plain(_get(cfg, "history_buffers")) or {}
        self.buffer_name = _get(cfg, "history_buffer_name") or next(iter(buffers), None)
        if self.buffer_name is not None:
            buffer = buffers.get(self.buffer_name)
            if buffer is None:
                raise ValueError(f"reward.model.history_buffer_name: {self.buffer_name!r} is not one of "
                                 f"history_buffers {sorted(buffers)}")
            size = buffer.get("history_size")
            if size is not None and int(size) < self.history_frames:
                raise ValueError(f"reward.model.history_buffers.{self.buffer_name}.history_size: {size} frames, but "
                                 f"a window (w={self.window}, s={self.stride}) spans {self.history_frames}")
            keys = buffer.get("history_keys")
            if keys is not None:
                absent = sorted(k for k in self.key_map if k not in keys)
                if absent:
                    raise ValueError(f"reward.model.history_buffers.{self.buffer_name}.history_keys: add {absent} "
                                     f"(the model reads {sorted(self.spec)})")
        self.scorer = Scorer(self.model, ServeConfig(max_batch=int(_get(cfg, "max_batch", 256))))
        self._succeeded: np.ndarray | None = None
        self._own_history: dict[int, collections.deque] = {}

    def forward(self, input_data: Any, labels: Any = None) -> dict[str, Any]:
        raise NotImplementedError("EvtaRewardModel is inference-only inside RLinf; train with `evta train` "
                                  "(or evta.training.train) and point model_path at the checkpoint")

    @property
    def model_type(self) -> str:
        return "evta"

    # ------------------------------------------------------------------ windows
    def _frames(self, frames: list[Any], key: str, where: str) -> np.ndarray:
        spec = self.spec[key]
        array = np.stack([to_numpy_frame(f, spec["kind"]) for f in frames])
        if list(array.shape[1:]) != spec["shape"]:
            if spec["kind"] == "image" and self.resize_images:
                tensor = torch.from_numpy(array).permute(0, 3, 1, 2).float()
                tensor = nn.functional.interpolate(tensor, size=tuple(spec["shape"][:2]), mode="bilinear",
                                                   antialias=True, align_corners=False)
                array = tensor.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
            else:
                raise ValueError(f"{where}: frames of shape {list(array.shape[1:])}, the checkpoint reads "
                                 f"{spec['shape']} (set reward.model.resize_images: true to resize images)")
        return array

    def _histories(self, reward_input: Mapping[str, Any]) -> tuple[list[dict[str, list[Any]] | None], int]:
        history_input = reward_input.get("history_input")
        if history_input is not None and self.buffer_name is not None:
            buffer = history_input.get(self.buffer_name)
            if buffer is None:
                raise ValueError(f"reward_input['history_input']: no buffer {self.buffer_name!r} "
                                 f"(have {sorted(history_input)})")
            batch = len(next(iter(buffer.values()))) if buffer else 0
            out: list[dict[str, list[Any]] | None] = []
            for env in range(batch):
                per_env = {}
                for src in self.key_map:
                    if src not in buffer:
                        raise ValueError(f"reward_input['history_input'][{self.buffer_name!r}]: key {src!r} missing "
                                         f"(have {sorted(buffer)})")
                    per_env[src] = list(buffer[src][env])
                lengths = {len(v) for v in per_env.values()}
                out.append(per_env if lengths and min(lengths) > 0 else None)
            return out, batch
        # No history from RLinf (per-step mode): keep the last frames of each env ourselves.
        current = {src: reward_input[src] for src in self.key_map if src in reward_input}
        absent = sorted(set(self.key_map) - set(current))
        if absent:
            raise ValueError(f"reward_input: keys {absent} missing (and no history_input); have {sorted(reward_input)}")
        batch = len(next(iter(current.values())))
        out = []
        for env in range(batch):
            queue = self._own_history.setdefault(env, collections.deque(maxlen=self.history_frames))
            queue.append({src: value[env] for src, value in current.items()})
            out.append({src: [frame[src] for frame in queue] for src in self.key_map})
        return out, batch

    # ------------------------------------------------------------------ the interface
    @torch.no_grad()
    def compute_reward(self, observations: Mapping[str, Any], task_descriptions: list[str] | None = None
                       ) -> torch.Tensor:
        histories, batch = self._histories(observations)
        tasks = task_descriptions if task_descriptions is not None else observations.get("task_descriptions")
        if tasks is None or len(tasks) != batch:
            raise ValueError(f"reward_input['task_descriptions']: need one task per environment ({batch}), got "
                             f"{None if tasks is None else len(tasks)}")
        jobs, valid = [], []
        for env, history in enumerate(histories):
            if history is None or not str(tasks[env] or "").strip():
                continue
            obs = {self.key_map[src]: self._frames(frames, self.key_map[src], f"env {env}: {src!r}")
                   for src, frames in history.items()}
            last = len(next(iter(obs.values()))) - 1
            jobs.append(ScoreJob(task=str(tasks[env]), observations=obs,
                                 indices=window_indices([last], self.window, self.stride)))
            valid.append(env)
        p = np.full(batch, np.nan, dtype=np.float32)
        for env, result in zip(valid, self.scorer.score(jobs) if jobs else []):
            p[env] = float(result[0])
        success = env_success(observations, batch) if self.success_anchoring else np.zeros(batch, bool)
        if self._succeeded is None or len(self._succeeded) != batch:
            self._succeeded = np.zeros(batch, dtype=bool)
        rewards = np.zeros(batch, dtype=np.float32)
        for env in range(batch):
            if np.isnan(p[env]):
                continue  # no frames yet: no reward, as RLinf's history models do before the first window
            rewards[env] = step_reward(float(p[env]), bool(success[env]), bool(self._succeeded[env]))
        self._succeeded |= success
        done = _flags(observations.get("dones"), batch)
        if done is not None:
            self._succeeded[done] = False
            for env in np.flatnonzero(done):
                self._own_history.pop(int(env), None)
        self.last_success_probability = p
        return torch.from_numpy(rewards)


def register_with_rlinf(name: str = "evta") -> None:
    """Add :class:`EvtaRewardModel` to RLinf's reward-model registry under ``model_type: <name>``.

    Call it in the process that builds the reward worker's model (RLinf's workers are separate Ray
    processes), or add the same entry to ``reward_model_registry`` in ``rlinf/models/embodiment/reward``.
    """
    try:
        import rlinf.models.embodiment.reward as rlinf_reward
    except ImportError as exc:
        raise RuntimeError("RLinf is not installed (https://github.com/RLinf/RLinf)") from exc
    registry = rlinf_reward.reward_model_registry
    lazy = any(isinstance(v, tuple) for v in registry.values())
    # Newer RLinf stores (module, class) pairs it imports on demand; older RLinf stores classes.
    registry[name] = (__name__, "EvtaRewardModel") if lazy else EvtaRewardModel
