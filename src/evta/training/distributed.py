"""Training through accelerate: one process, or data parallel over GPUs (DDP; FSDP from an accelerate config).

The objective, the batches and the target rule are :mod:`evta.training.loop`'s (``build_batch``,
``loss_and_stats``, ``epoch_chunks``): this module only distributes them. Every optimizer step takes the
same global batch as the single-process loop (``batch_size // chunk`` chunks of consecutive anchors);
the step's chunks are split into ``grad_accum`` micro-batches and each micro-batch round-robin over the
processes. Each process scales its loss so that the gradients DDP averages equal the gradient of the
mean squared error over the whole global batch, whatever the split: a 2-process run follows the
1-process run (a test checks it on CPU with gloo).

Run on GPUs (see docs/VLM.md)::

    accelerate launch --num_processes 8 -m evta.training.distributed --store data/rollouts --out runs/paper \\
        --preset paper --cameras agentview wrist
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from evta.config import add_dataclass_arguments, dataclass_from_args, explicit_fields, opt, same_as
from evta.data.episode import Episode
from evta.data.store import EpisodeStore, open_store, write_atomic
from evta.models.base import SuccessModel
from evta.models.factory import load_model  # also importable from here, as before
from evta.training.loop import (
    Chunk,
    TrainConfig,
    TrainRunConfig,
    build_batch,
    chunks_per_step,
    config_epoch_chunks,
    loss_and_stats,
    prepare_training,
)
from evta.training.presets import PAPER_PRESET, PRESETS


@dataclasses.dataclass
class AccelerateConfig:
    mixed_precision: str = opt("auto", "no | bf16 | fp16 | auto (bf16 on GPU, none on CPU)",
                               choices=["auto", "no", "bf16", "fp16"])
    grad_accum: int = opt(1, "micro-batches per optimizer step (the global batch stays batch_size)")
    gradient_checkpointing: bool = opt(False, "recompute activations in the backward pass (VLM backbone)")
    find_unused_parameters: bool | None = opt(None, "DDP: search for parameters that get no gradient (default: "
                                                "on for the small backbone, which has some, e.g. camera embeddings "
                                                "of a state-only model; off for the VLM, whose trainable LoRA "
                                                "weights and head are all used)")
    cpu: bool = opt(False, "force CPU (gloo between processes)")

    def __post_init__(self) -> None:
        if self.grad_accum < 1:
            raise ValueError(f"AccelerateConfig.grad_accum must be >= 1, got {self.grad_accum}")


class _Objective(nn.Module):
    """What DDP wraps: a forward that returns the loss, so gradient sync hooks fire as DDP expects."""

    def __init__(self, model: SuccessModel):
        super().__init__()
        self.model = model
        self.__dict__["target"] = None  # not a submodule: DDP must only see the online parameters
        self.__dict__["cfg"] = None

    def forward(self, batch: Any, scale: float) -> tuple[torch.Tensor, dict[str, float]]:
        if batch is None:  # this process got no chunk in this micro-batch: join the all-reduce with zeros
            zero = sum(p.sum() for p in self.model.parameters() if p.requires_grad) * 0.0
            return zero, {}
        loss, stats = loss_and_stats(self.model, self.target, batch, self.cfg)
        return loss * scale, stats


def split_step(chunks: Sequence[Chunk], world: int, accum: int) -> list[list[list[Chunk]]]:
    """``parts[micro][rank]``: contiguous micro-batches, each dealt round-robin over the processes."""
    per_micro = math.ceil(len(chunks) / accum)
    micros = [list(chunks[j:j + per_micro]) for j in range(0, len(chunks), per_micro)]
    return [[micro[r::world] for r in range(world)] for micro in micros]


def enable_gradient_checkpointing(model: SuccessModel) -> bool:
    enable = getattr(model, "enable_gradient_checkpointing", None)
    if enable is None:
        return False
    enable()
    return True


def train_accelerate(episodes: Sequence[Episode] | EpisodeStore, cfg: TrainConfig | None = None,
                     model: SuccessModel | None = None, acc: AccelerateConfig | None = None) -> SuccessModel:
    """:func:`evta.training.loop.train`'s objective under accelerate (DDP / FSDP / bf16 / accumulation).

    Launch with ``accelerate launch`` (or ``torchrun``) for several processes; called plainly it runs in
    one. Returns the trained (unwrapped) model on every process; with ``cfg.out_dir`` the main process
    writes ``model/`` and ``train_log.json`` there.
    """
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    cfg = cfg or TrainConfig()
    acc = acc or AccelerateConfig()
    if cfg.val_fraction > 0:
        raise ValueError("train_accelerate: val_fraction > 0 is not supported; hold out data and evaluate "
                         "with `evta eval`")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    mixed = acc.mixed_precision
    if mixed == "auto":
        mixed = "bf16" if torch.cuda.is_available() and not acc.cpu else "no"
    find_unused = acc.find_unused_parameters
    if find_unused is None:  # a backbone whose trainable weights all get gradients says so
        find_unused = not getattr(model, "all_trainable_weights_used", False)
    accelerator = Accelerator(cpu=acc.cpu, mixed_precision=mixed, kwargs_handlers=[
        DistributedDataParallelKwargs(find_unused_parameters=find_unused)])
    world, rank = accelerator.num_processes, accelerator.process_index

    source, train_ids, _, model = prepare_training(episodes, cfg, model, who="train_accelerate", val_fraction=0.0)
    if acc.gradient_checkpointing and not enable_gradient_checkpointing(model):
        accelerator.print("gradient checkpointing: not available for this backbone, ignored")
    keys = model.observation_keys
    model.train()

    objective = _Objective(model)
    objective.__dict__["cfg"] = cfg
    # FSDP wants the model prepared before the optimizer is built over its (possibly flattened) parameters.
    wrapped = accelerator.prepare(objective)
    params = [p for p in wrapped.parameters() if p.requires_grad]
    optimizer = accelerator.prepare(torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay))
    inner = accelerator.unwrap_model(wrapped).model
    target = inner.make_target() if cfg.method == "td" else None
    objective.__dict__["target"] = target

    per_step = chunks_per_step(cfg)
    step, history = 0, []
    for epoch in range(cfg.epochs):
        chunks = config_epoch_chunks(source, train_ids, cfg, epoch)
        steps = [chunks[j:j + per_step] for j in range(0, len(chunks), per_step)]
        losses = []
        for step_chunks in steps:
            if cfg.max_steps and step >= cfg.max_steps:
                break
            total = sum(len(c.anchors) for c in step_chunks)
            parts = split_step(step_chunks, world, acc.grad_accum)
            step_loss = 0.0
            for m, micro in enumerate(parts):
                mine = micro[rank]
                batch = build_batch(source, mine, cfg, keys) if mine else None
                n_mine = sum(len(c.anchors) for c in mine)
                # DDP averages over processes: scale the local mean so the sum is the global-batch mean.
                scale = n_mine * world / total
                sync = m == len(parts) - 1
                with contextlib.nullcontext() if sync else accelerator.no_sync(wrapped):
                    loss, _ = wrapped(batch, scale)
                    accelerator.backward(loss)
                step_loss += float(loss.detach()) / world
            if cfg.grad_clip:
                accelerator.clip_grad_norm_(params, cfg.grad_clip)
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            step += 1
            if target is not None and step % cfg.ema_every == 0:
                inner.ema_update(target, cfg.ema_alpha)
            losses.append(step_loss)
        # the loss printed is this process's share summed over processes' scaling; gather for the mean
        mean = accelerator.gather(torch.tensor([sum(losses)], device=accelerator.device)).sum().item()
        history.append({"epoch": epoch, "step": step, "train_loss": mean / max(len(losses), 1)})
        accelerator.print(f"epoch {epoch}: step {step}, train loss {history[-1]['train_loss']:.5f}")
        if cfg.max_steps and step >= cfg.max_steps:
            break
    accelerator.wait_for_everyone()
    inner.eval()
    inner.training_log = {"config": dataclasses.asdict(cfg), "accelerate": dataclasses.asdict(acc),
                          "processes": world, "mixed_precision": mixed, "steps": step, "history": history}
    if cfg.out_dir and accelerator.is_main_process:
        out = Path(cfg.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        inner.save_pretrained(out / "model")
        write_atomic(out / "train_log.json", (json.dumps(inner.training_log, indent=2) + "\n").encode())
    accelerator.wait_for_everyone()
    return inner


# ---------------------------------------------------------------------------------------------- CLI
@dataclasses.dataclass
class TrainDistConfig:
    """The options of ``evta train-dist`` beyond the training (:class:`TrainConfig`) and accelerate
    (:class:`AccelerateConfig`) settings: data, output, preset and the preset model's overrides."""

    store: list[str] = same_as(TrainRunConfig, "store")
    out: str = same_as(TrainRunConfig, "out", help="output directory (model/, train_log.json)")
    init: str | None = same_as(TrainRunConfig, "init", help="start from this model directory (either backbone)")
    preset: str | None = opt(None, "paper: Qwen3-VL-4B-Instruct + LoRA and the paper's training settings; a flag "
                                   "given on the command line always wins over the preset", choices=list(PRESETS))
    base_model: str | None = opt(None, "Qwen3-VL id or local path (with --preset)")
    cameras: list[str] | None = opt(None, "image keys in prompt order, third-person first (with --preset)",
                                    nargs="+")
    image_size: tuple[int, int] | None = opt(None, "image height and width (with --preset)", nargs=2,
                                             metavar=("H", "W"))
    local_files_only: bool = opt(False, "never download the base model")


CONFIGS = (TrainDistConfig, TrainConfig, AccelerateConfig)
#: What each preset sets, per config class (shown in ``--help``; a flag given on the command line wins).
CONFIG_PRESETS: dict[str, dict[type, dict[str, Any]]] = {
    name: {TrainDistConfig: preset.model, TrainConfig: preset.train, AccelerateConfig: preset.accelerate}
    for name, preset in PRESETS.items()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    for cls in CONFIGS:
        add_dataclass_arguments(parser, cls, skip=("out_dir",),  # TrainConfig.out_dir is --out
                                presets={name: values[cls] for name, values in CONFIG_PRESETS.items()})


def configs_from_args(args: argparse.Namespace) -> dict[type, Any]:
    """Each config of :data:`CONFIGS` as the command line gives it, a preset's values under the flags given."""
    opts = dataclass_from_args(TrainDistConfig, args)
    if opts.preset == "paper":
        cfg = PAPER_PRESET.train_config(**_explicit_train_fields(args), out_dir=opts.out)
        acc = PAPER_PRESET.accelerate_config(**explicit_fields(AccelerateConfig, args))
    else:
        cfg = dataclass_from_args(TrainConfig, args, out_dir=opts.out)
        acc = dataclass_from_args(AccelerateConfig, args)
    return {TrainDistConfig: opts, TrainConfig: cfg, AccelerateConfig: acc}


def run(args: argparse.Namespace) -> int:
    configs = configs_from_args(args)
    opts, cfg, acc = configs[TrainDistConfig], configs[TrainConfig], configs[AccelerateConfig]
    stores = [open_store(p) for p in opts.store]
    episodes: Sequence[Episode] | EpisodeStore = stores[0] if len(stores) == 1 else [e for s in stores for e in s]
    model: SuccessModel | None = None
    if opts.preset == "paper":
        overrides: dict[str, Any] = {"local_files_only": opts.local_files_only,
                                     "gradient_checkpointing": acc.gradient_checkpointing}
        if opts.base_model:
            overrides["base_model"] = opts.base_model
        if opts.cameras:
            overrides["cameras"] = tuple(opts.cameras)
        if opts.image_size:
            overrides["image_size"] = tuple(opts.image_size)
        if opts.init is None:
            from evta.models.qwen3vl import Qwen3VLRewardModel

            torch.manual_seed(cfg.seed)
            model = Qwen3VLRewardModel(PAPER_PRESET.model_config(**overrides))
    if opts.init:
        model = load_model(opts.init, expect={"window": cfg.window, "stride": cfg.stride})
    train_accelerate(episodes, cfg, model=model, acc=acc)
    print(f"model written to {Path(opts.out) / 'model'}")
    return 0


def _explicit_train_fields(args: argparse.Namespace) -> dict[str, Any]:
    """TrainConfig fields given on the command line override the preset, even when equal to the default."""
    return explicit_fields(TrainConfig, args, skip=("out_dir",))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evta.training.distributed", description=__doc__.split("\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
