"""Scoring one trajectory: the per-frame cache vs window-by-window re-encoding, both batched, side by side.

    .venv/bin/python bench/bench_scoring.py [--frames 201] [--windows 5 8] [--threads 2] [--repeats 5]

Model: the small RewardModel (conv encoder shared by two 64x64 cameras + a 39-d state MLP, 2-layer
temporal transformer, d=128). Every stored observation is an anchor (``predict``), as when relabelling.

* ``cached``: ``model.predict(episode)``: each frame encoded once (``compact``), windows gathered from
  the features, ``score_features`` in batches of 256 windows;
* ``per-window``: each batch of ``--batch`` windows encodes all of its windows' frames (a frame appears
  in up to ``w`` windows, so it is encoded up to ``w`` times), then the same ``score_features``.

Both give the same probabilities (checked). The ratio cannot exceed the frames a window re-encodes: with
``E`` the encode cost of one frame and ``S`` the scoring cost of one window, the ceiling is
``(f·E + S) / (E + S)`` with ``f`` the average number of real (non-padding) frames per window (< w).
The table prints ``E``, ``S`` (timed, and counted in FLOPs) and both ceilings next to the measured ratio:
a goal above ``f`` (4.9 at w=5 over a 201-frame trajectory) is out of reach by construction. Runs alternate cached /
per-window so machine load drifts hit both; times are best of N (the ratio of medians is printed too);
the machine is shared and noisy: read ratios, not times.
Writes bench/out/bench_scoring.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np
import torch

from _common import BenchOptions, out_option, parse_timing_config
from evta.config import opt, same_as
from evta.data.episode import Episode
from evta.data.windows import PAD, window_indices
from evta.models.reward_model import ModelConfig, RewardModel
from evta.results import Column, machine, print_table, write_result

TASK = "push the puck to the goal"


def make_episode(frames: int, size: int, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    return Episode(task=TASK, observations={
        "corner": rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8),
        "gripperPOV": rng.integers(0, 256, (frames, size, size, 3), dtype=np.uint8),
        "state": rng.standard_normal((frames, 39)).astype(np.float32)}, success=True)


@torch.no_grad()
def score_per_window(model: RewardModel, ep: Episode, batch: int) -> np.ndarray:
    """Window-by-window re-encoding, batched: every window's frames are encoded, duplicates included."""
    indices = window_indices(np.arange(ep.num_frames), model.window, model.stride)
    out = []
    for start in range(0, len(indices), batch):
        part = indices[start:start + batch]
        flat = part.reshape(-1)
        real = flat[flat != PAD]
        local = np.full(flat.shape, PAD, dtype=np.int64)
        local[flat != PAD] = np.arange(len(real))
        features = model.encode_frames(model.frames_to_tensors(ep.observations, real))
        windows, mask = model.windows_from_features(features, local.reshape(part.shape))
        out.append(model.score_features([ep.task] * len(part), windows, mask))
    return torch.cat(out).numpy()


def timed(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


@torch.no_grad()
def component_costs(model: RewardModel, ep: Episode, repeats: int) -> tuple[float, float]:
    """``E`` (s per frame encoded) and ``S`` (s per window scored), each in batches of 256."""
    frames = np.arange(min(256, ep.num_frames))
    tensors = model.frames_to_tensors(ep.observations, frames)
    enc = min(timed(lambda: model.encode_frames(tensors), repeats)) / len(frames)
    feats = model.encode_frames(tensors)
    local = window_indices(frames, model.window, model.stride)
    windows, mask = model.windows_from_features(feats, local)
    tasks = [ep.task] * len(frames)
    score = min(timed(lambda: model.score_features(tasks, windows, mask), repeats)) / len(frames)
    return enc, score


@torch.no_grad()
def component_flops(model: RewardModel, ep: Episode) -> tuple[float, float]:
    """FLOPs of encoding one frame and of scoring one window (counted, so free of timing noise)."""
    from torch.utils.flop_counter import FlopCounterMode

    frames = np.arange(min(64, ep.num_frames))
    tensors = model.frames_to_tensors(ep.observations, frames)
    with FlopCounterMode(display=False) as counter:
        feats = model.encode_frames(tensors)
    enc = counter.get_total_flops() / len(frames)
    windows, mask = model.windows_from_features(feats, window_indices(frames, model.window, model.stride))
    model.train()  # eval mode takes torch's fused encoder-layer kernel, which the counter cannot see into
    try:
        with FlopCounterMode(display=False) as counter:
            model.score_features([ep.task] * len(frames), windows, mask)
    finally:
        model.eval()
    return enc, counter.get_total_flops() / len(frames)


def run_one(window: int, row_only: bool, args: argparse.Namespace) -> dict:
    ep = make_episode(args.frames, args.size)
    torch.manual_seed(0)
    model = RewardModel(ModelConfig(obs_spec=ep.spec(), window=window, stride=args.stride,
                                    text_encoder="hash")).eval()
    model.reward_row_only = row_only
    cached = model.predict(ep)
    naive = score_per_window(model, ep, args.batch)
    max_diff = float(np.abs(cached - naive).max())
    assert max_diff < 1e-4, f"cached and per-window scoring disagree by {max_diff}"

    t_cached, t_naive = [], []
    for _ in range(args.repeats):  # alternate, so load drift hits both
        t_cached += timed(lambda: model.predict(ep), 1)
        t_naive += timed(lambda: score_per_window(model, ep, args.batch), 1)
    c, n = min(t_cached), min(t_naive)  # best of N: the least-disturbed run on a shared machine
    enc, score = component_costs(model, ep, args.repeats)
    idx = window_indices(np.arange(ep.num_frames), window, args.stride)
    per_window = float((idx != PAD).sum(1).mean())
    ceiling = (per_window * enc + score) / (enc + score)
    flop_enc, flop_score = component_flops(model, ep)
    flop_ceiling = (per_window * flop_enc + flop_score) / (flop_enc + flop_score)
    return {"window": window, "last_layer": "reward row" if row_only else "all rows", "stride": args.stride, "frames": ep.num_frames, "windows": ep.num_frames,
            "cached_s": round(c, 4), "per_window_s": round(n, 4),
            "cached_windows_per_s": round(ep.num_frames / c, 1), "per_window_windows_per_s": round(ep.num_frames / n, 1),
            "speedup": round(n / c, 2), "speedup_median": round(statistics.median(t_naive) / statistics.median(t_cached), 2), "frames_per_window": round(per_window, 2),
            "encode_ms_per_frame": round(1000 * enc, 3), "score_ms_per_window": round(1000 * score, 3),
            "ceiling": round(ceiling, 2), "mflop_per_frame": round(flop_enc / 1e6, 2),
            "mflop_per_window": round(flop_score / 1e6, 2), "flop_ceiling": round(flop_ceiling, 2),
            "max_abs_diff": max_diff}


COLUMNS = [Column("window", "w"), Column("last_layer", "last layer"),
           Column("cached_windows_per_s", "cached win/s", ".1f"), Column("per_window_windows_per_s", "per-window win/s", ".1f"),
           Column("speedup", "speedup", ".2f", "x"), Column("speedup_median", "(median)", ".2f", "x"),
           Column("frames_per_window", "frames/win", ".2f"), Column("encode_ms_per_frame", "E ms/frame", ".3f"),
           Column("score_ms_per_window", "S ms/win", ".3f"), Column("ceiling", "ceiling", ".2f", "x"),
           Column("mflop_per_frame", "MFLOP E", ".1f"), Column("mflop_per_window", "MFLOP S", ".1f"),
           Column("flop_ceiling", "FLOP ceiling", ".2f", "x")]


@dataclasses.dataclass
class ScoringConfig:
    """The options of ``bench_scoring.py``."""

    frames: int = opt(201, "stored observations in the trajectory")
    windows: list[int] = opt([5, 8], "window lengths w to measure", nargs="+")
    stride: int = opt(2, "window stride, in env steps")
    size: int = same_as(BenchOptions, "size")
    batch: int = opt(64, "windows per batch for per-window scoring")
    threads: int = same_as(BenchOptions, "threads")
    repeats: int = same_as(BenchOptions, "repeats", default=5)
    last_layer: str = opt("both", "the last transformer layer at the [REWARD] row only (as shipped), at every row, or both", choices=["both", "reward-row", "all-rows"])
    out: str = out_option("bench_scoring")


def main() -> None:
    args, load = parse_timing_config(ScoringConfig, __doc__, "bench_scoring")
    torch.set_num_threads(args.threads)

    modes = {"both": [False, True], "reward-row": [True], "all-rows": [False]}[args.last_layer]
    rows = [run_one(w, row_only, args) for w in args.windows for row_only in modes]
    print_table(rows, COLUMNS, title=f"scoring a {args.frames}-frame trajectory, 2 cameras {args.size}x{args.size} "
                f"+ state, s={args.stride}, {args.threads} threads")
    main_row = next((r for r in rows if r["window"] == 5 and r["last_layer"] == "reward row"),
                    next((r for r in rows if r["window"] == 5), rows[0]))
    of_ceiling = round(main_row["speedup"] / main_row["flop_ceiling"], 3)
    goal = "cached speedup >= 0.95 of its FLOP ceiling at w=5"
    summary = {"speedup_w5": main_row["speedup"], "ceiling_w5": main_row["ceiling"],
               "flop_ceiling_w5": main_row["flop_ceiling"], "of_flop_ceiling_w5": of_ceiling}
    write_result(args.out, "bench_scoring", config=vars(args), rows=rows, columns=COLUMNS, summary=summary,
                 goal=goal, goal_met=of_ceiling >= 0.95,
                 headline=f"{summary['speedup_w5']}x (FLOP ceiling {summary['flop_ceiling_w5']}x)",
                 machine_info=machine(load, args.threads))
    print(f"goal {goal}: {of_ceiling} of the ceiling, {'met' if of_ceiling >= 0.95 else 'NOT met'}")

if __name__ == "__main__":
    main()
