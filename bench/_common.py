"""What every timing benchmark shares: the idle-machine check and the load it ran under.

Results are written and printed by :mod:`evta.results` (one schema for every bench and experiment script).

Timings taken while other work runs on the same cores measure the other work. A timing benchmark
calls :func:`require_idle` first: below a load average of ``IDLE_LOAD`` it goes on, above it refuses
unless ``--busy-ok`` was given, in which case every figure it writes carries the load beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evta.config import dataclass_from_args, opt
from evta.data.observations import DEFAULT_OBS_SET, OBS_SETS
from evta.results import config_parser, load_average

IDLE_LOAD = 0.5
OUT_DIR = Path(__file__).parent / "out"


@dataclasses.dataclass
class BenchOptions:
    """The options several benchmarks share, each written once: a benchmark's config takes one with
    ``same_as(BenchOptions, name, default=...)``."""

    size: int = opt(64, "image height and width, in pixels")
    threads: int = opt(2, "torch CPU threads")
    repeats: int = opt(3, "rounds of each measurement (the best is reported)")
    steps: int = opt(4, "timed steps per measurement")
    seed: int = opt(0, "random seed")
    frames: int = opt(61, "stored observations per episode")
    frame_skip: int = opt(2, "store (and render) every k-th env step (the main job: 2)")
    obs_set: str = opt(DEFAULT_OBS_SET, "what the model reads", choices=OBS_SETS)


def out_option(name: str) -> Any:
    """The ``--out`` option of benchmark ``name``: its JSON, bench/out/<name>.json by default."""
    return opt(str(OUT_DIR / f"{name}.json"), "JSON written here")


BUSY_OK_HELP = (f"time even when the 1-minute load average is above {IDLE_LOAD} (figures are then noisy; the load "
                "is recorded beside them)")
"""the help of ``--busy-ok``: a config field ``busy_ok`` (a benchmark that checks the load after other work) or
:func:`add_idle_argument`"""


def add_idle_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--busy-ok", action="store_true", help=BUSY_OK_HELP)


def busy_cores(seconds: float = 1.0) -> float | None:
    """CPU cores kept busy by everything on the machine over the next ``seconds`` (from /proc/stat): unlike
    the 1-minute load average it does not remember a benchmark that just finished."""
    def sample() -> tuple[int, int]:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
        return sum(fields[:8]), idle

    try:
        total0, idle0 = sample()
        time.sleep(seconds)
        total1, idle1 = sample()
    except (OSError, ValueError, IndexError):
        return None
    if total1 == total0:
        return 0.0
    return round((1.0 - (idle1 - idle0) / (total1 - total0)) * (os.cpu_count() or 1), 2)


def require_idle(args: argparse.Namespace, what: str) -> float:
    """Refuse to time on a busy machine unless ``--busy-ok``; returns (and prints) the load average.

    ``run_all.py`` checks the load once and passes ``--busy-ok`` to the benchmarks it runs one after the
    other (each one's start would otherwise see the previous one in the 1-minute average); the cores busy
    at each start are printed, so a figure taken beside other work shows it."""
    load = load_average()
    busy = busy_cores()
    if load >= IDLE_LOAD and not getattr(args, "busy_ok", False):
        sys.exit(f"{what}: the 1-minute load average is {load} (>= {IDLE_LOAD}): other work is running and "
                 "the timings would measure it. Wait until the machine is idle, or pass --busy-ok to time anyway.")
    print(f"{what}: load average {load}, {busy} of {os.cpu_count()} cores busy at the start", flush=True)
    return load


def parse_timing_config(cls: type, doc: str | None, what: str,
                        argv: Sequence[str] | None = None) -> tuple[Any, float]:
    """A timing benchmark's options (the dataclass ``cls``, ``--busy-ok`` added) and the load average it starts
    at; refuses a busy machine (:func:`require_idle`)."""
    parser = config_parser(cls, doc)
    add_idle_argument(parser)
    args = parser.parse_args(argv)
    return dataclass_from_args(cls, args), require_idle(args, what)


def cpu_has_bf16() -> bool:
    """Whether this CPU has native bf16 arithmetic (AMX or AVX-512-bf16) for autocast to pay off."""
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        return False
    return any(f in flags.split() for f in ("amx_bf16", "avx512_bf16"))
