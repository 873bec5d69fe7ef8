"""One rollout, and the one place that says what a valid rollout is.

An episode holds every observation ``o_0 … o_T`` of one rollout (the last one included), a task string,
the terminal outcome and the terminal target ``z`` (1.0 success, 0.0 failure, or a soft value in [0, 1)
for a failure after augmentation). Observations are a dict of named arrays with a leading time axis:

* camera images: ``uint8 [T+1, H, W, 3]``
* depth images: ``[T+1, H, W, 1]`` (float32/float16 or uint16), when declared
* state vectors: ``float32 [T+1, D]``

What each key holds is its declared :class:`~evta.data.schema.Feature` (``schema``, given where the data
enters evta and kept by the store); a key without one is inferred from its rank as before declarations
existed (:func:`evta.data.schema.infer_feature`).

``frame_skip`` says how many environment steps lie between two stored observations (1 = every step).
Collection may store only every k-th step when only the model's stride is needed; the window protocol
then walks ``stride // frame_skip`` stored frames at a time. The gaps do not depend on the outcome: a
failure at the step cap ends on a stored step (the cap is a multiple of k), and an episode that first
succeeds between two stored steps runs on to the next stored step, which is its last frame.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from evta.data.schema import PIXEL_KINDS, Feature, ObservationSchema, infer_feature, schema_for


class EpisodeError(ValueError):
    """An episode that breaks the protocol. The message names the episode and the field."""


def observation_kind(array: np.ndarray) -> str:
    """The kind an *undeclared* array is read as: ``"image"`` for ``[T+1, H, W, C]``, ``"vector"`` for
    ``[T+1, D]``, ``"invalid"`` otherwise. Code holding an episode reads ``episode.schema[key].kind``."""
    feature = infer_feature(array)
    return feature.kind if feature is not None else "invalid"


@dataclasses.dataclass
class Episode:
    task: str
    observations: dict[str, np.ndarray]
    success: bool
    target: float | None = None
    actions: np.ndarray | None = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    frame_skip: int = 1
    name: str | None = None
    schema: ObservationSchema | Mapping[str, Feature] | None = None
    """Each observation key's declared feature; keys it lacks are inferred from their rank (declarations of
    keys the episode does not hold are dropped). After construction: the schema of every key."""

    def __post_init__(self) -> None:
        if self.target is None:
            self.target = 1.0 if bool(self.success) else 0.0
        self.validate()

    # ------------------------------------------------------------------ validation
    def _where(self) -> str:
        label = self.name or self.meta.get("episode_id") or self.meta.get("seed")
        return f"episode {label!r}" if label is not None else "episode"

    def _fail(self, field: str, problem: str) -> None:
        raise EpisodeError(f"{self._where()}: field {field!r}: {problem}")

    def validate(self) -> None:
        """Raise :class:`EpisodeError` naming the episode and field of the first problem found."""
        if not isinstance(self.task, str) or not self.task.strip():
            self._fail("task", "must be a non-empty string")
        if not isinstance(self.success, (bool, np.bool_)):
            self._fail("success", f"must be a bool, got {type(self.success).__name__}")
        self.success = bool(self.success)
        try:
            target = float(self.target)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            self._fail("target", f"must be a number in [0, 1], got {self.target!r}")
        if not math.isfinite(target) or not 0.0 <= target <= 1.0:
            self._fail("target", f"must be in [0, 1], got {self.target!r}")
        if self.success and target != 1.0:
            self._fail("target", f"a successful episode has target 1.0, got {target}")
        self.target = target
        if not isinstance(self.frame_skip, (int, np.integer)) or self.frame_skip < 1:
            self._fail("frame_skip", f"must be a positive integer, got {self.frame_skip!r}")
        if not isinstance(self.observations, Mapping) or not self.observations:
            self._fail("observations", "no observations: give at least one camera or state array")
        length = None
        declared = self.schema if isinstance(self.schema, Mapping) else None
        for key, value in self.observations.items():
            field = f"observations[{key!r}]"
            if not isinstance(key, str) or not key:
                self._fail("observations", f"keys must be non-empty strings, got {key!r}")
            if not isinstance(value, np.ndarray):
                self._fail(field, f"must be a numpy array, got {type(value).__name__}")
            feature = declared.get(key) if declared else None
            if feature is not None and not isinstance(feature, Feature):
                self._fail(field, f"its schema entry must be a Feature, got {type(feature).__name__}")
            feature = feature or infer_feature(value)
            if feature is None:
                self._fail(field, f"must be [T+1, H, W, 3] (image) or [T+1, D] (vector), got shape {value.shape}")
            problem = feature.problem(value)
            if problem is not None:
                self._fail(field, problem)
            if value.shape[0] == 0:
                self._fail(field, "zero length: an episode has at least one observation")
            if length is None:
                length = value.shape[0]
            elif value.shape[0] != length:
                first = next(iter(self.observations))
                self._fail(field, f"has {value.shape[0]} frames but {first!r} has {length}")
        self.schema = schema_for(self.observations, declared)
        if self.actions is not None:
            if not isinstance(self.actions, np.ndarray) or self.actions.ndim != 2:
                self._fail("actions", "must be a float array [T, A]")
            if self.actions.dtype != np.float32:
                self._fail("actions", f"must be float32, got {self.actions.dtype}")
            if self.frame_skip == 1 and self.actions.shape[0] != length - 1:
                self._fail("actions", f"has {self.actions.shape[0]} steps but there are {length} observations "
                           f"(expected {length - 1})")
            if not np.isfinite(self.actions).all():
                self._fail("actions", "contains NaN or inf")

    # ------------------------------------------------------------------ accessors
    @property
    def num_frames(self) -> int:
        """Stored observations (``T+1`` when every step is stored)."""
        return int(next(iter(self.observations.values())).shape[0])

    @property
    def image_keys(self) -> list[str]:
        """The RGB camera keys (kind ``image``)."""
        return self.schema.keys_of("image")

    @property
    def pixel_keys(self) -> list[str]:
        """Every camera key: images and depth images."""
        return self.schema.keys_of(*PIXEL_KINDS)

    @property
    def vector_keys(self) -> list[str]:
        return self.schema.keys_of("vector")

    def spec(self) -> dict[str, dict[str, Any]]:
        """Observation spec ``{key: {"kind", "shape"}}`` (shape without the time axis; plus ``dtype`` and
        ``scale`` where a declaration differs from its kind's default, :meth:`evta.data.schema.Feature.spec`)."""
        return self.schema.spec()

    def reversed(self) -> Episode:
        """The same frames presented in reverse time (for VROC)."""
        return dataclasses.replace(
            self, observations={k: v[::-1].copy() for k, v in self.observations.items()}, actions=None)

    def with_target(self, target: float) -> Episode:
        return dataclasses.replace(self, target=float(target))
