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

import dataclasses
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from evta.config import opt, required
from evta.eval.stats import paired_comparison
from evta.results import Column, fmt, load_average, parse_config, print_table, read_result, write_result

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
    try:
        data = read_result(path)
        by = {w["workload"]: w for w in data["rows"]}
        online, episode = by["online"], by["episode"]
        return {"load": data["machine"]["load_average_at_start"], "rps": online["throughput_rps"],
                "p50": online["latency_ms_p50"], "p99": online["latency_ms_p99"],
                "episode_wps": episode["windows_per_s"], "call_ms": online.get("model_call_ms_p50"),
                "wrong": online["wrong_answers"] + episode["wrong_answers"],
                "errors": online["error_count"] + episode["error_count"]}
    except (KeyError, TypeError, ValueError) as exc:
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


ARM_COLUMNS = [Column("arm", "server"), Column("rps", "online req/s per run (round order)"),
               Column("rps_mean", "mean", ".1f"), Column("p50_median", "online p50 ms (median)", ".0f"),
               Column("p99_median", "p99 ms", ".0f"), Column("episode_wps_mean", "episode windows/s (mean)", ".0f"),
               Column("call_ms_median", "model call ms (median)", ".0f"), Column("wrong"), Column("errors")]


def print_summary(summary: dict[str, Any], rows: list[dict[str, Any]]) -> None:
    print_table(rows, ARM_COLUMNS, markdown=True)
    if summary["paired"]:
        paired = [{"arm": a, "rounds": c["rps"]["n"], **{f"{m}_{k}": c[m][k] for m in ("rps", "episode_wps")
                                                          for k in ("mean", "ci_low", "ci_high", "wins", "losses", "p")}}
                  for a, c in summary["paired"].items()]
        columns = [Column("arm", f"arm − {summary['reference']}"), Column("rounds")]
        for m, label, spec in (("rps", "online req/s", "+.1f"), ("episode_wps", "episode windows/s", "+.0f")):
            columns += [Column(f"{m}_mean", f"{label}: mean", spec), Column(f"{m}_ci_low", "95 % CI low", spec),
                        Column(f"{m}_ci_high", "high", spec), Column(f"{m}_wins", "won"),
                        Column(f"{m}_losses", "lost"), Column(f"{m}_p", "p", ".3f")]
        print_table(paired, columns, title="", markdown=True)


@dataclasses.dataclass
class AlternateConfig:
    """The options of ``serve_alternate.py``."""

    out_dir: str = required("where each run's JSON and log are kept")
    arm: list[str] = opt([], "a server version: a name and the src folder it runs from (two or more; give the option "
                             "once per arm)", repeat=True, metavar="NAME=SRC")
    rounds: int = opt(4, "rounds; each runs every arm once")
    reference: str | None = opt(None, "the arm the others are compared with (default: the last one)")
    bench_args: str = opt("--hostile 0", "arguments passed to every bench_serve run (one string)")
    idle_below: float = opt(0.3, "wait before each run until the 1-minute load average is below this")
    busy_ok: bool = opt(False, "do not wait for an idle machine (and let bench_serve time a busy one)")
    summary_only: bool = opt(False, "print the table of the runs kept; run nothing")
    json: str | None = opt(None, "where the table's numbers go (default OUT_DIR/summary.json)")


def main(argv: list[str] | None = None) -> int:
    args = parse_config(AlternateConfig, __doc__, argv)
    arms = parse_arms(args.arm)
    names = list(arms)
    reference = args.reference or names[-1]
    if reference not in arms:
        raise SystemExit(f"--reference {reference!r} is not one of the arms {names}")
    if args.rounds < 1:
        raise SystemExit("--rounds must be >= 1")
    out_dir = Path(args.out_dir)
    if not args.summary_only:
        missing = [f"{n}={s}" for n, s in arms.items() if not (s / "evta").is_dir()]
        if missing:
            raise SystemExit(f"--arm {', '.join(missing)}: no evta package in that folder (give a worktree's src)")
        out_dir.mkdir(parents=True, exist_ok=True)
        bench_args = shlex.split(args.bench_args)
        for r in range(1, args.rounds + 1):
            for name in order(names, r):
                out = out_dir / f"{name}_{r}.json"
                if not out.exists():
                    run_one(name, arms[name].resolve(), out, bench_args, args.busy_ok, args.idle_below)
    summary = summarise(names, out_dir, reference)
    summary["sources"] = {n: str(s) for n, s in arms.items()}
    rows = [{"arm": a, **s} for a, s in summary["arms"].items()]
    print_summary(summary, rows)
    write_result(args.json or out_dir / "summary.json", "serve_alternate",
                 config={**dataclasses.asdict(args), "sources": summary.pop("sources")}, rows=rows,
                 columns=ARM_COLUMNS, summary=summary,
                 headline=", ".join(f"{r['arm']} {fmt(r['rps_mean'])} req/s" for r in rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
