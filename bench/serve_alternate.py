"""Two or more versions of the reward server under the same load, alternated: ``bench_serve.py`` once per arm
per round, the order rotated each round, and a paired comparison of each arm with the reference arm.

On a machine whose speed drifts from minute to minute, one run of each server says little; runs taken
next to each other, many times, say more. Each arm is a source tree (``--arm NAME=SRC``, SRC the ``src``
folder of a worktree at the commit to measure); round ``r`` runs the arms in the order rotated by ``r``, so
every arm takes every position. Before each run the script waits until the 1-minute load average is below
``--idle-below`` (``bench_serve`` itself refuses to time at 0.5 and more; its own start lifts the load a
little, so the wait uses a lower bar). Finished runs are kept (``DIR/NAME_R.json``, the log beside it) and
not repeated: an interrupted comparison resumes where it stopped.

    git worktree add /tmp/evta-prev HEAD~1
    .venv/bin/python bench/serve_alternate.py --arm now=src --arm prev=/tmp/evta-prev/src --rounds 6 \\
        --out-dir runs/serve_alt
    .venv/bin/python bench/serve_alternate.py --arm now=src --arm prev=/tmp/evta-prev/src --out-dir runs/serve_alt \\
        --summary-only

The table: per arm, online requests/s per run in round order, their mean, the medians of the runs' online
p50 and p99 latency, the episode workload's windows/s, the server's median model-call time, the
answers checked wrong and the errors; then each arm minus the reference (``--reference``, the last arm by
default) over the rounds both finished: mean difference of online req/s and of episode windows/s with a
95 % t interval, rounds won/lost, and the exact sign-flip p-value. It writes the table's numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import fmt, load_average, write_json  # noqa: E402
from evta.eval.stats import paired_comparison  # noqa: E402

BENCH_SERVE = Path(__file__).resolve().parent / "bench_serve.py"


def parse_arms(values: list[str]) -> dict[str, Path]:
    arms: dict[str, Path] = {}
    for value in values:
        name, sep, src = value.partition("=")
        if not sep or not name or not src or not name.isidentifier():
            raise SystemExit(f"--arm {value!r}: expected NAME=SRC, NAME a plain word (e.g. now=src)")
        if name in arms:
            raise SystemExit(f"--arm {value!r}: the name {name!r} is given twice")
        arms[name] = Path(src)
    if len(arms) < 2:
        raise SystemExit("give at least two --arm NAME=SRC to compare")
    return arms


def order(names: list[str], round_: int) -> list[str]:
    """Round ``round_`` (from 1) runs the arms rotated by ``round_ - 1``."""
    k = (round_ - 1) % len(names)
    return names[k:] + names[:k]


def wait_idle(below: float, poll_s: float = 5.0) -> float:
    while (load := load_average()) >= below:
        time.sleep(poll_s)
    return load


def run_one(name: str, src: Path, out: Path, bench_args: list[str], busy_ok: bool, idle_below: float) -> None:
    load = load_average() if busy_ok else wait_idle(idle_below)
    argv = [sys.executable, str(BENCH_SERVE), "--server-src", str(src), *bench_args, "--out", str(out)]
    if busy_ok:
        argv.append("--busy-ok")
    print(f"[{time.strftime('%H:%M:%S')}] {name}: load {load}", flush=True)
    log = out.with_suffix(".log")
    with log.open("w") as fh:
        code = subprocess.call(argv, stdout=fh, stderr=subprocess.STDOUT)
    if code != 0 or not out.exists():
        out.unlink(missing_ok=True)  # a refused or failed run is not a result; it is run again on resume
        raise SystemExit(f"{name}: bench_serve exited {code}; see {log}")


def read_run(path: Path) -> dict[str, Any]:
    data = json.loads(path.read_text())
    try:
        by = {w["workload"]: w for w in data["results"]}
        online, episode = by["online"], by["episode"]
        return {"load": data["meta"].get("load_at_start"), "rps": online["throughput_rps"],
                "p50": online["latency_ms_p50"], "p99": online["latency_ms_p99"],
                "episode_wps": episode["windows_per_s"], "call_ms": online.get("model_call_ms_p50"),
                "wrong": online["wrong_answers"] + episode["wrong_answers"],
                "errors": online["error_count"] + episode["error_count"]}
    except (KeyError, TypeError) as exc:
        raise SystemExit(f"{path}: not a bench_serve result with online and episode workloads ({exc!r})") from None


def summarise(arms: list[str], out_dir: Path, reference: str) -> dict[str, Any]:
    runs: dict[str, dict[int, dict[str, Any]]] = {a: {} for a in arms}
    for path in out_dir.glob("*_*.json"):  # NAME_ROUND.json; an arm's name may itself hold "_"
        name, _, round_ = path.stem.rpartition("_")
        if name in runs and round_.isdigit():
            runs[name][int(round_)] = read_run(path)

    def med(values: list[float | None]) -> float | None:
        values = [v for v in values if v is not None]
        return statistics.median(values) if values else None

    per_arm = {}
    for a in arms:
        rs = [runs[a][r] for r in sorted(runs[a])]
        per_arm[a] = {"rounds": sorted(runs[a]), "rps": [r["rps"] for r in rs],
                      "rps_mean": statistics.mean(r["rps"] for r in rs) if rs else None,
                      "p50_median": med([r["p50"] for r in rs]), "p99_median": med([r["p99"] for r in rs]),
                      "episode_wps_mean": statistics.mean(r["episode_wps"] for r in rs) if rs else None,
                      "call_ms_median": med([r["call_ms"] for r in rs]),
                      "loads": [r["load"] for r in rs], "wrong": sum(r["wrong"] for r in rs),
                      "errors": sum(r["errors"] for r in rs)}
    paired = {}
    for a in arms:
        shared = sorted(set(runs[a]) & set(runs[reference]))
        if a == reference or len(shared) < 2:
            continue
        paired[a] = {"rounds": shared,
                     "rps": paired_comparison([runs[a][r]["rps"] for r in shared],
                                              [runs[reference][r]["rps"] for r in shared]),
                     "episode_wps": paired_comparison([runs[a][r]["episode_wps"] for r in shared],
                                                      [runs[reference][r]["episode_wps"] for r in shared])}
    return {"reference": reference, "arms": per_arm, "paired": paired}


def print_table(summary: dict[str, Any]) -> None:
    print("| server | online req/s per run (round order) | mean | online p50 / p99 ms (medians) "
          "| episode windows/s (mean) | model call ms (median) | wrong / errors |")
    print("|---|---|---|---|---|---|---|")
    for a, s in summary["arms"].items():
        cells = [", ".join(f"{v:.1f}" for v in s["rps"]) or "—", fmt(s["rps_mean"], missing="—"),
                 f"{fmt(s['p50_median'], '.0f', '—')} / {fmt(s['p99_median'], '.0f', '—')}",
                 fmt(s["episode_wps_mean"], ".0f", "—"), fmt(s["call_ms_median"], ".0f", "—"),
                 f"{s['wrong']} / {s['errors']}"]
        print(f"| {a} | " + " | ".join(cells) + " |")
    if summary["paired"]:
        print(f"\n| {'arm'} − {summary['reference']} | rounds | online req/s: mean [95 % CI] | won / lost | p "
              f"| episode windows/s: mean [95 % CI] | won / lost | p |")
        print("|---|---|---|---|---|---|---|---|")
        for a, c in summary["paired"].items():
            r, e = c["rps"], c["episode_wps"]
            print(f"| {a} | {r['n']} | {r['mean']:+.1f} [{r['ci_low']:+.1f}, {r['ci_high']:+.1f}] | "
                  f"{r['wins']} / {r['losses']} | {r['p']:.3f} | {e['mean']:+.0f} [{e['ci_low']:+.0f}, "
                  f"{e['ci_high']:+.0f}] | {e['wins']} / {e['losses']} | {e['p']:.3f} |")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arm", action="append", default=[], metavar="NAME=SRC",
                        help="a server version: a name and the src folder it runs from (two or more)")
    parser.add_argument("--rounds", type=int, default=4, help="rounds; each runs every arm once")
    parser.add_argument("--out-dir", type=Path, required=True, help="where each run's JSON and log are kept")
    parser.add_argument("--reference", help="the arm the others are compared with (default: the last one)")
    parser.add_argument("--bench-args", default="--hostile 0",
                        help="arguments passed to every bench_serve run (one string; default %(default)r)")
    parser.add_argument("--idle-below", type=float, default=0.3,
                        help="wait before each run until the 1-minute load average is below this")
    parser.add_argument("--busy-ok", action="store_true",
                        help="do not wait for an idle machine (and let bench_serve time a busy one)")
    parser.add_argument("--summary-only", action="store_true", help="print the table of the runs kept; run nothing")
    parser.add_argument("--json", type=Path, help="where the table's numbers go (default OUT_DIR/summary.json)")
    args = parser.parse_args()
    arms = parse_arms(args.arm)
    names = list(arms)
    reference = args.reference or names[-1]
    if reference not in arms:
        parser.error(f"--reference {reference!r} is not one of the arms {names}")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")
    if not args.summary_only:
        missing = [f"{n}={s}" for n, s in arms.items() if not (s / "evta").is_dir()]
        if missing:
            parser.error(f"--arm {', '.join(missing)}: no evta package in that folder (give a worktree's src)")
        args.out_dir.mkdir(parents=True, exist_ok=True)
        bench_args = shlex.split(args.bench_args)
        for r in range(1, args.rounds + 1):
            for name in order(names, r):
                out = args.out_dir / f"{name}_{r}.json"
                if not out.exists():
                    run_one(name, arms[name].resolve(), out, bench_args, args.busy_ok, args.idle_below)
    summary = summarise(names, args.out_dir, reference)
    summary["sources"] = {n: str(s) for n, s in arms.items()}
    print_table(summary)
    path = write_json(summary, args.json or args.out_dir / "summary.json")
    print(f"\nwrote {os.path.relpath(path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
