"""The conv encoder's width: training-step and scoring cost per channel set, side by side in one run.

    .venv/bin/python bench/bench_conv_width.py            # --channels 32-64-64-128 16-32-64-128 16-32-32-64
    .venv/bin/python bench/bench_conv_width.py --threads 1 --steps 6 --repeats 3

For each channel set (``TrainConfig.conv_channels``, one number per stride-2 layer) a model is built on the
episodes of ``bench_training`` (two 64x64 cameras and ``proprio``, read as ``cameras+proprio``), and one
batch of 32 windows is drawn as training draws it (anchors every 16 env steps). Per set it times, interleaved
with the other sets: a TD step and an MC step (``loss_and_stats`` + backward + AdamW step, as ``train`` runs
them) and the conv encoder's forward pass over 256 frames (what scoring pays per frame). FLOPs of each are
counted (``FlopCounterMode``), so every timing ratio has its FLOP-count ceiling beside it. The main job
trains each method on one thread (two methods at once), hence ``--threads 1`` by default.

Times are best of N with the median beside them; the benchmark refuses to time on a busy machine (``--busy-ok``
overrides, and the load is printed either way). Writes bench/out/bench_conv_width.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from pathlib import Path

import torch

from evta.training.loop import TrainConfig, loss_and_stats

try:
    from _common import machine, parse_timing_args, write_json
    from bench_td_vs_mc import one_step_setup
    from bench_training import counting_mode, make_episodes
except ImportError:  # run from the repository root
    from bench._common import machine, parse_timing_args, write_json
    from bench.bench_td_vs_mc import one_step_setup
    from bench.bench_training import counting_mode, make_episodes


def parse_channels(text: str) -> tuple[int, ...]:
    try:
        channels = tuple(int(c) for c in text.split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"channel set {text!r}: expected numbers joined by '-', e.g. 16-32-64-128") from None
    if not channels or min(channels) < 1:
        raise argparse.ArgumentTypeError(f"channel set {text!r}: channels must be positive")
    return channels


class Candidate:
    """One channel set: its TD and MC step on a shared batch layout, and its encoder pass."""

    def __init__(self, channels: tuple[int, ...], episodes, images: int):
        self.channels = channels
        self.td_cfg = TrainConfig(method="td", text_encoder="hash", progress_bar=False, conv_channels=channels)
        self.mc_cfg = dataclasses.replace(self.td_cfg, method="mc")
        self.model, self.target, self.optimizer, self.batch = one_step_setup(episodes, self.td_cfg)
        camera = self.model.image_keys[0]
        self.frames = torch.from_numpy(episodes[0].observations[camera][:1]).repeat(images, 1, 1, 1)

    def step(self, cfg: TrainConfig, target) -> None:
        loss, _ = loss_and_stats(self.model, target, self.batch, cfg)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

    def variants(self) -> dict[str, object]:
        def encode():
            with torch.no_grad():
                self.model.conv(self.frames)

        return {"td step": lambda: self.step(self.td_cfg, self.target), "mc step": lambda: self.step(self.mc_cfg, None),
                "encode": encode}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--channels", type=parse_channels, nargs="+",
                        default=[(32, 64, 64, 128), (16, 32, 64, 128), (16, 32, 32, 64)],  # the earlier one first
                        help="channel sets to compare, each as numbers joined by '-'; the first is the reference")
    parser.add_argument("--steps", type=int, default=6, help="timed calls per variant per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--images", type=int, default=256, help="frames per encoder pass (one camera)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "out" / "bench_conv_width.json"))
    args, load = parse_timing_args(parser, "bench_conv_width")
    torch.set_num_threads(args.threads)

    episodes = make_episodes(6, 61, 64, 2)
    candidates = [Candidate(c, episodes, args.images) for c in args.channels]
    calls = {(c.channels, name): fn for c in candidates for name, fn in c.variants().items()}
    for fn in calls.values():
        fn()  # warm-up
    times: dict[tuple, list[float]] = {k: [] for k in calls}
    for _ in range(args.repeats):
        for key, fn in calls.items():  # interleaved across channel sets
            for _ in range(args.steps):
                start = time.perf_counter()
                fn()
                times[key].append(time.perf_counter() - start)

    from torch.utils.flop_counter import FlopCounterMode

    def flops(candidate: Candidate, fn) -> float:
        with counting_mode(candidate.target), FlopCounterMode(display=False) as counter:
            fn()
        return counter.get_total_flops()

    counted = {(c.channels, name): flops(c, fn) for c in candidates for name, fn in c.variants().items()}
    ref = candidates[0].channels
    rows = []
    for c in candidates:
        row: dict[str, object] = {"channels": list(c.channels),
                                  "parameters": sum(p.numel() for p in c.model.conv.parameters())}
        for name in ("td step", "mc step", "encode"):
            best, med = min(times[(c.channels, name)]), statistics.median(times[(c.channels, name)])
            key = name.replace(" ", "_")
            row[f"{key}_ms_best"] = round(1000 * best, 1)
            row[f"{key}_ms_median"] = round(1000 * med, 1)
            row[f"{key}_gflop"] = round(counted[(c.channels, name)] / 1e9, 4)
            row[f"{key}_speedup"] = round(min(times[(ref, name)]) / best, 2)
            row[f"{key}_flop_ceiling"] = round(counted[(ref, name)] / counted[(c.channels, name)], 2)
        rows.append(row)

    print(f"\nconv encoder width, {args.threads} thread(s); batch of {len(candidates[0].batch.tasks)} windows "
          f"(anchors every {TrainConfig.anchor_every} env steps), encoder pass over {args.images} frames; "
          f"speedups against {'-'.join(map(str, ref))}, FLOP-count ceiling in brackets")
    print(f"{'channels':>14s} {'conv params':>11s} {'TD step ms':>11s} {'(median)':>9s} {'speedup':>16s} "
          f"{'MC step ms':>11s} {'speedup':>16s} {'encode ms':>10s} {'speedup':>16s}")
    for r in rows:
        name = "-".join(map(str, r["channels"]))

        def ratio(key: str, r: dict = r) -> str:
            return f"{r[f'{key}_speedup']:.2f}x ({r[f'{key}_flop_ceiling']:.2f}x)"

        print(f"{name:>14s} {r['parameters']:>11d} {r['td_step_ms_best']:>11.1f} {r['td_step_ms_median']:>9.1f} "
              f"{ratio('td_step'):>16s} {r['mc_step_ms_best']:>11.1f} {ratio('mc_step'):>16s} "
              f"{r['encode_ms_best']:>10.1f} {ratio('encode'):>16s}")
    result = {"benchmark": "bench_conv_width", "rows": rows, "threads": args.threads, "images": args.images,
              "steps": args.steps, "repeats": args.repeats, "load_at_start": load,
              "load_avg_at_end": list(os.getloadavg()), **machine()}
    write_json(result, args.out)
    print(f"load {load} at the start, {os.getloadavg()[0]:.2f} at the end; wrote {args.out}")


if __name__ == "__main__":
    main()
