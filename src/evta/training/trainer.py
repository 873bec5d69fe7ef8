"""Training a success-probability model: :func:`train`, one loop for every objective
(:mod:`evta.training.objectives`: TD bootstrapping (eVTA0), MC regression, progress from demos) and every way
of running it: on accelerate, in one process when called plainly (``evta train``) and data parallel under a
launcher (``evta train-dist``).

A batch is a few *chunks* of consecutive anchors of one episode (:mod:`evta.training.batching`); the loss is
the objective's (:mod:`evta.training.objectives.loss`); validation and early stopping are in
:mod:`evta.training.validation`. Resumable: with ``out_dir`` set, ``checkpoint.safetensors``
(:mod:`evta.training.checkpoint`) holds model, target, optimizer, best weights, step and RNG state, written
atomically; rerunning the same command continues exactly. A checkpoint written with another config or for
other training data (:func:`~evta.training.source.data_fingerprint`) is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from evta.data.episode import Episode
from evta.data.store import EpisodeStore
from evta.models.base import SuccessModel
from evta.models.memory import plan_training_memory, with_oom_advice
from evta.progress import set_postfix
from evta.results import write_json
from evta.training.averaging import WeightAverage
from evta.training.batching import (
    Batch,
    Chunk,
    batches_ahead,
    build_batch,
    chunks_per_step,
    config_epoch_chunks,
    shares_frame_features,
    split_step,
)
from evta.training.checkpoint import checkpoint_state, load_checkpoint, load_checkpoint_state, save_checkpoint
from evta.training.config import AccelerateConfig, TrainConfig
from evta.training.objectives import make_objective
from evta.training.objectives.loss import loss_and_stats
from evta.training.prepare import prepare_training
from evta.training.source import EpisodeSource, data_fingerprint
from evta.training.validation import propagation_floor, validation_metrics


class LossModule(nn.Module):
    """What DDP wraps: a forward that returns the loss, so gradient sync hooks fire as DDP expects."""

    def __init__(self, model: SuccessModel, cfg: TrainConfig):
        super().__init__()
        self.model = model
        self.__dict__["target"] = None  # not a submodule: DDP must only see the online parameters
        self.__dict__["cfg"] = cfg

    def forward(self, batch: Batch | None, scale: float) -> tuple[torch.Tensor, dict[str, float]]:
        if batch is None:  # this process got no chunk in this micro-batch: join the all-reduce with zeros
            zero = sum(p.sum() for p in self.model.parameters() if p.requires_grad) * 0.0
            return zero, {}
        loss, stats = loss_and_stats(self.model, self.target, batch, self.cfg)
        return (loss * scale if scale != 1.0 else loss), stats


def enable_gradient_checkpointing(model: SuccessModel) -> bool:
    if model.enable_gradient_checkpointing is None:
        return False
    model.enable_gradient_checkpointing()
    return True


def _accelerator(acc: AccelerateConfig, model: SuccessModel | None):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs, DistributedType

    mixed = acc.mixed_precision
    if mixed == "auto":
        mixed = "bf16" if torch.cuda.is_available() and not acc.cpu else "no"
    find_unused = acc.find_unused_parameters
    if find_unused is None:  # a backbone whose trainable weights all get gradients says so
        find_unused = not (model is not None and model.all_trainable_weights_used)
    accelerator = Accelerator(cpu=acc.cpu, mixed_precision=mixed, kwargs_handlers=[
        DistributedDataParallelKwargs(find_unused_parameters=find_unused)])
    if accelerator.distributed_type not in (DistributedType.NO, DistributedType.MULTI_CPU, DistributedType.MULTI_GPU):
        raise ValueError(f"train: accelerate's {accelerator.distributed_type.value} mode is not supported; "
                         "launch plain data parallel (DDP: the default of `accelerate launch --multi_gpu`)")
    return accelerator, mixed


def _tensorboard(out: Path, step: int):
    out.mkdir(parents=True, exist_ok=True)
    try:
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(str(out / "tensorboard"), purge_step=step or None)
    except ImportError:  # tensorboard is a declared dependency; tolerate its absence for library use
        return None


@with_oom_advice
def train(episodes: Sequence[Episode] | EpisodeStore | Sequence[EpisodeStore], cfg: TrainConfig | None = None,
          model: SuccessModel | None = None, acc: AccelerateConfig | None = None) -> SuccessModel:
    """Train (or continue training) a success-probability model on mixed-quality rollouts.

    Runs through accelerate: one process when called plainly (the CPU, or the GPU when there is one),
    data parallel when started by ``accelerate launch`` / ``torchrun``. Every optimizer step takes the same
    global batch (``batch_size // chunk`` chunks of consecutive anchors) whatever the number of processes
    and ``acc.grad_accum``: the step's chunks are split into micro-batches, each dealt round-robin over the
    processes, and each process scales its loss so that the averaged gradient is that of the mean squared
    error over the whole batch (a 2-process run follows the 1-process run; a test checks it).

    With ``cfg.val_fraction > 0`` the returned weights are those of the epoch with the best validation
    score on the held-out part of the training data (never on evaluation data). With ``cfg.out_dir`` the
    main process writes a resumable checkpoint every ``checkpoint_every`` steps and every epoch,
    TensorBoard logs, and at the end ``model/`` and ``train_log.json``. Returns the trained model
    (unwrapped) on every process.
    """
    cfg = cfg or TrainConfig()
    acc = acc or AccelerateConfig()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    accelerator, mixed = _accelerator(acc, model)
    source, train_ids, val_ids, model = prepare_training(episodes, cfg, model)
    acc = plan_training_memory(model, cfg, acc, accelerator.num_processes, accelerator.print, accelerator.device)
    if acc.gradient_checkpointing and not enable_gradient_checkpointing(model):
        accelerator.print("gradient checkpointing: not available for this backbone, ignored")
    run = Trainer(cfg, acc, accelerator, source, train_ids, val_ids, model)
    stopped = run.run()
    return run.finish(stopped, mixed)


class Trainer:
    """The state of one :func:`train` call, from the optimizer's creation to the returned model: one method per
    stage of the loop (an epoch, an optimizer step, the epoch's validation, the finish)."""

    def __init__(self, cfg: TrainConfig, acc: AccelerateConfig, accelerator: Any, source: EpisodeSource,
                 train_ids: list[int], val_ids: list[int], model: SuccessModel):
        self.cfg, self.acc, self.accelerator = cfg, acc, accelerator
        self.source, self.train_ids, self.val_ids = source, train_ids, val_ids
        self.world, self.rank = accelerator.num_processes, accelerator.process_index
        self.main = accelerator.is_main_process
        self.keys = model.observation_keys
        self.shared = shares_frame_features(model)
        self.prepare = model.prepare_frames  # the VLM's image preprocessing, done with the batch (None: none)
        self.prefetch = acc.prefetch and self.prepare is not None
        model.train()
        module = LossModule(model, cfg)
        self.wrapped = accelerator.prepare(module)
        self.params = [p for p in self.wrapped.parameters() if p.requires_grad]
        self.optimizer = accelerator.prepare(torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay))
        self.model = model = accelerator.unwrap_model(self.wrapped).model
        self.target = model.make_target() if make_objective(cfg).uses_target_network else None
        module.__dict__["target"] = self.target
        self.average = WeightAverage(model, cfg.weight_average) if cfg.weight_average else None
        self.out = Path(cfg.out_dir) if cfg.out_dir else None
        self.ckpt = self.out / "checkpoint.safetensors" if self.out else None
        self.fingerprint = data_fingerprint(source) if self.ckpt is not None else None
        self.progress: dict[str, Any] = {"step": 0, "epoch": 0, "batch_in_epoch": 0, "best_score": None,
                                         "best_epoch": None, "history": []}
        self.best_state = None
        if self.ckpt is not None and self.ckpt.exists():  # every process resumes from the same file
            self.progress, self.best_state = load_checkpoint(self.ckpt, model, self.target, self.optimizer, cfg,
                                                             data=self.fingerprint, average=self.average)
        self.writer = _tensorboard(self.out, self.progress["step"]) if self.out is not None and self.main else None
        self.per_step = chunks_per_step(cfg)
        self.epoch_size = math.ceil(len(config_epoch_chunks(source, train_ids, cfg, 0)) / self.per_step)
        self.floor = propagation_floor(source, train_ids, cfg) if cfg.early_stopping else {"steps": 0}
        self.epoch_cap = self._epoch_cap()

    def _epoch_cap(self) -> int:
        cfg, floor = self.cfg, self.floor
        if not floor["steps"]:
            return cfg.epochs
        # room for the floor, as many steps again to improve on it, and patience after that
        after = max(cfg.patience_steps, cfg.patience * self.epoch_size)
        cap = max(cfg.epochs, math.ceil((2 * floor["steps"] + after) / max(self.epoch_size, 1)))
        if self.main and floor.get("hops"):
            self.accelerator.print(
                f"train[{cfg.method}]: early stopping from step {floor['steps']} on (the targets' propagation "
                f"floor: {floor['hops']} hops of s = {cfg.stride} env steps over a {floor['longest_episode']}-step "
                f"episode, {floor['steps_per_hop']} steps a hop at K = {cfg.ema_every}, alpha = {cfg.ema_alpha}); "
                f"up to {cap} epochs")
        return cap

    def checkpoint(self) -> None:
        if self.ckpt is not None and self.main:
            save_checkpoint(self.ckpt, self.model, self.target, self.optimizer, self.best_state, self.progress,
                            self.cfg, data=self.fingerprint, average=self.average)
        self.accelerator.wait_for_everyone()

    def make_batch(self, chunks: list[Chunk]) -> Batch | None:
        if not chunks:  # this process has no chunk in this micro-batch
            return None
        batch = build_batch(self.source, chunks, self.cfg, self.keys, shared=self.shared)
        if self.prepare is not None:
            batch.prepared = self.prepare(batch.frames)
        return batch

    def run(self) -> bool:
        """Every epoch from where the progress stands; True when paused at ``max_steps``."""
        total = self.epoch_size * self.epoch_cap
        if self.cfg.max_steps:
            total = min(total, self.cfg.max_steps)
        self.bar = None
        if self.cfg.progress_bar and self.main:
            from evta.progress import progress_bar

            self.bar = progress_bar(total=total, initial=min(self.progress["step"], total),
                                    desc=f"train[{self.cfg.method}]", unit="step")
        stopped = False
        for epoch in range(self.progress["epoch"], self.epoch_cap):
            if self.progress.get("stopped_early"):
                break
            stopped = self.run_epoch(epoch)
            if stopped:  # a pause: resumable from here; model/ is written when the run finishes
                self.checkpoint()
                break
            self.end_epoch(epoch)
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()
        return stopped

    def run_epoch(self, epoch: int) -> bool:
        """The epoch's optimizer steps from ``batch_in_epoch`` on; True when paused at ``max_steps``."""
        cfg, progress = self.cfg, self.progress
        chunks = config_epoch_chunks(self.source, self.train_ids, cfg, epoch)
        steps = [chunks[j:j + self.per_step] for j in range(0, len(chunks), self.per_step)]
        plan = [(b, split_step(steps[b], self.world, self.acc.grad_accum))
                for b in range(progress["batch_in_epoch"], len(steps))]
        stream = batches_ahead([micro[self.rank] for _, parts in plan for micro in parts], self.make_batch,
                               self.prefetch)
        stopped = False
        for b, parts in plan:
            if cfg.max_steps and progress["step"] >= cfg.max_steps:
                stopped = True
                break
            self.step(steps[b], parts, stream, epoch)
            progress["batch_in_epoch"] = b + 1
            if progress["step"] % cfg.checkpoint_every == 0:
                self.checkpoint()
        stream.close()  # a batch built ahead of a pause is dropped
        return stopped

    def step(self, step_chunks: list[Chunk], parts: list[list[list[Chunk]]], stream: Any, epoch: int) -> None:
        """One optimizer step over the global batch ``step_chunks`` (``parts[micro][rank]``)."""
        cfg, progress, accelerator, world = self.cfg, self.progress, self.accelerator, self.world
        n_step = sum(len(c.anchors) for c in step_chunks)
        step_loss, stats = 0.0, {}
        for m, micro in enumerate(parts):
            mine = micro[self.rank]
            batch = next(stream)
            # DDP averages over processes: scale the local mean so the sum is the global-batch mean.
            scale = sum(len(c.anchors) for c in mine) * world / n_step
            with contextlib.nullcontext() if m == len(parts) - 1 else accelerator.no_sync(self.wrapped):
                loss, stats_m = self.wrapped(batch, scale)
                accelerator.backward(loss)
            step_loss += float(loss.detach()) / world
            stats = stats_m or stats
        if cfg.grad_clip:
            accelerator.clip_grad_norm_(self.params, cfg.grad_clip)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        progress["step"] += 1
        if world > 1:  # the step's loss over the whole global batch (each process holds its share)
            step_loss = accelerator.gather(torch.tensor([step_loss], device=accelerator.device)).sum().item()
        progress.setdefault("epoch_losses", []).append(step_loss)  # checkpointed: a resumed mean is exact
        if self.target is not None and progress["step"] % cfg.ema_every == 0:
            self.model.ema_update(self.target, cfg.ema_alpha)
        if self.average is not None:
            self.average.update(self.model)
        self.log_step(stats, epoch)

    def log_step(self, stats: dict[str, float], epoch: int) -> None:
        step = self.progress["step"]
        if self.writer is not None and stats:
            self.writer.add_scalar("losses/train", stats["loss"], step)
            self.writer.add_scalar("charts/target_mean", stats["target_mean"], step)
            self.writer.add_scalar("charts/pred_mean", stats["pred_mean"], step)
        if self.bar is not None:
            self.bar.update(1)
            if stats:
                set_postfix(self.bar, loss=f"{stats['loss']:.4f}", y=f"{stats['target_mean']:.3f}", ep=epoch)

    def end_epoch(self, epoch: int) -> None:
        """The epoch's record (mean step loss, validation scores), the best-epoch bookkeeping, a checkpoint."""
        progress = self.progress
        record: dict[str, Any] = {"epoch": epoch, "step": progress["step"]}
        losses = progress.pop("epoch_losses", [])
        if losses:
            record["train_loss"] = math.fsum(losses) / len(losses)  # the epoch's mean step loss
        if self.val_ids:  # every process scores the same held-out episodes with the same weights: no sync needed
            record.update(self.validate(epoch))
        progress["history"].append(record)
        progress["epoch"], progress["batch_in_epoch"] = epoch + 1, 0
        self.checkpoint()

    def validate(self, epoch: int) -> dict[str, float]:
        """Score the validation split; keep the best weights; decide early stopping."""
        cfg, progress, model, average = self.cfg, self.progress, self.model, self.average
        online = {}  # with an average, the online weights' scores are kept beside, for reading the curves
        if average is not None:
            online = {f"online_{k}": v for k, v in validation_metrics(model, self.source, self.val_ids, cfg).items()}
        with average.swapped(model) if average is not None else contextlib.nullcontext():
            scores = {**validation_metrics(model, self.source, self.val_ids, cfg), **online}
            score = scores["val_score"]
            if progress["step"] < self.floor["steps"]:
                pass  # before the floor no epoch is a candidate: the targets have not propagated yet
            elif progress["best_score"] is None or score < progress["best_score"]:
                progress["best_score"], progress["best_epoch"] = score, epoch
                progress["best_step"] = progress["step"]
                self.best_state = {k: v.clone() for k, v in checkpoint_state(model).items()}
            elif (cfg.patience and epoch - progress["best_epoch"] >= cfg.patience) or (
                    cfg.patience_steps and progress["step"] - progress["best_step"] >= cfg.patience_steps):
                progress["stopped_early"] = True
        model.train()
        if self.writer is not None:
            for name, value in scores.items():
                self.writer.add_scalar(f"eval/{name}", value, progress["step"])
        return scores

    def finish(self, stopped: bool, mixed: str) -> SuccessModel:
        """The returned weights (best epoch, or the average), the training log, ``model/`` and ``train_log.json``."""
        model = self.model
        if self.best_state is not None and not stopped:
            load_checkpoint_state(model, self.best_state)
        elif self.average is not None and not stopped:  # no validation: the average at the end
            self.average.copy_to(model)
        model.eval()
        model.training_log = {"config": self.cfg.to_dict(), "accelerate": dataclasses.asdict(self.acc),
                              "processes": self.world, "mixed_precision": mixed,
                              "train_episodes": len(self.train_ids), "val_episodes": len(self.val_ids),
                              **self.progress, "paused": stopped, "min_steps": self.floor["steps"],
                              "epoch_cap": self.epoch_cap}
        if self.out is not None and not stopped and self.main:
            model.save_pretrained(self.out / "model")
            write_json(self.out / "train_log.json", model.training_log, indent=2)
        self.accelerator.wait_for_everyone()
        return model
