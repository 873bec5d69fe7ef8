"""``evta eval``: reward quality of a model on demonstrations and rollouts (:func:`evta.eval.evaluate.evaluate`)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from evta.config import add_dataclass_arguments, dataclass_from_args
from evta.data.store import open_store
from evta.eval import report
from evta.eval.evaluate import EvalConfig, evaluate
from evta.models.factory import load_model

CONFIGS = (EvalConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, EvalConfig)


def run(args: argparse.Namespace) -> int:
    cfg = dataclass_from_args(EvalConfig, args)
    suites = None
    if cfg.suites:
        try:
            suites = json.loads(Path(cfg.suites).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{cfg.suites}: no such suites file") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{cfg.suites}: not valid JSON ({exc})") from exc
        if not isinstance(suites, dict):
            raise ValueError(f"{cfg.suites}: expected a JSON object mapping task -> suite")
    demos, rollouts = open_store(cfg.demos), open_store(cfg.rollouts)
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    model = load_model(cfg.model)
    name = cfg.name or Path(cfg.model).resolve().name
    results = evaluate(model, demos, rollouts, every=cfg.every, suites=suites, max_curves=cfg.max_curves,
                       bins=cfg.bins)
    written = report.write_all({name: results}, cfg.out)
    avg = results["average"]
    print(" ".join(f"{k}={report.format_value(avg[k], digits=3)}" for k in report.METRIC_KEYS)
          + f"  ({len(results['tasks'])} tasks, {avg['n_demos']} demos, {avg['n_rollouts']} rollouts)")
    print(f"wrote {written['json'].parent}/results.json, results.md, results.csv, terminal.csv and "
          f"{len(written['plots'])} plots")
    return 0
