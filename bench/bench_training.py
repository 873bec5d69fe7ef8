"""Training throughput: trajectory chunks (each frame encoded once per network) vs per-window batches.

    .venv/bin/python bench/bench_training.py [--chunks 8 16 32] [--steps 6] [--threads 2] [--obs-set cameras]

Data: 6 episodes of 61 stored frames, two 64x64 cameras, a 39-d state and ``proprio`` (its first 4 values,
as MetaWorld stores them), storing every environment step
(frame_skip 1: a window's frames are every 2nd stored frame, so consecutive anchors share none) or every
2nd step (frame_skip 2, ``evta collect --frame-skip 2``: consecutive anchors share w-1 frames); the small RewardModel (d=128,
2 layers) reading ``--obs-set`` (default ``cameras+proprio``; the cameras are most of a step's cost under every
set); w=5, s=2; 32 windows per optimizer step. One step = ``training.build_batch`` +
``loss_and_stats`` + backward + AdamW step, exactly what ``train`` runs.

* ``chunk=C``: a batch is 32/C chunks of C consecutive anchors; the frames a chunk's windows need are
  encoded once by the online network (for ``x_t``) and once by the EMA target (for ``x_t⁺``, TD only);
* ``per-window`` (chunk=1): every window's frames are encoded on their own (up to 5 online + 6 target).

The table also gives the frames each network encodes per window, which bounds the ratio: the conv
encoder (forward + backward online, forward only for the target) is most of a step. Modes alternate
inside each repeat so machine-load drift hits all alike; rates are best-of-N steps (the least disturbed
on a shared machine), with the ratio of medians beside them. Read ratios, not absolute rates.
Writes bench/out/bench_training.json.
"""

from __future__ import annotations

import contextlib
import dataclasses
import statistics
import time

import numpy as np
import torch

from _common import BenchOptions, out_option, parse_timing_config
from evta.config import opt, same_as
from evta.data.episode import Episode
from evta.data.observations import DEFAULT_OBS_SET
from evta.results import Column, machine, print_table, write_result
from evta.training.batching import build_batch, epoch_chunks
from evta.training.config import TrainConfig
from evta.training.objectives.loss import loss_and_stats
from evta.training.prepare import build_model
from evta.training.source import EpisodeSource


def make_episodes(n: int, frames: int, size: int, frame_skip: int = 1) -> list[Episode]:
    """Random MetaWorld-like episodes: two cameras, the 39-d state and ``proprio`` = state[:, :4]."""
    rng = np.random.default_rng(0)
    episodes = []
    for i in range(n):
        state = rng.standard_normal((frames, 39)).astype(np.float32)
        episodes.append(Episode(task=["push the puck", "open the drawer"][i % 2], observations={
            "corner": rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8),
            "gripperPOV": rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8),
            "state": state, "proprio": state[:, :4].copy()}, success=i % 2 == 0, name=f"ep{i}",
            frame_skip=frame_skip))
    return episodes


@contextlib.contextmanager
def counting_mode(target):
    """The EMA target runs in eval mode, where torch's fused transformer kernel hides its FLOPs from the
    counter; count it in train mode (the same math: dropout is 0)."""
    if target is None:
        yield
        return
    target.train()
    try:
        yield
    finally:
        target.eval()


class Trainer:
    """One model + optimizer (+ target) for a method and chunk size, stepping through fixed batches."""

    def __init__(self, episodes, method: str, chunk: int, batch_size: int, obs_set: str = DEFAULT_OBS_SET):
        self.cfg = TrainConfig(method=method, chunk=chunk, batch_size=batch_size, text_encoder="hash",
                               progress_bar=False, seed=0, obs_set=obs_set)
        self.source = EpisodeSource(episodes)
        ids = list(range(len(episodes)))
        self.model = build_model(self.source, ids, self.cfg).train()
        self.target = self.model.make_target() if method == "td" else None
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=self.cfg.lr)
        chunks = epoch_chunks(self.source, ids, chunk, 0, 0, self.cfg.stride)
        per_step = max(1, batch_size // chunk)
        self.batches = [chunks[j:j + per_step] for j in range(0, len(chunks) - per_step + 1, per_step)]
        self.keys = self.model.observation_keys
        self.i = 0

    def batch(self):
        chunks = self.batches[self.i % len(self.batches)]
        self.i += 1
        return build_batch(self.source, chunks, self.cfg, self.keys)

    def step(self) -> int:
        batch = self.batch()
        loss, _ = loss_and_stats(self.model, self.target, batch, self.cfg)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        return len(batch.tasks)

    def flops_per_window(self) -> float:
        """Counted FLOPs of one whole step (forward, target pass, backward) per window: the work ratio,
        free of timing noise."""
        from torch.utils.flop_counter import FlopCounterMode

        with counting_mode(self.target), FlopCounterMode(display=False) as counter:
            n = self.step()
        return counter.get_total_flops() / n

    def frames_per_window(self) -> tuple[float, float]:
        online = target = windows = 0
        for chunks in self.batches:
            b = build_batch(self.source, chunks, self.cfg, self.keys)
            windows += len(b.tasks)
            online += len(next(iter(b.frames.values())))
            target += len(next(iter(b.next_frames.values()))) if b.next_frames is not None else 0
        return online / windows, target / windows


@dataclasses.dataclass
class TrainingConfig:
    """The options of ``bench_training.py``."""

    chunks: list[int] = opt([8, 16], "chunk sizes compared with 1", nargs="+")
    frame_skips: list[int] = opt([1, 2], "episodes storing every step (1) or every 2nd step (2, as collection stores them)", nargs="+")
    methods: list[str] = opt(["td", "mc"], "training objectives measured", nargs="+")
    episodes: int = opt(6, "episodes of the synthetic data")
    frames: int = same_as(BenchOptions, "frames")
    size: int = same_as(BenchOptions, "size")
    batch_size: int = opt(32, "windows per training step")
    steps: int = opt(4, "timed steps per mode per repeat")
    repeats: int = same_as(BenchOptions, "repeats", default=2)
    threads: int = same_as(BenchOptions, "threads")
    obs_set: str = same_as(BenchOptions, "obs_set")
    flops_only: bool = opt(False, "count FLOPs, skip the timing (fast, noise-free)")
    out: str = out_option("bench_training")


def main() -> None:
    args, load_at_start = parse_timing_config(TrainingConfig, __doc__, "bench_training")
    torch.set_num_threads(args.threads)
    rows = []
    for frame_skip, method in [(f, m) for f in args.frame_skips for m in args.methods]:
        episodes = make_episodes(args.episodes, args.frames, args.size, frame_skip)
        modes = [1] + args.chunks
        trainers = {c: Trainer(episodes, method, c, args.batch_size, args.obs_set) for c in modes}
        flops = {c: t.flops_per_window() for c, t in trainers.items()}  # also the warm-up step
        times: dict[int, list[float]] = {c: [] for c in modes}
        for _ in range(0 if args.flops_only else args.repeats):
            for c in modes:  # alternate modes inside each repeat
                for _ in range(args.steps):
                    start = time.perf_counter()
                    n = trainers[c].step()
                    times[c].append((time.perf_counter() - start) / n)
        nan = float("nan")
        base = min(times[1], default=nan)
        base_median = statistics.median(times[1]) if times[1] else nan
        for c in modes:
            online, target = trainers[c].frames_per_window()
            per_window = min(times[c], default=nan)  # best of N: the least-disturbed step on a shared machine
            rows.append({"frame_skip": frame_skip, "method": method, "chunk": c,
                         "mode": "per-window" if c == 1 else f"chunk={c}",
                         "windows_per_s": round(1.0 / per_window, 1), "speedup": round(base / per_window, 2),
                         "speedup_median": round(base_median / statistics.median(times[c]), 2) if times[c] else nan,
                         "mflop_per_window": round(flops[c] / 1e6, 1), "flop_speedup": round(flops[1] / flops[c], 2),
                         "online_frames_per_window": round(online, 2), "target_frames_per_window": round(target, 2)})

    print(f"\ntraining steps of {args.batch_size} windows, obs set {args.obs_set} (2 cameras {args.size}x{args.size}), "
          f"w=5 s=2, {args.threads} threads")
    columns = [Column("frame_skip", "skip"), Column("method"), Column("mode"), Column("windows_per_s", "windows/s", ".1f"),
               Column("speedup", "vs per-window", ".2f", "x"), Column("speedup_median", "(median)", ".2f", "x"),
               Column("online_frames_per_window", "online fr/win", ".2f"),
               Column("target_frames_per_window", "target fr/win", ".2f"),
               Column("mflop_per_window", "MFLOP/win", ".1f"), Column("flop_speedup", "FLOP ratio", ".2f", "x")]
    print_table(rows, columns)
    default = {f"{r['method']}/skip{r['frame_skip']}": r["speedup"] for r in rows if r["chunk"] == 8}
    best = {f"{m}/skip{f}": max(r["speedup"] for r in rows if r["method"] == m and r["frame_skip"] == f)
            for m in args.methods for f in args.frame_skips}
    flop8 = {f"{r['method']}/skip{r['frame_skip']}": r["flop_speedup"] for r in rows if r["chunk"] == 8}
    goal = "chunked / per-window windows/s >= 3.5"
    met = {m: v >= 3.5 for m, v in default.items()}
    print(f"goal {goal} at the default chunk=8: {met}")
    write_result(args.out, "bench_training", config=vars(args), rows=rows, columns=columns,
                 summary={"speedup_chunk8": default, "best_speedup": best, "flop_speedup_chunk8": flop8,
                          "goal_met_at_default_chunk": met},
                 goal=goal, goal_met=all(met.values()) if met else None,
                 headline=", ".join(f"{k} {v}x (FLOPs {flop8.get(k, '?')}x)" for k, v in default.items())
                 or "no chunk=8 row", machine_info=machine(load_at_start, args.threads))

if __name__ == "__main__":
    main()
