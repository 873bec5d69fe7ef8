"""The declared observation schema: what each observation key of an episode (and a store) holds.

Each key is declared once, where data enters evta (collection, :mod:`evta.envs`, the importers in
:mod:`evta.data.io`), as a :class:`Feature` of one of three kinds:

* ``image``: a camera image ``[H, W, C]`` (``C`` channels, uint8 by default), read as ``value / scale``
  in ``[0, 1]`` (``scale`` 255 for uint8);
* ``depth``: a one-channel depth image ``[H, W, 1]``, float32/float16 (e.g. metres) or uint16 (e.g.
  millimetres), read as ``value / scale``;
* ``vector``: a state vector ``[D]`` (float32).

The store records the schema of every episode (the index's ``schema`` and the episode file's header), and
every reader takes the kind from there: the model builds its encoders from it, the server validates
requests by it, the exporters choose their layout by it. A key with no declaration (an episode built by
hand, a store written before schemas were recorded) is inferred exactly as evta always did: a
``[T+1, H, W, C]`` array is an image, a ``[T+1, D]`` array a vector (:func:`infer_feature`).

``Feature.spec()`` is the compact form a model's ``obs_spec`` and a store record's ``spec`` hold: ``kind``
and ``shape``, plus ``dtype``/``scale`` where they differ from the kind's default, so that specs (and
checkpoints) written before schemas existed read the same.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

IMAGE, DEPTH, VECTOR = "image", "depth", "vector"
KINDS = (IMAGE, DEPTH, VECTOR)
PIXEL_KINDS = (IMAGE, DEPTH)
"""Kinds rendered by a camera: a model reads them with an image encoder, ``cameras`` observation sets read them."""

_DTYPES = {IMAGE: ("uint8",), DEPTH: ("float32", "float16", "uint16"), VECTOR: ("float32",)}
_DEFAULT_DTYPE = {IMAGE: "uint8", DEPTH: "float32", VECTOR: "float32"}
_INTEGER_SCALE = {"uint8": 255.0, "uint16": 65535.0}


def default_scale(kind: str, dtype: str) -> float | None:
    """What maps a pixel kind's values to ``[0, 1]`` unless declared otherwise (None for vectors)."""
    if kind not in PIXEL_KINDS:
        return None
    return _INTEGER_SCALE.get(dtype, 1.0)


class SchemaError(ValueError):
    """A declaration that is not a valid feature (unknown kind, wrong channel count or dtype)."""


@dataclasses.dataclass(frozen=True)
class Feature:
    """One observation key's declaration: kind, per-frame shape (no time axis), dtype and pixel scale."""

    kind: str
    shape: tuple[int, ...]
    dtype: str = ""
    """numpy dtype name; empty: the kind's default (uint8 images, float32 depth and vectors)."""
    scale: float | None = None
    """Pixel kinds: the value that maps to 1.0 (values are read as ``value / scale``); None: the default
    (255 for uint8, 65535 for uint16, 1.0 for float). Vectors have none."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise SchemaError(f"kind must be one of {list(KINDS)}, got {self.kind!r}")
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        dtype = self.dtype or _DEFAULT_DTYPE[self.kind]
        if dtype not in _DTYPES[self.kind]:
            raise SchemaError(f"a {self.kind} is {' or '.join(_DTYPES[self.kind])}, not {dtype}")
        object.__setattr__(self, "dtype", dtype)
        want_dims = 1 if self.kind == VECTOR else 3
        if len(self.shape) != want_dims or min(self.shape, default=0) < 1:
            layout = "[D]" if self.kind == VECTOR else "[H, W, C]"
            raise SchemaError(f"a {self.kind}'s per-frame shape is {layout} with positive sizes, got {list(self.shape)}")
        if self.kind == DEPTH and self.shape[-1] != 1:
            raise SchemaError(f"a depth image has one channel ([H, W, 1]), got shape {list(self.shape)}")
        if self.kind == VECTOR:
            if self.scale is not None:
                raise SchemaError("a vector has no pixel scale")
            return
        scale = default_scale(self.kind, dtype) if self.scale is None else float(self.scale)
        if not math.isfinite(scale) or scale <= 0:
            raise SchemaError(f"scale must be a positive number, got {self.scale!r}")
        object.__setattr__(self, "scale", scale)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def image(cls, height: int, width: int, channels: int = 3) -> Feature:
        return cls(IMAGE, (height, width, channels))

    @classmethod
    def depth(cls, height: int, width: int, dtype: str = "float32", scale: float | None = None) -> Feature:
        return cls(DEPTH, (height, width, 1), dtype, scale)

    @classmethod
    def vector(cls, dim: int) -> Feature:
        return cls(VECTOR, (dim,))

    # ------------------------------------------------------------------ reading
    @property
    def is_pixels(self) -> bool:
        return self.kind in PIXEL_KINDS

    @property
    def channels(self) -> int:
        """Channels of a pixel kind (the last axis); a vector's dimension."""
        return self.shape[-1]

    def spec(self) -> dict[str, Any]:
        """The compact spec ``{"kind", "shape"}`` (plus ``dtype``/``scale`` where not the kind's default)."""
        out: dict[str, Any] = {"kind": self.kind, "shape": list(self.shape)}
        if self.dtype != _DEFAULT_DTYPE[self.kind]:
            out["dtype"] = self.dtype
        if self.is_pixels and self.scale != default_scale(self.kind, self.dtype):
            out["scale"] = self.scale
        return out

    def to_dict(self) -> dict[str, Any]:
        """Every field spelled out (what a store records)."""
        out: dict[str, Any] = {"kind": self.kind, "shape": list(self.shape), "dtype": self.dtype}
        if self.is_pixels:
            out["scale"] = self.scale
        return out

    @classmethod
    def from_dict(cls, entry: Mapping[str, Any]) -> Feature:
        """A feature from :meth:`spec` or :meth:`to_dict` output (a model's ``obs_spec`` entry, a store record)."""
        return cls(str(entry.get("kind")), tuple(entry.get("shape", ())), str(entry.get("dtype") or ""),
                   entry.get("scale"))

    def problem(self, array: np.ndarray) -> str | None:
        """Why ``array`` (``[T+1, *shape]``) does not hold this feature's frames; None if it does."""
        if array.ndim != len(self.shape) + 1:
            return f"declared a {self.kind} {_layout(self)}, got shape {array.shape}"
        if self.kind == IMAGE:
            if array.dtype != np.uint8:
                return f"images must be uint8, got {array.dtype}"
            if array.shape[-1] != self.channels or array.shape[1] < 1 or array.shape[2] < 1:
                return f"images must be [T+1, H, W, {self.channels}], got shape {array.shape}"
        elif self.kind == DEPTH:
            if array.dtype != np.dtype(self.dtype):
                return f"declared a {self.dtype} depth image, got {array.dtype}"
            if array.shape[-1] != 1:
                return f"depth images must be [T+1, H, W, 1], got shape {array.shape}"
        else:
            if array.dtype != np.float32:
                return f"state vectors must be float32, got {array.dtype}"
            if array.shape[1] < 1:
                return f"state vectors must be [T+1, D] with D >= 1, got shape {array.shape}"
        if tuple(array.shape[1:]) != self.shape:
            return f"declared per-frame shape {list(self.shape)}, got {list(array.shape[1:])}"
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            bad = int(np.argwhere(~np.isfinite(array.reshape(array.shape[0], -1)))[0][0])
            return f"contains NaN or inf (first at frame {bad})"
        return None


def spec_dtype(entry: Mapping[str, Any]) -> str:
    """The stored dtype a compact spec entry declares (its ``dtype``, else its kind's default)."""
    return str(entry.get("dtype") or _DEFAULT_DTYPE.get(str(entry.get("kind")), "float32"))


def _layout(feature: Feature) -> str:
    return "[T+1, D]" if feature.kind == VECTOR else "[T+1, H, W, C]"


def infer_feature(array: np.ndarray) -> Feature | None:
    """The feature evta reads an undeclared array as, by its rank alone (as before schemas were declared):
    ``[T+1, H, W, C]`` a uint8 RGB image ``[H, W, 3]``, ``[T+1, D]`` a float32 vector, None for any other
    rank. Nothing else is checked here; :meth:`Feature.problem` reports an array that does not fit."""
    if array.ndim == 4:
        return Feature(IMAGE, (max(int(array.shape[1]), 1), max(int(array.shape[2]), 1), 3))
    if array.ndim == 2:
        return Feature(VECTOR, (max(int(array.shape[1]), 1),))
    return None


class ObservationSchema(dict):
    """``{key: Feature}`` of one episode or store, keys sorted."""

    def __init__(self, features: Mapping[str, Feature] | Iterable[tuple[str, Feature]] = ()):
        items = dict(features)
        super().__init__(sorted(items.items()))
        for key, feature in self.items():
            if not isinstance(feature, Feature):
                raise SchemaError(f"observation {key!r}: a schema holds Feature declarations, got "
                                  f"{type(feature).__name__}")

    @classmethod
    def from_dict(cls, data: Mapping[str, Mapping[str, Any]], where: str = "schema") -> ObservationSchema:
        features = {}
        for key, entry in data.items():
            try:
                features[key] = Feature.from_dict(entry)
            except (SchemaError, TypeError, ValueError) as exc:
                raise SchemaError(f"{where}: observation {key!r}: {exc}") from exc
        return cls(features)

    @classmethod
    def from_spec(cls, spec: Mapping[str, Mapping[str, Any]], where: str = "spec") -> ObservationSchema:
        """The schema a compact spec (a store record written before schemas, a model's ``obs_spec``) declares."""
        return cls.from_dict(spec, where)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {k: f.to_dict() for k, f in self.items()}

    def spec(self) -> dict[str, dict[str, Any]]:
        return {k: f.spec() for k, f in self.items()}

    def keys_of(self, *kinds: str) -> list[str]:
        return [k for k, f in self.items() if f.kind in kinds]

    @property
    def pixel_keys(self) -> list[str]:
        return self.keys_of(*PIXEL_KINDS)

    def restrict(self, keys: Iterable[str]) -> ObservationSchema:
        keys = set(keys)
        return ObservationSchema({k: f for k, f in self.items() if k in keys})


def schema_for(observations: Mapping[str, np.ndarray],
               declared: Mapping[str, Feature] | None = None) -> ObservationSchema:
    """The schema of ``observations``: each key's declaration from ``declared``, else inferred
    (:func:`infer_feature`); keys that are neither (not an array, or a rank of no kind) are left out."""
    features = {}
    for key, value in observations.items():
        feature = declared.get(key) if declared else None
        if feature is None and isinstance(value, np.ndarray):
            feature = infer_feature(value)
        if feature is not None:
            features[key] = feature
    return ObservationSchema(features)
