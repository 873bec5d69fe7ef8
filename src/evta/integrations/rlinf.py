"""An RLinf embodied reward model backed by an evta checkpoint.

RLinf (``rlinf.models.embodiment.reward``) builds reward models as ``cls(cfg.reward.model)`` from
``reward_model_registry`` (model type -> class) keyed by ``reward.model.model_type``; its
``EmbodiedRewardWorker`` calls ``model.compute_reward(reward_input)`` with the batched observation dict of all
environments and expects a float tensor ``[B]``. With ``reward.reward_mode: history_buffer`` the dict
carries ``history_input[<buffer>][<obs key>][env]`` — that environment's recent history entries, oldest
first — plus ``task_descriptions``, ``dones`` and ``env_infos``.

**Timescale.** evta windows are in environment steps: ``x_t = [o_{t-(w-1)s}, …, o_t]``. Stock RLinf's env
worker runs one action chunk per call and keeps one history entry per chunk (the chunk's last frame), so
consecutive entries lie ``c = actor.model.num_action_chunks`` env steps apart. The plug-in walks
``s / c`` entries at a time; a stride that is not a multiple of ``c`` cannot be served from such a history
and is refused. ``per_frame_history: true`` declares an env worker that appends every frame of a chunk as
its own entry (the paper authors' RLinf overlay does this), so entries are env steps and any stride works.

:class:`EvtaRewardModel` subclasses RLinf's ``BaseRewardModel`` when RLinf is importable (a plain
``nn.Module`` with the same constructor otherwise) and, per environment:

1. takes the window from the newest entries of the history (entries before the first one — RLinf never
   stores the reset observation — are left padding). RLinf's ``input_interval`` (default: ``history_size``)
   and ``min_history_size`` leave an env's history out on most calls; the plug-in then serves the window from
   its own record of the calls' observations (``main_images``, ``wrist_images``, ``states``; one per call,
   reset at ``dones``), which with a stock history is the window RLinf would have sent at interval 1. With a
   per-frame history whose calls cannot serve the stride, an env off its interval keeps the p̂ of the last
   window scored in its episode (before the first, p̂ on its newest observation alone). Without
   ``history_input`` (``reward_mode: per_step``) the record is the only source. Never a reward of 0 for
   lack of frames (0 is a success's reward); ``last_reward_source`` says which rule served each env;
2. scores every environment's window in one model call: ``p̂``;
3. returns ``r = p̂ − 1``, anchored at terminal success: the call at which an environment first reports
   success gets 0 (the environment's outcome under ``p − 1``) and its later calls get 0, until ``dones``
   resets it (:func:`evta.rl.reward.step_reward`). Success is any of RLinf's flags in ``env_infos``,
   ``episode``, ``final_info`` and ``final_info.episode``: the cumulative ``success_once`` catches a success
   earlier in a chunk, of which RLinf passes only the last sub-step's instantaneous ``success``.

``reward.history_reward_assign: true`` is refused: RLinf would add each scored reward onto every step its
history covers, on top of the reward this model returns for each of them.

Config keys (under ``reward.model``): ``model_type: evta``, ``model_path`` (an evta checkpoint directory),
``steps_per_history_entry`` (env steps between two history entries; default: RLinf's
``actor.model.num_action_chunks``, read from the config the reward model's section belongs to),
``per_frame_history`` (default false; true: entries are env steps), ``history_buffers`` (RLinf's;
``history_size`` counts entries and must cover ``(w−1)·s/c+1`` of them), ``history_buffer_name``
(default: the first), ``obs_key_map`` (RLinf key -> evta key; default ``main_images -> main``,
``wrist_images -> wrist``, ``states -> state``, or ``states -> proprio`` for a checkpoint that reads the
robot's own state as ``proprio`` (observation set ``cameras+proprio``); only the keys the checkpoint reads are
mapped, the others are ignored), ``task_map`` (RLinf task description -> the instruction the checkpoint was trained with, e.g. RLinf's
MetaWorld "Push the puck to a goal" -> evta's "push the puck to the goal"; descriptions not in it are used as
sent), ``success_anchoring`` (default true), ``resize_images``
(default false: a frame size other than the checkpoint's is an error), ``device``.
See ``examples/rlinf/evta_reward.yaml`` and docs/INTEROP.md.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn

from evta.data.observations import PROPRIO_KEY
from evta.data.schema import spec_dtype
from evta.data.windows import window_indices
from evta.models.factory import observation_spec, shape_fits
from evta.models.scoring import BatchScorer, Job
from evta.rl.reward import step_reward

DEFAULT_KEY_MAP = {"main_images": "main", "wrist_images": "wrist", "states": "state"}
SUCCESS_KEYS = ("success_once", "success_at_end", "success")  # cumulative first (all are OR-ed)
# Where RLinf's config holds the policy's action-chunk length (the env worker reads actor.model, or
# rollout.model when it only evaluates): one history entry per chunk.
CHUNK_LENGTH_KEYS = ("actor.model.num_action_chunks", "rollout.model.num_action_chunks")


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


def _from_full_config(cfg: Any, dotted: str) -> Any:
    """``dotted`` in the whole RLinf config that ``cfg`` (its ``reward.model`` node) belongs to, else None."""
    root = cfg._get_root() if hasattr(cfg, "_get_root") else None
    if root is None or root is cfg:
        return None
    from omegaconf import OmegaConf

    return OmegaConf.select(root, dotted, default=None)


def _positive_int(value: Any, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{key}: must be a positive integer, got {value!r}")
    return int(value)


def steps_per_history_entry(cfg: Any) -> tuple[int | None, str]:
    """Env steps between two of RLinf's history entries, and the config key it came from.

    ``per_frame_history: true`` -> 1; else ``reward.model.steps_per_history_entry``; else RLinf's action-chunk
    length (:data:`CHUNK_LENGTH_KEYS`) from the full config; else ``(None, "")``.
    """
    explicit = _get(cfg, "steps_per_history_entry")
    if bool(_get(cfg, "per_frame_history", False)):
        if explicit is not None and explicit != 1:
            raise ValueError(f"reward.model.steps_per_history_entry: {explicit!r} contradicts "
                             "reward.model.per_frame_history: true (one entry per env step)")
        return 1, "reward.model.per_frame_history"
    if explicit is not None:
        key = "reward.model.steps_per_history_entry"
        return _positive_int(explicit, key), key
    return chunk_length(cfg)


def chunk_length(cfg: Any) -> tuple[int | None, str]:
    """RLinf's action-chunk length (:data:`CHUNK_LENGTH_KEYS`) from the full config, and its key; else
    ``(None, "")``."""
    for key in CHUNK_LENGTH_KEYS:
        value = _from_full_config(cfg, key)
        if value is not None:
            return _positive_int(value, key), key
    return None, ""


def to_numpy_frame(frame: Any, kind: str, dtype: str | None = None) -> np.ndarray:
    """One frame from RLinf (tensor or array; HWC or CHW; uint8 or float in [0, 1]) as evta expects a key of
    declared ``kind`` (:mod:`evta.data.schema`): a vector as float32, a depth image ``[H, W, 1]`` in its
    declared ``dtype`` (values as given), an image as uint8 RGB."""
    if isinstance(frame, torch.Tensor):
        frame = frame.detach().cpu().numpy()
    frame = np.asarray(frame)
    if kind == "vector":
        return frame.astype(np.float32).reshape(-1)
    if kind == "depth":
        if frame.ndim == 2:
            frame = frame[..., None]
        elif frame.ndim == 3 and frame.shape[0] == 1 and frame.shape[-1] != 1:
            frame = np.moveaxis(frame, 0, -1)
        return frame.astype(dtype or np.float32)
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
    """Per-env success this call from ``env_infos``: any of RLinf's flags, in any of its places.

    RLinf hands over the infos of a chunk's last sub-step only, so its instantaneous ``success`` misses a
    success earlier in the chunk; the cumulative ``success_once`` (under ``episode``, or under
    ``final_info.episode`` when the env was reset at the chunk's end) does not. Every flag found in
    ``env_infos``, ``episode``, ``final_info`` and ``final_info.episode`` is OR-ed.
    """
    infos = reward_input.get("env_infos")
    found = np.zeros(batch, dtype=bool)
    if not isinstance(infos, Mapping):
        return found
    final = infos.get("final_info") if isinstance(infos.get("final_info"), Mapping) else {}
    for info in (infos, infos.get("episode"), final, final.get("episode") if final else None):
        if not isinstance(info, Mapping):
            continue
        for key in SUCCESS_KEYS:
            flags = _flags(info.get(key), batch)
            if flags is not None:
                found |= flags
    return found


class EvtaRewardModel(_rlinf_base()):  # type: ignore[misc]
    """RLinf reward model: ``compute_reward(reward_input) -> r [B]`` with ``r = p̂ − 1`` anchored at success."""

    def __init__(self, cfg: Any, model: Any = None):
        super().__init__(cfg)
        if model is None:
            path = _get(cfg, "model_path")
            if not path:
                raise ValueError("reward.model.model_path: set it to an evta checkpoint directory "
                                 "(either backbone's save_pretrained)")
            from evta.models.factory import load_model

            model = load_model(path, device=str(_get(cfg, "device", "cpu")))
        self.model = model.eval()
        self.spec = observation_spec(model)
        self.window, self.stride = int(model.window), int(model.stride)
        self.steps_per_entry, source = self._entry_spacing(cfg)
        self.entry_stride = self.stride // self.steps_per_entry  # the window's stride in history entries
        self.history_entries = (self.window - 1) * self.entry_stride + 1
        defaults = dict(DEFAULT_KEY_MAP)
        if PROPRIO_KEY in self.spec and "state" not in self.spec:  # RLinf's states: the robot's own state
            defaults["states"] = PROPRIO_KEY
        key_map = {**defaults, **(_plain(_get(cfg, "obs_key_map")) or {})}
        self.key_map = {src: dst for src, dst in key_map.items() if dst in self.spec}
        missing = sorted(set(self.spec) - set(self.key_map.values()))
        if missing:
            obs_set = model.obs_set
            raise ValueError(f"reward.model.obs_key_map: no RLinf observation maps to the model's keys {missing} "
                             f"(map is {key_map}; the checkpoint's obs_set is {obs_set!r})")
        self.success_anchoring = bool(_get(cfg, "success_anchoring", True))
        self.task_map = {str(k).strip(): str(v) for k, v in (_plain(_get(cfg, "task_map")) or {}).items()}
        self.resize_images = bool(_get(cfg, "resize_images", False))
        if _from_full_config(cfg, "reward.history_reward_assign"):
            raise ValueError("reward.history_reward_assign: true adds each scored reward onto every step its "
                             "history covers, on top of the reward this model already returns for each of those "
                             "steps (r = p̂ − 1 at every step); set it to false")
        self._own_spacing(cfg)
        buffers = _plain(_get(cfg, "history_buffers")) or {}
        self.buffer_name = _get(cfg, "history_buffer_name") or next(iter(buffers), None)
        if self.buffer_name is not None:
            self._check_buffer(buffers, source)
        self.scorer = BatchScorer(self.model, max_batch=int(_get(cfg, "max_batch", 256)))
        self._succeeded: np.ndarray | None = None
        self._last_p: np.ndarray | None = None
        self._own_history: dict[int, collections.deque] = {}

    def _entry_spacing(self, cfg: Any) -> tuple[int, str]:
        steps, source = steps_per_history_entry(cfg)
        if self.window == 1:
            return 1, source or "window 1"  # a one-frame window has no timescale
        if steps is None:
            raise ValueError(
                "reward.model.steps_per_history_entry: not set, and the config has no "
                f"{' / '.join(CHUNK_LENGTH_KEYS)}. RLinf keeps one history entry per action chunk: set it to the "
                "policy's chunk length (e.g. steps_per_history_entry: ${actor.model.num_action_chunks}), or "
                "per_frame_history: true for an env worker that keeps every frame")
        if self.stride % steps:
            raise ValueError(
                f"{source}: {steps} env steps between history entries, but the checkpoint's window "
                f"(w={self.window}, s={self.stride}) needs a frame every {self.stride} env steps; a history of "
                f"one entry per {steps} steps does not hold them. Use an env worker that keeps every frame "
                "(reward.model.per_frame_history: true, as the paper authors' RLinf overlay does) or a "
                f"checkpoint whose stride is a multiple of {steps}")
        return steps, source

    def _own_spacing(self, cfg: Any) -> None:
        """The spacing of the frames the plug-in records itself: the current observation of each call.

        RLinf calls the reward model once per action chunk and puts that call's observation into its history,
        so with a stock history the record is the history itself, kept whatever ``input_interval`` says. With a
        per-frame history calls lie a chunk apart; the record serves a window only when the stride is a
        multiple of the chunk length (``own_stride`` is None otherwise).
        """
        per_frame = bool(_get(cfg, "per_frame_history", False)) and self.window > 1
        steps = self.steps_per_entry
        if per_frame:
            steps = chunk_length(cfg)[0]
        self.steps_per_call = steps
        self.own_stride = None if steps is None or self.stride % steps else max(self.stride // steps, 1)
        if self.window == 1:
            self.own_stride = 1
        self.own_entries = (self.window - 1) * self.own_stride + 1 if self.own_stride else 1

    def _check_buffer(self, buffers: dict[str, Any], source: str) -> None:
        key = f"reward.model.history_buffers.{self.buffer_name}"
        buffer = buffers.get(self.buffer_name)
        if buffer is None:
            raise ValueError(f"reward.model.history_buffer_name: {self.buffer_name!r} is not one of "
                             f"history_buffers {sorted(buffers)}")
        size = buffer.get("history_size")
        if size is not None and int(size) < self.history_entries:
            per = f"{self.steps_per_entry} env steps each ({source})" if self.steps_per_entry > 1 else "one per step"
            raise ValueError(f"{key}.history_size: {size} entries, but a window (w={self.window}, s={self.stride} "
                             f"env steps) spans {self.history_entries} entries of {per}")
        # RLinf's default input_interval is history_size: most calls then carry no history for an env, and at
        # done with input_on_done only the entries since the last scored call. Both are served from the
        # plug-in's own record of the calls, unless that record cannot hold a window (per-frame history with a
        # stride that is not a multiple of the chunk length): then a done-time partial history is refused.
        interval = int(buffer.get("input_interval") or size or 1)
        if interval > 1 and buffer.get("input_on_done") and self.own_stride is None:
            raise ValueError(f"{key}.input_on_done: with input_interval {interval} and a per-frame history, RLinf "
                             "sends at done only the entries since the last scored one, fewer than a window, and "
                             f"calls {self.steps_per_call or 'an unknown number of'} env steps apart cannot serve "
                             f"a stride of {self.stride}; use input_interval: 1 or input_on_done: false")
        keys = buffer.get("history_keys")
        if keys is not None:
            absent = sorted(k for k in self.key_map if k not in keys)
            if absent:
                raise ValueError(f"{key}.history_keys: add {absent} (the model reads {sorted(self.spec)})")

    def forward(self, input_data: Any, labels: Any = None) -> dict[str, Any]:
        raise NotImplementedError("EvtaRewardModel is inference-only inside RLinf; train with `evta train` "
                                  "(or evta.training.loop.train) and point model_path at the checkpoint")

    @property
    def model_type(self) -> str:
        return "evta"

    # ------------------------------------------------------------------ windows
    def _frames(self, frames: list[Any], key: str, where: str) -> np.ndarray:
        spec = self.spec[key]
        array = np.stack([to_numpy_frame(f, spec["kind"], spec_dtype(spec)) for f in frames])
        if not shape_fits(array.shape[1:], spec["shape"]):
            if spec["kind"] == "image" and self.resize_images and None not in spec["shape"][:2]:
                tensor = torch.from_numpy(array).permute(0, 3, 1, 2).float()
                tensor = nn.functional.interpolate(tensor, size=tuple(spec["shape"][:2]), mode="bilinear",
                                                   antialias=True, align_corners=False)
                array = tensor.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
            else:
                raise ValueError(f"{where}: frames of shape {list(array.shape[1:])}, the checkpoint reads "
                                 f"{spec['shape']} (set reward.model.resize_images: true to resize images)")
        return array

    def _missing_keys_error(self, where: str, have: Any) -> ValueError:
        needs = ", ".join(f"{dst!r} from RLinf's {src!r}" for src, dst in sorted(self.key_map.items()))
        return ValueError(f"{where}: the checkpoint reads {needs}, but the env sent {sorted(have)}; map the keys "
                          "the env provides with reward.model.obs_key_map, or train on observations the env has")

    def _history_entries(self, reward_input: Mapping[str, Any], batch: int) -> list[dict[str, list[Any]]]:
        """Per env: the entries RLinf's history buffer sent this call (oldest first), ``{}`` where it sent none."""
        history_input = reward_input.get("history_input")
        out: list[dict[str, list[Any]]] = [{} for _ in range(batch)]
        if not history_input or self.buffer_name is None or self.buffer_name not in history_input:
            return out  # off-interval for every env, or no history (per_step mode)
        buffer = history_input[self.buffer_name]
        absent = sorted(set(self.key_map) - set(buffer))
        if absent:
            raise self._missing_keys_error(f"reward_input['history_input'][{self.buffer_name!r}]", buffer)
        for env in range(batch):
            per_env = {src: list(buffer[src][env])[-self.history_entries:] for src in self.key_map}
            if min(len(v) for v in per_env.values()) > 0:
                out[env] = per_env
        return out

    def _record_calls(self, reward_input: Mapping[str, Any], batch: int) -> bool:
        """Append each env's current observation to the plug-in's own record; False if it was not sent."""
        if any(src not in reward_input for src in self.key_map):
            return False
        for env in range(batch):
            queue = self._own_history.setdefault(env, collections.deque(maxlen=self.own_entries))
            queue.append({src: reward_input[src][env] for src in self.key_map})
        return True

    def _batch_size(self, reward_input: Mapping[str, Any]) -> int:
        tasks = reward_input.get("task_descriptions")
        for src in self.key_map:
            if src in reward_input:
                return len(reward_input[src])
        history = (reward_input.get("history_input") or {}).get(self.buffer_name) if self.buffer_name else None
        if history:
            return len(next(iter(history.values())))
        if tasks is not None:
            return len(tasks)
        raise self._missing_keys_error("reward_input", reward_input)

    # ------------------------------------------------------------------ the interface
    @torch.no_grad()
    def compute_reward(self, observations: Mapping[str, Any], task_descriptions: list[str] | None = None
                       ) -> torch.Tensor:
        """``r = p̂ − 1`` per env, anchored at success. Where each env's window comes from, in order:

        1. the history RLinf sent (``history_input``) when it holds a whole window;
        2. else the plug-in's own record of the calls' observations, when it reaches further back than what
           RLinf sent (off-interval steps, ``min_history_size``, the partial history sent at done): with a
           stock history this is the window RLinf would send at ``input_interval: 1``;
        3. else what RLinf sent, left-padded;
        4. else (a per-frame history off its interval) the last p̂ scored in the env's current episode;
        5. else (nothing scored yet in this episode) p̂ on the newest observation alone, left-padded as the
           first window of an episode is.

        Never a reward of 0 for lack of frames: 0 is the reward of a success. ``last_reward_source`` says which
        rule served each env.
        """
        batch = self._batch_size(observations)
        tasks = task_descriptions if task_descriptions is not None else observations.get("task_descriptions")
        if tasks is None or len(tasks) != batch:
            raise ValueError(f"reward_input['task_descriptions']: need one task per environment ({batch}), got "
                             f"{None if tasks is None else len(tasks)}")
        if self._succeeded is None or len(self._succeeded) != batch:
            self._succeeded = np.zeros(batch, dtype=bool)
            self._last_p = np.full(batch, np.nan, dtype=np.float32)
        sent = self._history_entries(observations, batch)
        recorded = self._record_calls(observations, batch)
        if not recorded and "history_input" not in observations:
            raise self._missing_keys_error("reward_input (no history_input)", observations)
        window_span = (self.window - 1) * self.stride
        jobs, valid, sources = [], [], [""] * batch
        for env in range(batch):
            task = str(tasks[env] or "").strip()
            task = self.task_map.get(task, task)
            if not task.strip():
                raise ValueError(f"reward_input['task_descriptions'][{env}]: empty; the model is conditioned on "
                                 "the task text")
            own = list(self._own_history.get(env, ()))
            span_sent = min((len(next(iter(sent[env].values()))) - 1) * self.steps_per_entry, window_span) \
                if sent[env] else -1
            span_own = min((len(own) - 1) * self.steps_per_call, window_span) \
                if own and self.own_stride is not None else -1
            if span_sent < 0 and span_own < 0 and np.isfinite(self._last_p[env]):
                sources[env] = "held"
                continue
            if span_sent >= window_span or (span_sent >= 0 and span_sent >= span_own):
                history, stride, sources[env] = sent[env], self.entry_stride, "history"
            elif span_own >= 0:
                history, stride, sources[env] = ({src: [f[src] for f in own] for src in self.key_map},
                                                 self.own_stride, "own record")
            elif own:
                history, stride, sources[env] = {src: [own[-1][src]] for src in self.key_map}, 1, "newest frame"
            else:
                raise self._missing_keys_error(f"env {env}: no history and no current observation", observations)
            obs = {self.key_map[src]: self._frames(frames, self.key_map[src], f"env {env}: {src!r}")
                   for src, frames in history.items()}
            last = len(next(iter(obs.values()))) - 1
            jobs.append(Job(task=task, observations=obs, indices=window_indices([last], self.window, stride)))
            valid.append(env)
        for env, result in zip(valid, self.scorer.score(jobs) if jobs else []):
            self._last_p[env] = float(result[0])
        p = self._last_p.copy()
        success = env_success(observations, batch) if self.success_anchoring else np.zeros(batch, bool)
        rewards = np.array([step_reward(float(p[env]), bool(success[env]), bool(self._succeeded[env]))
                            for env in range(batch)], dtype=np.float32)
        self._succeeded |= success
        done = _flags(observations.get("dones"), batch)
        if done is not None:
            self._succeeded[done] = False
            self._last_p[done] = np.nan
            for env in np.flatnonzero(done):
                self._own_history.pop(int(env), None)
        self.last_success_probability = p
        self.last_reward_source = sources
        return torch.from_numpy(rewards)


def register_with_rlinf(name: str = "evta") -> type[EvtaRewardModel]:
    """Make RLinf's ``get_reward_model_class(name)`` return :class:`EvtaRewardModel`; returns the class.

    RLinf's ``reward_model_registry`` maps a model type to the class itself (the worker calls
    ``reward_cls(cfg.reward.model)``). A registry that cannot be written (a read-only mapping) is left as it
    is and ``get_reward_model_class`` is wrapped instead, in RLinf's reward package and in its reward worker
    module if that is already imported. Call it in the process that builds the reward worker's model (RLinf's
    workers are separate Ray processes), or add ``"evta": EvtaRewardModel`` to the registry in
    ``rlinf/models/embodiment/reward/__init__.py``.
    """
    import sys

    try:
        import rlinf.models.embodiment.reward as rlinf_reward
    except ImportError as exc:
        raise RuntimeError(f"RLinf's reward package cannot be imported ({exc}): install RLinf "
                           "(https://github.com/RLinf/RLinf)") from exc
    registry = rlinf_reward.reward_model_registry
    present = registry.get(name)
    if present is not None and present is not EvtaRewardModel:
        raise ValueError(f"RLinf's reward_model_registry already maps {name!r} to {present!r}; pick another name")
    try:
        registry[name] = EvtaRewardModel
        return EvtaRewardModel
    except TypeError:  # e.g. a MappingProxyType: resolve our name before RLinf's lookup instead
        pass
    lookup = rlinf_reward.get_reward_model_class
    if getattr(lookup, "_evta_names", None) is not None:
        lookup._evta_names.add(name)
        return EvtaRewardModel

    def get_reward_model_class(reward_model_type: str):
        if reward_model_type in get_reward_model_class._evta_names:
            return EvtaRewardModel
        return lookup(reward_model_type)

    get_reward_model_class._evta_names = {name}
    rlinf_reward.get_reward_model_class = get_reward_model_class
    worker = sys.modules.get("rlinf.workers.reward.reward_worker")  # it imported the function by name
    if worker is not None and getattr(worker, "get_reward_model_class", None) is lookup:
        worker.get_reward_model_class = get_reward_model_class
    return EvtaRewardModel
