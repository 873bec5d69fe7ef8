"""evta: success-probability reward models for robot RL (eVTA0, RLER).

Each sub-command is one thin module of this package: its options come from the config dataclasses it names in
``CONFIGS`` (``add_arguments(parser)``), and ``run(args) -> int`` builds those configs and calls the library
function that does the work. This file only dispatches; a command's module is imported only when it runs."""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": ("evta.cli.collect", "roll out a policy in MetaWorld and append episodes to a store"),
    "calibrate": ("evta.cli.calibrate", "measure a per-task noise schedule that gives mixed rollouts"),
    "calibrate-bc": ("evta.cli.calibrate_bc", "choose per task how many expert demos a behaviour-cloned policy learns from, for mixed rollouts"),
    "train": ("evta.cli.train", "train a reward model (TD, MC or progress) on a store"),
    "train-dist": ("evta.cli.train_dist", "train on several processes or GPUs (accelerate DDP, bf16, accumulation; the Qwen3-VL preset)"),
    "score": ("evta.cli.score", "write per-step success probabilities for every episode of a store"),
    "augment": ("evta.cli.augment", "assign soft terminal targets to failed episodes (SRPO style)"),
    "eval": ("evta.cli.eval", "evaluate reward quality: VOC, VROC, terminal MSE, Kendall tau_a, calibration"),
    "demo": ("evta.cli.demo", "the MetaWorld benchmark: collect, augment, train each method, evaluate, report"),
    "relabel": ("evta.cli.relabel", "write dense rewards r = p - 1 for every stored episode"),
    "rl": ("evta.cli.rl", "fine-tune a policy with a chosen reward and algorithm (one table cell)"),
    "rler": ("evta.cli.rler", "RL with Evolving Rewards: the closed loop and the fixed-reward baseline"),
    "import": ("evta.cli.import_data", "import LeRobot / HDF5 datasets into an episode store"),
    "export": ("evta.cli.export", "export an episode store to the paper's HDF5 layout or a LeRobot v3.0 dataset"),
    "serve": ("evta.cli.serve", "serve batched scoring over HTTP"),
    "convert-release": ("evta.cli.convert_release", "convert a checkpoint of the authors' released eVTA0 code into an evta model directory"),
}


class CLIError(Exception):
    """A bad command-line argument; printed as one line, exit status 2."""


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="evta", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or only == name:
            try:
                importlib.import_module(module).add_arguments(p)
            except ModuleNotFoundError as exc:
                if only == name:
                    raise CLIError(f"command {name!r} is not available: {exc}") from exc
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        if command not in COMMANDS:
            build_parser(only="").parse_args(argv or ["--help"])
            return 2
        parser = build_parser(only=command)
        args = parser.parse_args(argv)
        return int(importlib.import_module(COMMANDS[command][0]).run(args) or 0)
    except CLIError as exc:
        print(f"evta {command}: error: {exc}", file=sys.stderr)
        return 2
    except (ValueError, RuntimeError, FileNotFoundError, OSError) as exc:
        print(f"evta {command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
