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

import dataclasses
import statistics
import time

import torch

from _common import BenchOptions, out_option, parse_timing_config
from bench_td_vs_mc import one_step_setup
from bench_training import counting_mode, make_episodes
from evta.config import opt, same_as
from evta.results import Column, machine, print_table, write_result
from evta.training.config import TrainConfig
from evta.training.objectives.loss import loss_and_stats


def parse_channels(text: str) -> tuple[int, ...]:
    try:
        channels = tuple(int(c) for c in text.split("-"))
    except ValueError:
        raise SystemExit(
            f"bench_conv_width: --channels: channel set {text!r}: expected numbers joined by '-', e.g. 16-32-64-128") from None
    if not channels or min(channels) < 1:
        raise SystemExit(f"bench_conv_width: --channels: channel set {text!r}: channels must be positive")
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


@dataclasses.dataclass
class ConvWidthConfig:
    """The options of ``bench_conv_width.py``."""

    channels: list[str] = opt(["32-64-64-128", "16-32-64-128", "16-32-32-64"],  # the earlier one first
                              "channel sets to compare, each as numbers joined by '-'; the first is the reference",
                              nargs="+")
    steps: int = opt(6, "timed calls per variant per repeat")
    repeats: int = same_as(BenchOptions, "repeats")
    threads: int = same_as(BenchOptions, "threads", default=1)
    images: int = opt(256, "frames per encoder pass (one camera)")
    out: str = out_option("bench_conv_width")


def main() -> None:
    args, load = parse_timing_config(ConvWidthConfig, __doc__, "bench_conv_width")
    torch.set_num_threads(args.threads)

    episodes = make_episodes(6, 61, 64, 2)
    candidates = [Candidate(parse_channels(c), episodes, args.images) for c in args.channels]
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
    columns = [Column("channels"), Column("parameters", "conv params")]
    for key, label in (("td_step", "TD step"), ("mc_step", "MC step"), ("encode", "encode")):
        columns += [Column(f"{key}_ms_best", f"{label} ms", ".1f"), Column(f"{key}_ms_median", "(median)", ".1f"),
                    Column(f"{key}_speedup", "speedup", ".2f", "x"), Column(f"{key}_flop_ceiling", "(FLOPs)", ".2f", "x")]
    print_table(rows, columns)
    write_result(args.out, "bench_conv_width", config=vars(args), rows=rows, columns=columns,
                 headline=", ".join(f"{'-'.join(map(str, r['channels']))}: TD step {r['td_step_speedup']}x "
                                    f"(FLOPs {r['td_step_flop_ceiling']}x)" for r in rows[1:]),
                 machine_info=machine(load, args.threads))

if __name__ == "__main__":
    main()
