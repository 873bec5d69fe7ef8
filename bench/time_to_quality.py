"""Time to quality: the main job (`evta demo --preset demo`, one seed) timed stage by stage, with the quality it reaches.

    .venv/bin/python bench/time_to_quality.py --out runs/ttq                       # baseline + the levers this CPU has
    .venv/bin/python bench/time_to_quality.py --out runs/ttq --variants baseline every-frame
    .venv/bin/python bench/time_to_quality.py --out runs/ttq --data-from runs/demo  # reuse collected data

Each variant is the main job with a few flags changed (``VARIANTS``), run as its own ``evta demo``
process into ``OUT/<variant>``, one after another on the same data: the first variant collects (or
``--data-from`` lends its collected data and collection times), the others link to that data, so
only what a variant changes differs. Per variant the table gives wall time per stage (collection,
soft-target augmentation, training and evaluation of each method; methods train two at a time, as in
the main job, so the training stage's wall time is the longer of each pair), the whole process's wall
time, the load average before and after, and per method the held-out metrics (VOC, VROC, terminal
MSE, τ_a) and the validation score its epoch was chosen on (Brier on the validation split of the
training rollouts: lower is better). With ``--spread RESULTS.json`` (a multi-seed ``results.json``),
a variant's held-out metrics are compared with the baseline's within one seed-spread.

The benchmark refuses to start on a busy machine (1-minute load average >= 0.5) unless ``--busy-ok``.
A finished variant is reused when the command is rerun (``evta demo`` resumes). Writes
``OUT/time_to_quality.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from _common import BUSY_OK_HELP, cpu_has_bf16, require_idle
from evta.config import opt, required
from evta.results import Column, load_average, machine, parse_config, print_table, write_json, write_result

#: name -> (extra `evta demo` flags, what it changes)
VARIANTS: dict[str, tuple[list[str], str]] = {
    "baseline": ([], "the main job as shipped"),
    "bf16-target": (["--precision", "bf16-target"], "TD target pass under bf16 autocast"),
    "bf16": (["--precision", "bf16"], "the whole forward pass under bf16 autocast"),
    "every-frame": (["--anchor-every", "0"], "every stored frame an anchor, chunks of 8 consecutive anchors"),
    "workers-1": (["--workers", "1"], "collection with one worker process (collects its own data)"),
    "narrow-encoder": (["--conv-channels", "16", "32", "32", "64"], "a narrower conv encoder (16-32-32-64)"),
}
METRICS = ("voc", "vroc", "mse", "tau_a")
HIGHER_BETTER = {"voc": True, "vroc": True, "mse": False, "tau_a": True}


def default_variants() -> list[str]:
    names = ["baseline", "every-frame"]
    if cpu_has_bf16():
        names[1:1] = ["bf16-target", "bf16"]
    return names


def link_data(src: Path, dst: Path, seed: int) -> None:
    """Let ``dst`` use ``src``'s collected data of ``seed`` (a symlink) and its collection and augmentation times."""
    data = dst / "data" / f"seed{seed}"
    if not data.exists():
        data.parent.mkdir(parents=True, exist_ok=True)
        data.symlink_to((src / "data" / f"seed{seed}").resolve(), target_is_directory=True)
    timings = json.loads((src / "timings.json").read_text()) if (src / "timings.json").exists() else {}
    # the soft-target stores are part of the lent data too (augment reuses a finished one)
    collected = {k: v for k, v in timings.items()
                 if k.startswith(f"seed{seed}/collect/") or k == f"seed{seed}/augment"}
    path = dst / "timings.json"
    mine = json.loads(path.read_text()) if path.exists() else {}
    write_json(path, dict(sorted({**collected, **mine}.items())))


def run_variant(name: str, out: Path, args: argparse.Namespace, data_from: Path | None) -> dict[str, Any]:
    flags, what = VARIANTS[name]
    vdir = out / name
    vdir.mkdir(parents=True, exist_ok=True)
    own_data = "--workers" in flags
    if data_from is not None and not own_data:
        link_data(data_from, vdir, args.seed)
    cmd = ["evta", "demo", "--preset", args.preset, "--seeds", str(args.seed), "--out", str(vdir),
           "--no-progress", *flags, *args.demo_args]
    record_path = vdir / "ttq_run.json"
    finished = (vdir / "results.json").exists() and record_path.exists()
    if finished:
        print(f"[{name}] finished earlier: reusing {vdir}", flush=True)
        record = json.loads(record_path.read_text())
    else:
        load_before = load_average()
        print(f"[{name}] {what}: {shlex.join(cmd)} (load {load_before})", flush=True)
        start = time.perf_counter()
        with open(vdir / "ttq_run.log", "a") as log:
            rc = subprocess.call([sys.executable, "-c", "import sys; from evta.cli import main; sys.exit(main())",
                                  *cmd[1:]], stdout=log, stderr=subprocess.STDOUT)
        if rc:
            sys.exit(f"[{name}] evta demo failed with exit status {rc}; see {vdir / 'ttq_run.log'}")
        record = {"command": shlex.join(cmd), "wall_s": round(time.perf_counter() - start, 1),
                  "load_before": load_before, "load_after": load_average()}
        write_json(record_path, record)
    lent = data_from is not None and not own_data
    row = {"variant": name, "changes": what, **record, **read_run(vdir, args.seed), "data_lent": lent}
    stages = row["stages"]
    # Methods train `jobs` at a time from a queue, so the training stage's wall time is what the process took
    # beyond its other stages (start-up included); lent data was collected and augmented by another process.
    own = 0.0 if lent else stages["collect_s"] + stages["augment_s"]
    stages["train_wall_s"] = round(max(0.0, row["wall_s"] - own - stages["eval_s"]), 1)
    stages["main_job_s"] = round(row["wall_s"] + (stages["collect_s"] + stages["augment_s"] if lent else 0.0), 1)
    return row


def read_run(vdir: Path, seed: int) -> dict[str, Any]:
    timings = json.loads((vdir / "timings.json").read_text())
    results = json.loads((vdir / "results.json").read_text())
    bench = json.loads((vdir / "benchmark.json").read_text())
    key = f"seed{seed}/"
    stage = lambda part: {k[len(key) + len(part):]: v for k, v in timings.items() if k.startswith(key + part)}  # noqa: E731
    train, evals = stage("train/"), stage("eval/")
    methods = bench["config"]["methods"]
    per_method = {}
    selection = bench.get("selection", {}).get(str(seed), {})
    for method in methods:
        avg = results.get(results_key(method), {}).get("average", {})
        sel = selection.get(method, {})
        per_method[method] = {**{m: avg.get(m) for m in METRICS}, "best_val_score": sel.get("best_val_score"),
                              "best_epoch": sel.get("best_epoch"),
                              "epochs_run": len(sel.get("history") or []), "train_s": train.get(method),
                              "eval_s": evals.get(method)}
    stages = {"collect_s": round(sum(stage("collect/").values()), 1), "augment_s": timings.get(key + "augment", 0.0),
              "train_sum_s": round(sum(train.values()), 1), "eval_s": round(sum(evals.values()), 1)}
    return {"stages": stages, "methods": per_method}


def results_key(method: str) -> str:
    """The key results.json files a method under (``td`` -> ``evta``)."""
    from evta.pipelines.benchmark import METHODS

    return METHODS[method][0]


def within_spread(rows: list[dict[str, Any]], spread_path: Path | None) -> None:
    """Mark each variant's held-out metric that is worse than the baseline's by more than one seed-spread."""
    if spread_path is None or not rows or rows[0]["variant"] != "baseline":
        return
    spread_results = json.loads(spread_path.read_text())
    base = rows[0]["methods"]
    for row in rows[1:]:
        for method, vals in row["methods"].items():
            std = (spread_results.get(results_key(method), {}).get("std") or {}).get("average", {})
            held = {}
            for m in METRICS:
                s, b, v = std.get(m), base.get(method, {}).get(m), vals.get(m)
                if None in (s, b, v):
                    continue
                worse = (b - v) if HIGHER_BETTER[m] else (v - b)
                held[m] = worse <= s
            vals["holds_within_spread"] = held


STAGE_COLUMNS = [Column("variant"), Column("load"), Column("main_job_min", "main job", ".1f"),
                 Column("collect_min", "collect", ".1f"), Column("augment_min", "augment", ".1f"),
                 Column("train_wall_min", "train", ".1f"), Column("train_sum_min", "(sum)", ".1f"),
                 Column("eval_min", "eval", ".1f"), Column("data_lent", "data lent")]
METHOD_COLUMNS = [Column("variant"), Column("method"), Column("train_min", "train min", ".1f"), Column("epochs"),
                  Column("best_val_score", "val Brier", ".4f"), *(Column(m, m, ".3f") for m in METRICS),
                  Column("worse", "worse than 1 seed-spread")]


def print_summary(rows: list[dict[str, Any]]) -> None:
    stages = [{"variant": r["variant"], "load": f"{r['load_before']:.2f}/{r['load_after']:.2f}",
               **{f"{k[:-2]}_min": v / 60 for k, v in r["stages"].items()}, "data_lent": r.get("data_lent")}
              for r in rows]
    print_table(stages, STAGE_COLUMNS, title="minutes; train = wall time of the training stage, sum = its methods'")
    if any(r.get("data_lent") for r in rows):
        print("data lent: collected (and augmented) by the run that lent its data (--data-from), timed there")
    methods = []
    for r in rows:
        for method, v in r["methods"].items():
            held = v.get("holds_within_spread")
            methods.append({"variant": r["variant"], "method": method, **{m: v[m] for m in METRICS},
                            "train_min": (v["train_s"] or 0) / 60, "best_val_score": v["best_val_score"],
                            # best epoch counted from 1, of the epochs run
                            "epochs": None if v["best_epoch"] is None else f"{v['best_epoch'] + 1}/{v['epochs_run']}",
                            "worse": None if held is None else ", ".join(m for m, ok in held.items() if not ok) or "none"})
    print_table(methods, METHOD_COLUMNS, title="")


@dataclasses.dataclass
class TimeToQualityConfig:
    """The options of ``time_to_quality.py``."""

    out: str = required("output directory, one sub-directory per variant")
    variants: list[str] | None = opt(None, "variants in order; the first is the reference (default: baseline, every-frame, and "
                             "bf16-target, bf16 where the CPU has native bf16)", nargs="+", choices=list(VARIANTS))
    preset: str = opt("demo", "evta demo preset (the main job: demo)")
    seed: int = opt(0, "the main job's seed")
    data_from: str | None = opt(None, "an earlier `evta demo` output directory whose collected data (same preset and seed) "
                             "the variants use; its collection times are reported")
    spread: str | None = opt(None, "a multi-seed results.json: flag held-out metrics worse than the baseline by more "
                             "than its per-method seed spread (std)")
    demo_args: list[str] = opt([], "further flags for every `evta demo` run (after all other options)", nargs=argparse.REMAINDER)
    busy_ok: bool = opt(False, BUSY_OK_HELP)


def main() -> None:
    args = parse_config(TimeToQualityConfig, __doc__, full_doc=True)
    names = args.variants or default_variants()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load_start = require_idle(args, "time_to_quality")
    data_from = Path(args.data_from) if args.data_from else None
    rows = []
    for name in names:
        rows.append(run_variant(name, out, args, data_from))
        if data_from is None and "--workers" not in VARIANTS[name][0]:
            data_from = out / name
    within_spread(rows, Path(args.spread) if args.spread else None)
    print_summary(rows)
    base = rows[0]["stages"]["main_job_s"] / 60 if rows else float("nan")
    write_result(out / "time_to_quality.json", "time_to_quality",
                 config={**vars(args), "variants": names, "cpu_has_native_bf16": cpu_has_bf16()}, rows=rows,
                 columns=[Column("variant"), Column("changes"), Column("wall_s"), Column("stages"), Column("methods")],
                 goal="main job <= 10 min per seed with held-out quality within one seed-spread of the baseline",
                 headline=f"{names[0]}: main job {base:.1f} min", machine_info=machine(load_start))


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
