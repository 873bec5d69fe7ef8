"""What a model sees: a named observation set, resolved against an episode's observation spec.

An episode (and a store) keeps every observation it was recorded with; the *observation set* chosen at
training says which of those keys a model reads, and is recorded in the model's config:

* ``cameras+proprio`` (the default): every camera image plus the robot's own state, the vector
  ``"proprio"`` (MetaWorld: ``state[0:4]``, hand position and gripper opening);
* ``cameras``: the camera images only (the paper's setting);
* ``privileged``: every stored key, e.g. MetaWorld's 39-d ``"state"`` with object and goal poses that a
  real robot does not observe — a reference setting, never the default.

A spec is ``{key: {"kind": "image"|"depth"|"vector", "shape": [...]}}`` as :meth:`evta.data.episode.Episode.spec`
and the store index give it (the compact form of the declared schema, :mod:`evta.data.schema`; "the camera
images" are the keys of a pixel kind, RGB or depth). No set adds a clock: no step counter, time or episode length reaches a
model from here (a key that carries one, like the synthetic random walk's time feature, is the data's).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from evta.data.schema import PIXEL_KINDS

OBS_SETS = ("cameras+proprio", "cameras", "privileged")
DEFAULT_OBS_SET = "cameras+proprio"
RENAMED = {"state": "privileged", "images": "cameras"}
"""Names ``evta rler --obs`` took before observation sets had names, and the set each is now."""
PROPRIO_KEY = "proprio"
"""The vector key of the robot's own state (proprioception) that ``cameras+proprio`` reads."""

Spec = Mapping[str, Mapping[str, Any]]


def check_obs_set(name: str, field: str = "obs_set") -> str:
    """``name`` if it is a known observation set; a ValueError naming ``field`` otherwise."""
    if name not in OBS_SETS:
        hint = ""
        if name in RENAMED:
            hint = f" ({name!r} is now {RENAMED[name]!r})"
        raise ValueError(f"{field}: unknown observation set {name!r}{hint}; choose one of {list(OBS_SETS)}")
    return name


def _image_keys(spec: Spec) -> list[str]:
    return sorted(k for k, v in spec.items() if v.get("kind") in PIXEL_KINDS)


def _describe(spec: Spec) -> str:
    parts = [f"{k} ({v.get('kind')} {list(v.get('shape', []))})" for k, v in sorted(spec.items())]
    return "[" + ", ".join(parts) + "]" if parts else "no observations"


def _problem(spec: Spec, obs_set: str) -> str | None:
    """Why ``obs_set`` cannot be read from ``spec`` (None if it can)."""
    if not spec:
        return "there are no observations"
    if obs_set == "cameras" and not _image_keys(spec):
        return "it reads the camera images and there are none"
    if obs_set == "cameras+proprio":
        if PROPRIO_KEY not in spec:
            return f"it reads the camera images and the robot's own state {PROPRIO_KEY!r}, which is missing"
        if spec[PROPRIO_KEY].get("kind") != "vector":
            return f"{PROPRIO_KEY!r} must be a state vector, got a {spec[PROPRIO_KEY].get('kind')}"
    return None


def readable_sets(spec: Spec) -> list[str]:
    """The observation sets that can be read from ``spec``, in :data:`OBS_SETS` order."""
    return [name for name in OBS_SETS if _problem(spec, name) is None]


def obs_set_hint(spec: Spec) -> str:
    """What would read these keys: the other sets that can, and how to get the default one."""
    sets = readable_sets(spec)
    options = []
    if "cameras" in sets:
        options.append("obs_set='cameras' (the camera images only)")
    if "privileged" in sets:
        options.append("obs_set='privileged' (every key, simulator state included)")
    if PROPRIO_KEY not in spec:
        options.append(f"a {PROPRIO_KEY!r} vector with the robot's own state in the episodes (MetaWorld: state[0:4])")
    return " or ".join(options)


def select_spec(spec: Spec, obs_set: str = DEFAULT_OBS_SET, where: str = "episode") -> dict[str, dict[str, Any]]:
    """The part of ``spec`` that ``obs_set`` reads (keys sorted). ``where`` names the episode (or store
    file and episode) in the error raised when the set is unknown or cannot be read from ``spec``."""
    check_obs_set(obs_set)
    problem = _problem(spec, obs_set)
    if problem is not None:
        raise ValueError(f"{where}: field 'observations': obs_set {obs_set!r} cannot be read: {problem} (the "
                         f"episode has {_describe(spec)}); use {obs_set_hint(spec)}")
    if obs_set == "privileged":
        keys = sorted(spec)
    else:
        keys = _image_keys(spec) + ([PROPRIO_KEY] if obs_set == "cameras+proprio" else [])
    return {k: {**spec[k], "shape": list(spec[k]["shape"])} for k in sorted(keys)}


def select_keys(spec: Spec, obs_set: str = DEFAULT_OBS_SET, where: str = "episode") -> list[str]:
    """The observation keys ``obs_set`` reads from ``spec`` (sorted); see :func:`select_spec`."""
    return list(select_spec(spec, obs_set, where))


def infer_obs_set(spec: Spec) -> str:
    """The narrowest set that reads exactly ``spec``: ``cameras`` (images only), ``cameras+proprio`` (images
    plus ``proprio``, or ``proprio`` alone), else ``privileged``. Used for checkpoints written before
    observation sets were recorded."""
    for name in ("cameras", "cameras+proprio"):
        if _problem(spec, name) is None and set(select_spec(spec, name)) == set(spec):
            return name
    return "privileged"


def check_spec_matches(spec: Spec, obs_set: str, field: str = "obs_spec") -> None:
    """Raise unless ``obs_set`` reads exactly the keys of ``spec`` (a model's own spec and set agree)."""
    check_obs_set(obs_set)
    wanted = select_spec(spec, obs_set, where=field)
    extra = sorted(set(spec) - set(wanted))
    if extra:
        raise ValueError(f"{field}: keys {extra} are not part of obs_set {obs_set!r} (it reads {sorted(wanted)}); "
                         f"use obs_set='privileged' to read every key")


def missing_key_error(where: str, key: str, have: Spec, obs_set: str | None) -> ValueError:
    """The error for an episode that lacks a key a model reads (extra keys are never an error)."""
    message = f"{where}: field 'observations': the model reads {key!r}, which the episode lacks (it has {sorted(have)})"
    if obs_set is not None:
        message += f"; the model's obs_set is {obs_set!r}, a model for these episodes needs {obs_set_hint(have)}"
    return ValueError(message)


def select_observations(episode: Any, obs_set: str = DEFAULT_OBS_SET, where: str | None = None) -> Any:
    """The episode with only the observations ``obs_set`` reads (arrays shared, not copied)."""
    keys = select_keys(episode.spec(), obs_set, where or episode._where())
    return dataclasses.replace(episode, observations={k: episode.observations[k] for k in keys})
