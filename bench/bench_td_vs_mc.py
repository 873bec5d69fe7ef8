"""One TD training step vs one MC step on the same batch (goal: TD / MC <= 1.3).

    .venv/bin/python bench/bench_td_vs_mc.py [--steps 8] [--repeats 3] [--threads 2] [--frame-skip 2] [--obs-set cameras]

A batch of 32 windows (as training draws them by default: anchors every 16 env steps, one tuple per chunk;
``--anchor-every 0`` gives 4 chunks of 8 consecutive anchors; the episodes of ``bench_training``: two 64x64 cameras, a 39-d
state and ``proprio``, read as ``--obs-set`` says, default ``cameras+proprio``; w=5, s=2) is built once
with ``training.build_batch`` for TD (it carries the ``x_t⁺`` frames too); MC uses the same batch. A step
is ``loss_and_stats`` + backward + AdamW step, as in ``train``. TD's extra cost is the target pass:
``p̂_θ⁻(x_t⁺)`` under no_grad, over the ``x_t⁺`` frames (one more per chunk than ``x_t``).

Rows:

* ``mc``: online forward + backward, as ``train`` runs it;
* ``td``: as ``train`` runs it (the EMA target in eval mode);
* ``mc, all rows`` / ``td, all rows``: the last transformer layer computed at every row, not only at the
  ``[REWARD]`` query (the same numbers; ``RewardModel.reward_row_only = False``);
* ``mc, one encoder call`` / ``td, one encoder call``: every frame of a pass through the conv encoder in one
  call instead of micro-batches of ``ConvEncoder.micro_batch`` images (the same numbers);
* ``td, bf16-target`` / ``td, bf16`` / ``mc, bf16``: ``TrainConfig.precision`` (bf16 autocast for the
  target pass, or for every forward pass); bf16 pays only on CPUs with AMX or AVX-512-bf16 (the JSON
  records whether this one has them);
* ``target pass`` / ``online fwd+bwd``: the two parts of a TD step timed alone.

FLOPs of each part are counted (``FlopCounterMode``), so the ratio can be read free of timing noise too.
Times are best of N interleaved steps; the benchmark refuses to time on a busy machine (``--busy-ok`` overrides). Writes bench/out/bench_td_vs_mc.json.
"""

from __future__ import annotations

import dataclasses
import statistics
import time

import torch

from _common import BenchOptions, cpu_has_bf16, out_option, parse_timing_config
from bench_training import counting_mode, make_episodes
from evta.config import opt, same_as
from evta.results import Column, machine, print_table, write_result
from evta.training.batching import build_batch, chunks_per_step, config_epoch_chunks
from evta.training.config import TrainConfig
from evta.training.objectives.base import forward_windows
from evta.training.objectives.loss import loss_and_stats, regression_targets
from evta.training.prepare import build_model
from evta.training.source import EpisodeSource


def one_step_setup(episodes, cfg: TrainConfig):
    """A model in train mode, its EMA target, an AdamW optimizer and one batch drawn as ``train`` draws its
    first step for ``cfg``: what a step benchmark times on."""
    source = EpisodeSource(episodes)
    ids = list(range(len(episodes)))
    model = build_model(source, ids, cfg).train()
    target = model.make_target()
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    chunks = config_epoch_chunks(source, ids, cfg, 0)[: chunks_per_step(cfg)]
    return model, target, optimizer, build_batch(source, chunks, cfg, model.observation_keys)


@dataclasses.dataclass
class TdVsMcConfig:
    """The options of ``bench_td_vs_mc.py``."""

    steps: int = opt(8, "timed steps per variant per repeat")
    repeats: int = same_as(BenchOptions, "repeats")
    threads: int = same_as(BenchOptions, "threads")
    frame_skip: int = same_as(BenchOptions, "frame_skip")
    chunk: int = opt(8, "consecutive anchors per chunk (with --anchor-every 0)")
    anchor_every: int = opt(TrainConfig.anchor_every, "anchors every k env steps, one tuple per chunk, as training does by default "
                             "(0: chunks of --chunk consecutive anchors)")
    batch_size: int = opt(32, "windows per training step")
    obs_set: str = same_as(BenchOptions, "obs_set")
    out: str = out_option("bench_td_vs_mc")


def main() -> None:
    args, load = parse_timing_config(TdVsMcConfig, __doc__, "bench_td_vs_mc")
    torch.set_num_threads(args.threads)

    episodes = make_episodes(6, 61, 64, args.frame_skip)
    td_cfg = TrainConfig(method="td", chunk=args.chunk, anchor_every=args.anchor_every,
                         batch_size=args.batch_size, text_encoder="hash",
                         progress_bar=False, obs_set=args.obs_set)
    mc_cfg = dataclasses.replace(td_cfg, method="mc")
    model, target, optimizer, batch = one_step_setup(episodes, td_cfg)

    micro = model.conv.micro_batch

    def step(cfg, tgt, row_only=True, micro_batch=micro):
        model.reward_row_only = target.reward_row_only = row_only
        model.conv.micro_batch = target.conv.micro_batch = micro_batch
        try:
            loss, _ = loss_and_stats(model, tgt, batch, cfg)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        finally:
            model.reward_row_only = target.reward_row_only = True
            model.conv.micro_batch = target.conv.micro_batch = micro

    def target_pass():
        regression_targets(batch, td_cfg, target)

    def online_pass():
        p = forward_windows(model, batch.tasks, batch.frames, batch.local)
        optimizer.zero_grad(set_to_none=True)
        p.sum().backward()

    variants = {"mc": lambda: step(mc_cfg, None), "td": lambda: step(td_cfg, target),
                "mc, all rows": lambda: step(mc_cfg, None, row_only=False),
                "td, all rows": lambda: step(td_cfg, target, row_only=False),
                "mc, one encoder call": lambda: step(mc_cfg, None, micro_batch=0),
                "td, one encoder call": lambda: step(td_cfg, target, micro_batch=0),
                "td, bf16-target": lambda: step(dataclasses.replace(td_cfg, precision="bf16-target"), target),
                "td, bf16": lambda: step(dataclasses.replace(td_cfg, precision="bf16"), target),
                "mc, bf16": lambda: step(dataclasses.replace(mc_cfg, precision="bf16"), None),
                "target pass": target_pass, "online fwd+bwd": online_pass}
    for fn in variants.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, fn in variants.items():  # interleaved
            for _ in range(args.steps):
                start = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - start)

    from torch.utils.flop_counter import FlopCounterMode

    def flops(fn) -> float:
        with counting_mode(target), FlopCounterMode(display=False) as counter:
            fn()
        return counter.get_total_flops()

    counted = {name: flops(fn) for name, fn in variants.items() if "bf16" not in name}
    best = {k: min(v) for k, v in times.items()}
    med = {k: statistics.median(v) for k, v in times.items()}
    rows = [{"variant": k, "ms_best": round(1000 * best[k], 1), "ms_median": round(1000 * med[k], 1),
             "vs_mc": round(best[k] / best["mc"], 2), "gflop": round(counted[k] / 1e9, 3) if k in counted else None}
            for k in variants]
    online_frames = len(next(iter(batch.frames.values())))
    target_frames = len(next(iter(batch.next_frames.values())))
    layout = f"anchors every {args.anchor_every} env steps" if args.anchor_every else f"chunk {args.chunk}"
    print(f"\none step on {len(batch.tasks)} windows ({layout}, frame_skip {args.frame_skip}); "
          f"x_t frames {online_frames}, x_t+ frames {target_frames}; obs set {args.obs_set}; {args.threads} threads")
    columns = [Column("variant"), Column("ms_best", "ms (best)", ".1f"), Column("ms_median", "ms (median)", ".1f"),
               Column("vs_mc", "vs mc", ".2f", "x"), Column("gflop", "GFLOP (- : as without bf16)", ".3f")]
    print_table(rows, columns)
    ratio = best["td"] / best["mc"]
    summary = {"td_over_mc": round(ratio, 2), "td_over_mc_median": round(med["td"] / med["mc"], 2),
               "flop_td_over_mc": round(counted["td"] / counted["mc"], 3),
               "td_all_rows_over_td": round(best["td, all rows"] / best["td"], 2),
               "flop_td_all_rows_over_td": round(counted["td, all rows"] / counted["td"], 3),
               "td_one_call_over_td": round(best["td, one encoder call"] / best["td"], 2),
               "mc_one_call_over_mc": round(best["mc, one encoder call"] / best["mc"], 2),
               "td_bf16_target_over_td": round(best["td, bf16-target"] / best["td"], 2),
               "td_bf16_over_td": round(best["td, bf16"] / best["td"], 2),
               "target_pass_share_of_td": round(best["target pass"] / best["td"], 2)}
    goal = "td / mc <= 1.3"
    config = {**vars(args), "x_t_frames": online_frames, "x_t_plus_frames": target_frames,
              "cpu_has_native_bf16": cpu_has_bf16()}
    write_result(args.out, "bench_td_vs_mc", config=config, rows=rows, columns=columns, summary=summary, goal=goal,
                 goal_met=ratio <= 1.3, headline=f"{summary['td_over_mc']}x (FLOPs {summary['flop_td_over_mc']}x)",
                 machine_info=machine(load, args.threads))
    print(f"TD/MC {summary['td_over_mc']}x (FLOPs {summary['flop_td_over_mc']}x); goal {goal}: "
          f"{'met' if ratio <= 1.3 else 'NOT met'}")

if __name__ == "__main__":
    main()
