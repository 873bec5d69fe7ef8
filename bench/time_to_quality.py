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
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

try:
    from _common import add_idle_argument, cpu_has_bf16, load_average, machine, require_idle, write_json
except ImportError:  # imported as bench.time_to_quality
    from bench._common import add_idle_argument, cpu_has_bf16, load_average, machine, require_idle, write_json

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
    path.write_text(json.dumps({**collected, **mine}, indent=1, sort_keys=True) + "\n")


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
        record_path.write_text(json.dumps(record, indent=1) + "\n")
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


def print_table(rows: list[dict[str, Any]]) -> None:
    print(f"\n{'variant':>12s} {'load':>9s} {'main job':>8s} {'collect':>7s} {'augment':>7s} {'train':>7s} "
          f"{'(sum)':>7s} {'eval':>6s}   (minutes; train = wall time of the training stage, sum = its methods')")
    for r in rows:
        s = r["stages"]
        lent = "*" if r.get("data_lent") else " "
        print(f"{r['variant']:>12s} {r['load_before']:>4.2f}/{r['load_after']:<4.2f} {s['main_job_s'] / 60:>8.1f} "
              f"{s['collect_s'] / 60:>6.1f}{lent} {s['augment_s'] / 60:>6.1f}{lent} {s['train_wall_s'] / 60:>7.1f} "
              f"{s['train_sum_s'] / 60:>7.1f} {s['eval_s'] / 60:>6.1f}")
    if any(r.get("data_lent") for r in rows):
        print("* collected (and augmented) by the run that lent its data (--data-from), timed there")
    print(f"\n{'variant':>12s} {'method':>9s} {'train min':>9s} {'epochs':>7s} {'val Brier':>9s} "
          + " ".join(f"{m:>6s}" for m in METRICS))
    for r in rows:
        for method, v in r["methods"].items():
            cells = " ".join(f"{v[m]:>6.3f}" if v[m] is not None else f"{'n/a':>6s}" for m in METRICS)
            val = f"{v['best_val_score']:.4f}" if v["best_val_score"] is not None else "n/a"
            # best epoch counted from 1, of the epochs run
            epochs = f"{v['best_epoch'] + 1}/{v['epochs_run']}" if v["best_epoch"] is not None else "n/a"
            held = v.get("holds_within_spread")
            tail = "" if held is None else "  worse than 1 seed-spread: " + (
                ", ".join(m for m, ok in held.items() if not ok) or "none")
            train_min = (v["train_s"] or 0) / 60
            print(f"{r['variant']:>12s} {method:>9s} {train_min:>9.1f} {epochs:>7s} {val:>9s} {cells}{tail}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--out", required=True, help="output directory, one sub-directory per variant")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=None,
                        help="variants in order; the first is the reference (default: baseline, every-frame, and "
                             "bf16-target, bf16 where the CPU has native bf16)")
    parser.add_argument("--preset", default="demo", help="evta demo preset (the main job: demo)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data-from", default=None,
                        help="an earlier `evta demo` output directory whose collected data (same preset and seed) "
                             "the variants use; its collection times are reported")
    parser.add_argument("--spread", default=None,
                        help="a multi-seed results.json: flag held-out metrics worse than the baseline by more "
                             "than its per-method seed spread (std)")
    parser.add_argument("--demo-args", nargs=argparse.REMAINDER, default=[],
                        help="further flags for every `evta demo` run (after all other options)")
    add_idle_argument(parser)
    args = parser.parse_args()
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
    print_table(rows)
    result = {"benchmark": "time_to_quality", "preset": args.preset, "seed": args.seed, "rows": rows,
              "load_at_start": load_start, "cpu_has_native_bf16": cpu_has_bf16(), "machine": machine(),
              "goal": "main job <= 10 min per seed with held-out quality within one seed-spread of the baseline"}
    path = write_json(result, out / "time_to_quality.json")
    print(f"\nwrote {path}")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
