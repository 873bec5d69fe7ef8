"""``evta demo``: the MetaWorld reward-quality benchmark, one command.

collect (calibrated noisy experts, expert demos, held-out splits with disjoint seeds) → augment (soft
failure targets) → train each method with the same backbone and budget (early stopping on a validation
split of its training data) → evaluate all on the same held-out data → ``DIR/results.json``,
``DIR/REPORT.md``, ``DIR/plots/*.png``. Rerunning the same command resumes: finished collection,
training and evaluation are reused. See :mod:`evta.pipelines.benchmark` for the presets and the protocol.

    evta demo --preset demo --out runs/demo                 # the main job (one seed)
    evta demo --preset demo --seeds 0 1 2 --out runs/demo   # mean ± std over 3 seeds
    evta demo --preset smoke --out /tmp/smoke               # a minute or two
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
from typing import Any

from evta.config import add_dataclass_arguments, dataclass_from_args, explicit_fields, opt, required, same_as
from evta.data.collect import CollectConfig
from evta.pipelines.benchmark import PRESETS, BenchmarkConfig, preset_config, run_benchmark


@dataclasses.dataclass
class DemoConfig:
    """The options of ``evta demo`` beyond the benchmark's settings (:class:`BenchmarkConfig`)."""

    out: str = required("output directory (created or resumed)")
    preset: str = opt("demo", "sizes and tasks: smoke (minutes, tests), demo (main job), full (hours); a flag given "
                              "on the command line always wins over the preset", choices=list(PRESETS))
    progress: bool = same_as(CollectConfig, "progress")


CONFIGS = (DemoConfig, BenchmarkConfig)
#: What each preset sets, per config class (shown in ``--help``; a flag given on the command line wins).
CONFIG_PRESETS: dict[str, dict[type, dict[str, Any]]] = {name: {BenchmarkConfig: values}
                                                        for name, values in PRESETS.items()}
#: BenchmarkConfig fields that are not options: ``--preset`` and ``--no-progress`` (DemoConfig) set them.
_NOT_OPTIONS = ("preset", "progress_bar")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, DemoConfig)
    add_dataclass_arguments(parser, BenchmarkConfig, skip=_NOT_OPTIONS,
                            presets={name: values[BenchmarkConfig] for name, values in CONFIG_PRESETS.items()})


def configs_from_args(args: argparse.Namespace) -> dict[type, Any]:
    """Each config of :data:`CONFIGS` as the command line gives it: the preset's values under the flags given."""
    opts = dataclass_from_args(DemoConfig, args)
    overrides = explicit_fields(BenchmarkConfig, args, skip=_NOT_OPTIONS)
    return {DemoConfig: opts, BenchmarkConfig: preset_config(opts.preset, progress_bar=opts.progress, **overrides)}


def run(args: argparse.Namespace) -> int:
    configs = configs_from_args(args)
    opts, cfg = configs[DemoConfig], configs[BenchmarkConfig]
    command = "evta " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["demo"] else ""
    results = run_benchmark(cfg, opts.out, command=command)
    for name, res in results.items():
        avg = res["average"]
        cells = " ".join(f"{k}={avg.get(k):.3f}" if avg.get(k) is not None else f"{k}=n/a"
                         for k in ("voc", "vroc", "mse", "tau_a", "brier", "ece"))
        print(f"{name:10s} {cells}")
    print(f"wrote {opts.out}/results.json, {opts.out}/REPORT.md and {opts.out}/plots/")
    return 0
