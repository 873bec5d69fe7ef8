"""Checkpoints of the authors' released eVTA0 code, converted once into evta's checkpoint.

The released training code saves one ``torch.save`` file per epoch (``checkpoint_epoch_{n}.pth``): a dict
with ``model_state`` (the online network) and, when it was trained by the release's TD loop,
``target_model_state`` (the EMA target), plus run metadata (``current_epoch``, ``global_step``,
``supervision``, ``config``). Each state holds

* ``peft_state_dict``: the LoRA weights as ``get_peft_model_state_dict`` names them (the same names
  evta's adapter uses; peft may add the resized embedding and LM head, which are frozen base weights and
  are dropped here);
* ``reward_token_embedding``: the learned ``<|reward_token|>`` input vector, ``[D]``;
* ``reward_head``: the ``Linear(D, 1)`` (followed by a sigmoid) as ``net.0.weight`` / ``net.0.bias``;
* the input protocol: ``goal_prompt`` (and its SHA-256), ``reward_token`` (and its id),
  ``context_window`` (w), ``frame_interval`` (s), ``target_horizon``, ``padding_policy``,
  ``protocol_version``, ``prompt_version`` and ``pretrained_path`` (the base model).

:func:`read_release_checkpoint` reads the file with ``torch.load(weights_only=True)``: tensors and plain
Python values only, no code runs; a file that needs anything else is refused. :func:`convert_release`
builds a release-style :class:`~evta.models.qwen3vl.Qwen3VLRewardModel` on the base model, loads the
weights into it (names and shapes are checked against the base model) and writes an evta directory
(``adapter.safetensors`` + ``config.json``) that :func:`evta.load_model` and every command read.
"""

from __future__ import annotations

import hashlib
import os
import pickle
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evta.models.base import CheckpointError
from evta.results import write_json

__all__ = ["convert_release", "read_release_checkpoint", "release_protocol", "release_weights",
           "is_release_checkpoint"]

SOURCE_NAME = "release_source.json"
"""Written beside the converted checkpoint: where it came from (file, SHA-256, epoch, step)."""

_REQUIRED = ("peft_state_dict", "reward_token_embedding", "reward_head", "goal_prompt", "reward_token",
             "reward_token_id", "context_window", "frame_interval", "padding_policy")
_BASE_WEIGHTS = ("embed_tokens", "lm_head")  # frozen base weights peft saves when the vocabulary was resized


def is_release_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a file the released code saved (a ``.pth``/``.pt`` zip), without reading it."""
    path = Path(path)
    return path.is_file() and path.suffix in (".pth", ".pt") and zipfile.is_zipfile(path)


def read_release_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The released checkpoint's dict, read with ``weights_only=True`` (no code is executed)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file (a released eVTA0 checkpoint is one .pth file, e.g. "
                              "checkpoint_epoch_9.pth)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path}: holds objects other than tensors and plain Python values, which evta "
                              f"does not load (loading them would run code from the file): {exc}") from exc
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile) as exc:
        raise CheckpointError(f"{path}: not a readable torch.save file (truncated or corrupted?): {exc}") from exc
    if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get("model_state"), dict):
        keys = sorted(checkpoint)[:8] if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise CheckpointError(f"{path}: field 'model_state': missing; not a checkpoint of the released eVTA0 "
                              f"code (it holds {keys})")
    return checkpoint


def _state(checkpoint: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    state = checkpoint[key]
    missing = [name for name in _REQUIRED if name not in state]
    if missing:
        raise CheckpointError(f"{path}: field '{key}.{missing[0]}': missing (the released checkpoint format "
                              f"holds {list(_REQUIRED)}; missing {missing})")
    return state


def release_protocol(checkpoint: dict[str, Any], path: str | os.PathLike) -> dict[str, Any]:
    """The checked input protocol of a released checkpoint: prompt, token, window, stride, base model."""
    path = Path(path)
    state = _state(checkpoint, "model_state", path)
    prompt = str(state["goal_prompt"])
    digest = state.get("goal_prompt_sha256")
    if digest is not None and digest != hashlib.sha256(prompt.encode("utf-8")).hexdigest():
        raise CheckpointError(f"{path}: field 'model_state.goal_prompt_sha256' does not match "
                              "'model_state.goal_prompt' (edited or corrupted)")
    if state["padding_policy"] != "zero_left":
        raise CheckpointError(f"{path}: field 'model_state.padding_policy' is {state['padding_policy']!r}; the "
                              "release style reads 'zero_left' (black images before the episode starts)")
    from evta.models.qwen3vl import RELEASE_REWARD_TOKEN

    if state["reward_token"] != RELEASE_REWARD_TOKEN:
        raise CheckpointError(f"{path}: field 'model_state.reward_token' is {state['reward_token']!r}, not the "
                              f"release's {RELEASE_REWARD_TOKEN!r}")
    for field in ("context_window", "frame_interval"):
        if not isinstance(state[field], int) or state[field] < 1:
            raise CheckpointError(f"{path}: field 'model_state.{field}' must be a positive integer, got "
                                  f"{state[field]!r}")
    model_cfg = (checkpoint.get("config") or {}).get("model", {}) if isinstance(checkpoint.get("config"), dict) \
        else {}
    return {"prompt": prompt, "window": int(state["context_window"]), "stride": int(state["frame_interval"]),
            "target_horizon": state.get("target_horizon"), "reward_token_id": int(state["reward_token_id"]),
            "base_model": state.get("pretrained_path"),
            # LoRA alpha and dropout are not in the state; the run's config (saved beside it) has them, and
            # the released code's defaults are 32 and 0.05.
            "lora_alpha": model_cfg.get("lora_alpha", 32), "lora_dropout": model_cfg.get("lora_dropout", 0.05),
            "protocol_version": state.get("protocol_version"), "prompt_version": state.get("prompt_version")}


def release_weights(state: dict[str, Any], path: Path, where: str = "model_state") -> dict[str, Any]:
    """One released state's weights under evta's names (``lora.*``, ``reward_embedding``, ``head.*``)."""
    import torch

    peft = state["peft_state_dict"]
    head = state["reward_head"]
    for field, value in (("peft_state_dict", peft), ("reward_head", head)):
        if not isinstance(value, dict) or not all(isinstance(v, torch.Tensor) for v in value.values()):
            raise CheckpointError(f"{path}: field '{where}.{field}' must map names to tensors")
    if set(head) != {"net.0.weight", "net.0.bias"}:
        raise CheckpointError(f"{path}: field '{where}.reward_head' holds {sorted(head)}, not the release's "
                              "['net.0.bias', 'net.0.weight'] (Linear + sigmoid)")
    embedding = state["reward_token_embedding"]
    if not isinstance(embedding, torch.Tensor) or embedding.ndim != 1:
        raise CheckpointError(f"{path}: field '{where}.reward_token_embedding' must be a 1-D tensor")
    lora = {k: v for k, v in peft.items() if not any(name in k for name in _BASE_WEIGHTS)}
    tensors = {f"lora.{k}": v for k, v in lora.items()}
    tensors.update({"reward_embedding": embedding.float(), "head.weight": head["net.0.weight"].float(),
                    "head.bias": head["net.0.bias"].float()})
    return tensors


def _lora_rank(state: dict[str, Any], path: Path) -> int:
    ranks = {int(v.shape[0]) for k, v in state["peft_state_dict"].items() if k.endswith("lora_A.weight")}
    if len(ranks) != 1:
        raise CheckpointError(f"{path}: field 'model_state.peft_state_dict': expected LoRA A matrices of one "
                              f"rank, found ranks {sorted(ranks)}")
    return ranks.pop()


def convert_release(path: str | os.PathLike, out_dir: str | os.PathLike, *, cameras: Sequence[str],
                    base_model: str | None = None, image_size: tuple[int, int] = (256, 256),
                    local_files_only: bool = False, device: str | None = None) -> Path:
    """Write ``out_dir`` (an evta Qwen3-VL directory in the release's prompt style) from a released checkpoint.

    ``cameras``: the observation keys, third-person camera first, then the wrist camera (the release's
    ``main_images`` and ``wrist_images``; one key for a single-camera checkpoint). ``base_model``: a local
    copy of the base model the checkpoint names (default: its ``pretrained_path``). ``image_size`` is only
    the height and width ``evta rl`` renders at: the release style gives the processor images at their
    own size.
    """
    from evta.models.qwen3vl import ONLINE, TARGET, Qwen3VLRewardConfig, Qwen3VLRewardModel

    path = Path(path)
    checkpoint = read_release_checkpoint(path)
    protocol = release_protocol(checkpoint, path)
    state = checkpoint["model_state"]
    base = base_model or protocol["base_model"]
    if not base:
        raise CheckpointError(f"{path}: field 'model_state.pretrained_path' is empty: pass the base model")
    cameras = tuple(cameras)
    if not 1 <= len(cameras) <= 2:
        raise ValueError(f"cameras: the released model reads a third-person and optionally a wrist camera, "
                         f"got {list(cameras)}")
    config = Qwen3VLRewardConfig(base_model=str(base), cameras=cameras, window=protocol["window"],
                                 stride=protocol["stride"], prompt=protocol["prompt"], prompt_style="release",
                                 image_size=tuple(image_size), lora_rank=_lora_rank(state, path),
                                 lora_alpha=int(protocol["lora_alpha"]),
                                 lora_dropout=float(protocol["lora_dropout"]), local_files_only=local_files_only)
    model = Qwen3VLRewardModel(config, device=device)
    if model.reward_token_id != protocol["reward_token_id"]:
        raise CheckpointError(f"{path}: field 'model_state.reward_token_id' is {protocol['reward_token_id']}, but "
                              f"{model.reward_token} gets id {model.reward_token_id} with the tokenizer of "
                              f"{base!r} (another base model?)")
    model.load_trainable_state(release_weights(state, path), ONLINE, str(path))
    has_target = isinstance(checkpoint.get("target_model_state"), dict)
    if has_target:
        model.load_trainable_state(release_weights(_state(checkpoint, "target_model_state", path), path,
                                                   "target_model_state"), TARGET, str(path))
    else:
        model.sync_target()
    out = model.save_pretrained(out_dir, include_target=has_target)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    source = {"file": str(path.resolve()), "sha256": digest, "has_target": has_target,
              **{k: checkpoint.get(k) for k in ("checkpoint_schema_version", "current_epoch", "global_step",
                                                "supervision")},
              "protocol": {k: v for k, v in protocol.items() if k != "prompt"}}
    write_json(out / SOURCE_NAME, source, indent=2, default=str)
    return out
