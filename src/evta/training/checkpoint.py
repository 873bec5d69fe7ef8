"""Resumable training checkpoints: model, target, optimizer, best and averaged weights, step and RNG state in
one safetensors file (JSON metadata, no pickle), written atomically; one written with another config or
for other training data is refused."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from evta.data.store import write_atomic
from evta.models.base import CheckpointError, SuccessModel
from evta.training.averaging import WeightAverage
from evta.training.config import TrainConfig


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    state = optimizer.state_dict()
    tensors = {f"optim.{idx}.{name}": (v if torch.is_tensor(v) else torch.tensor(v)).detach().cpu().contiguous()
               for idx, slot in state["state"].items() for name, v in slot.items()}
    return tensors, {"param_groups": state["param_groups"]}


def checkpoint_state(model: SuccessModel) -> dict[str, torch.Tensor]:
    """What a training checkpoint holds of a model: what the model names (the VLM: its adapters, ``[REWARD]``
    embeddings and heads; the frozen base is reloaded from its source), else its whole ``state_dict``."""
    return model.checkpoint_state()


def load_checkpoint_state(model: SuccessModel, tensors: dict[str, torch.Tensor]) -> None:
    model.load_checkpoint_state(tensors)


def save_checkpoint(path: Path, model: SuccessModel, target: SuccessModel | None, optimizer, best_state,
                    progress: dict[str, Any], cfg: TrainConfig, data: str | None = None,
                    average: WeightAverage | None = None) -> None:
    from safetensors.torch import save

    tensors = {f"model.{k}": v for k, v in checkpoint_state(model).items()}
    if target is not None:
        tensors.update({f"target.{k}": v.detach().cpu().contiguous() for k, v in target.state_dict().items()})
    if best_state is not None:
        tensors.update({f"best.{k}": v.contiguous() for k, v in best_state.items()})
    if average is not None:
        tensors.update({f"avg.{k}": v for k, v in average.state().items()})
    optim_tensors, optim_meta = _optimizer_tensors(optimizer)
    tensors.update(optim_tensors)
    tensors["rng.torch"] = torch.get_rng_state()
    meta = {"evta-train": json.dumps({"version": 1, "train_config": cfg.resume_key(), "data": data,
                                      "model_config": model.config.to_dict(), "optimizer": optim_meta,
                                      "progress": progress})}
    write_atomic(path, save(tensors, metadata=meta))


def load_checkpoint(path: Path, model: SuccessModel, target: SuccessModel | None, optimizer,
                    cfg: TrainConfig, data: str | None = None, average: WeightAverage | None = None
                    ) -> tuple[dict[str, Any], dict[str, torch.Tensor] | None]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = json.loads((fh.metadata() or {})["evta-train"])
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 (safe_open is not iterable)
    except (SafetensorError, OSError, KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: unreadable training checkpoint ({exc}); delete it to start over") from exc
    diff = cfg.resume_differences(meta["train_config"])
    if diff:
        raise CheckpointError(f"{path}: checkpoint was written with a different training config {diff} "
                              "(checkpoint, now); use another out_dir or delete it")
    reached = meta["progress"].get("epoch", 0)
    if reached > cfg.epochs:
        raise CheckpointError(f"{path}: checkpoint has trained {reached} epochs, more than epochs={cfg.epochs}; "
                              f"resume with epochs >= {reached}, or use another out_dir")
    if data is not None and meta.get("data") not in (None, data):
        raise CheckpointError(f"{path}: checkpoint was written for other training data (episodes:fingerprint "
                              f"{meta['data']}, now {data}); use another out_dir or delete it")
    part = lambda prefix: {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}  # noqa: E731
    load_checkpoint_state(model, part("model."))
    if target is not None:
        target.load_state_dict(part("target."))
    optim_state = {"state": {}, "param_groups": meta["optimizer"]["param_groups"]}
    for k, v in part("optim.").items():
        idx, name = k.split(".", 1)
        optim_state["state"].setdefault(int(idx), {})[name] = v
    optimizer.load_state_dict(optim_state)
    torch.set_rng_state(tensors["rng.torch"])
    if average is not None:
        try:
            average.load(part("avg."), meta["progress"]["step"])  # updated once per optimizer step
        except ValueError as exc:
            raise CheckpointError(f"{path}: {exc}; use another out_dir or delete it") from exc
    best = part("best.") or None
    return meta["progress"], best
