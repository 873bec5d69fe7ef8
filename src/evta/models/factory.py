"""One way to load a model directory, whichever backbone wrote it: :func:`load_model`.

A directory written by :meth:`RewardModel.save_pretrained <evta.models.reward_model.RewardModel.save_pretrained>`
holds ``model.safetensors``; one written by :meth:`Qwen3VLRewardModel.save_pretrained
<evta.models.qwen3vl.Qwen3VLRewardModel.save_pretrained>` holds ``adapter.safetensors``. Both also write a
``config.json`` whose ``format`` names the kind; the weights file decides, ``config.json`` breaks a tie
(and names the kind of a directory whose weights file is gone, so that loader says which file is missing).

:func:`observation_spec` tells what a loaded model reads, for code that validates or renders observations
before they reach the model (the server, the RL environments).

Importing this module does not import torch; loading does.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from evta.models.base import SuccessModel

__all__ = ["SMALL", "QWEN3VL", "checkpoint_kind", "load_model", "observation_spec", "shape_fits"]

SMALL, QWEN3VL = "small", "qwen3-vl"
# kind -> (weights file, checkpoint format in its header and config.json); the loaders define both.
_KINDS = {SMALL: ("model.safetensors", "evta-reward-model"), QWEN3VL: ("adapter.safetensors", "evta-qwen3vl-reward")}
_DESCRIPTION = {SMALL: "the small backbone", QWEN3VL: "Qwen3-VL + LoRA"}


def _error(message: str) -> Exception:
    from evta.models.base import CheckpointError  # torch is imported only when something is loaded

    return CheckpointError(message)


def _config_format(directory: Path) -> str | None:
    try:
        return json.loads((directory / "config.json").read_text()).get("format")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None


def _holds(directory: Path) -> str:
    names = sorted(p.name for p in directory.iterdir())
    if not names:
        return "nothing (an empty directory)"
    return ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "")


def checkpoint_kind(directory: str | os.PathLike) -> str:
    """``"small"`` or ``"qwen3-vl"``: which backbone wrote ``directory``; :class:`CheckpointError` when neither."""
    directory = Path(directory)
    files = " or ".join(f"{w} ({_DESCRIPTION[k]})" for k, (w, _) in _KINDS.items())
    if not directory.exists():
        small, adapter = (directory / w for w, _ in _KINDS.values())
        raise _error(f"{small}: no such checkpoint file (nor {adapter.name}): the model directory {directory} "
                     "does not exist")
    if not directory.is_dir():
        if directory.suffix in (".pth", ".pt"):
            raise _error(f"{directory}: a torch.save file, not an evta model directory; a checkpoint of the "
                         f"released eVTA0 code converts once with: evta convert-release {directory} --out DIR "
                         "--cameras THIRD_PERSON [WRIST]")
        raise _error(f"{directory}: not a model directory but a file (a model directory holds {files})")
    present = [k for k, (weights, _) in _KINDS.items() if (directory / weights).is_file()]
    recorded = next((k for k, (_, fmt) in _KINDS.items() if fmt == _config_format(directory)), None)
    if len(present) == 1:
        return present[0]
    if recorded is not None:  # both weights files (config.json decides), or none (its loader names the file)
        return recorded
    if present:
        raise _error(f"{directory}: holds both {files} and no config.json naming one; keep one checkpoint per "
                     "directory")
    released = sorted(p.name for p in directory.iterdir() if p.suffix in (".pth", ".pt"))
    if released:  # the authors' released code saves checkpoint_epoch_{n}.pth files
        raise _error(f"{directory}: holds {', '.join(released[:3])}, not an evta checkpoint; a checkpoint of the "
                     f"released eVTA0 code converts once with: evta convert-release {directory / released[-1]} "
                     "--out DIR --cameras THIRD_PERSON [WRIST]")
    raise _error(f"{directory}: not an evta model directory: it holds {_holds(directory)}, not {files} "
                 "(written by save_pretrained / evta train / evta train-dist)")


def load_model(directory: str | os.PathLike, expect: dict[str, Any] | None = None,
               device: str | None = None, **kwargs: Any) -> SuccessModel:
    """Load a model directory written by either backbone's ``save_pretrained``, in eval mode.

    ``expect`` (e.g. ``{"window": 5, "stride": 2, "obs_set": "cameras"}``) must match the checkpoint's
    recorded protocol (:class:`CheckpointError` otherwise); ``window``, ``stride`` and ``obs_set`` are
    recorded by both backbones. ``device`` places the model. Other keyword arguments are Qwen3-VL loading
    options (``base_model``, ``local_files_only``, runtime overrides such as ``dtype``); ``None`` values are
    dropped, and a small-backbone checkpoint refuses any other.
    """
    directory = Path(directory)
    kind = checkpoint_kind(directory)
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    if kind == QWEN3VL:
        from evta.models.qwen3vl import Qwen3VLRewardModel

        return Qwen3VLRewardModel.from_pretrained(directory, expect=expect, device=device, **kwargs).eval()
    if kwargs:
        raise TypeError(f"{directory}: holds a small-backbone checkpoint; {sorted(kwargs)} are Qwen3-VL "
                        "loading options")
    from evta.models.reward_model import RewardModel

    return RewardModel.from_pretrained(directory, expect=expect, map_location=device or "cpu").eval()


def shape_fits(shape: Sequence[int], want: Sequence[int | None]) -> bool:
    """Whether one frame's ``shape`` is what an :func:`observation_spec` entry's ``want`` reads (``None``: any
    size)."""
    return len(shape) == len(want) and all(w is None or w == s for s, w in zip(shape, want))


def observation_spec(model: Any) -> dict[str, dict[str, Any]]:
    """``{key: {"kind": "image"|"depth"|"vector", "shape": [...]}}`` of the observations ``model`` reads (the
    compact form of their declared features, :meth:`evta.data.schema.Feature.spec`: ``dtype`` and ``scale``
    appear where not the kind's default).

    A ``None`` in a shape means any size: the Qwen3-VL backbone reads uint8 ``[H, W, 3]`` camera images of
    any size (it resizes them to its ``image_size``). Keys an observation carries beyond these are ignored.
    """
    config = getattr(model, "config", None)
    spec = getattr(config, "obs_spec", None) or getattr(model, "obs_spec", None)
    keys = list(model.observation_keys)
    if spec:
        return {k: {**v, "shape": [int(s) for s in v["shape"]]} for k, v in spec.items() if k in keys}
    if getattr(config, "backbone", None) == QWEN3VL:
        return {k: {"kind": "image", "shape": [None, None, 3]} for k in keys}
    raise RuntimeError(f"{type(model).__name__}: no observation spec (model.config.obs_spec) and not a Qwen3-VL "
                       "model: cannot tell what it reads")
