"""Does the stored timing of an episode give its outcome away? Timing-only features of noisy-expert
MetaWorld rollouts, stored the old way (a success ends the episode) and the new way (it runs on to the
next stored step), and a cross-validated classifier on them.

    .venv/bin/python experiments/leakage/timing_leak.py [--tasks demo] [--episodes 50] [--frame-skips 2 3]
    .venv/bin/python experiments/leakage/timing_leak.py --store DIR/data/seed0/train_rollouts   # check a collected store

Per task, N state-only episodes (seeds ``episode_seed(seed, task, i, namespace="timing-leak")``, the
calibrated noisy expert) are run once storing every step, from which what the old collection stored at
frame skip k (steps 0, k, 2k, ... and the terminal step) is derived, and once more with the same seeds
at frame skip k, as collection stores them now. A task whose calibrated cap is not a multiple of k is
left out at that k (collection refuses it; noted in the output). The features (``evta.eval.leakage``): the
last gap, stored frames mod k, steps mod k, and whether the last state's previous-step block
(``state[18:36]``) equals the previous stored frame's ``state[0:18]``, i.e. whether the last two stored
frames are one step apart. The AUC is a logistic regression's, 5-fold cross-validated over all the
tasks' episodes pooled (0.5: the timing says nothing of the outcome), on the four features and on the
two the last stored frames show (last gap, previous-block equality). The two that count the whole
episode see its length, which tells a failure (it runs to the task's cap) under either storing: with
tasks whose caps give failures the same number of stored frames mod k they lift the four-feature AUC
to ~0.75 old and new alike, so read the leak off the last-frames AUC and the shares.

``--store PATH`` computes the same on an existing store (each episode's ``meta["frame_steps"]`` and
``observations["state"]``, grouped by frame skip) instead of running the simulator.

Prints a markdown table and writes runs/experiments/timing_leak.json (``--store``: timing_leak_store.json;
``--out`` to choose).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (metaworld does)

import numpy as np

from evta.config import opt  # noqa: E402
from evta.eval.leakage import TIMING_FEATURES, cross_validated_auc, stored_the_old_way, timing_features
from evta.results import Column, parse_config, print_table, write_result  # noqa: E402

FOLDS = 5
# What the last stored frames show (a windowed model can see these); the other two features count the
# whole episode, whose length gives a failure away anyway (every failure runs to the task's cap).
LAST_FRAMES = [TIMING_FEATURES.index("last_gap"), TIMING_FEATURES.index("previous_block_matches")]
STORING = {"old": "old: a success ends the episode", "new": "new: runs on to the next stored step"}


def share(mask: np.ndarray, of: np.ndarray) -> dict[str, Any]:
    """``{"share", "count", "of"}`` of the episodes selected by ``of`` for which ``mask`` holds."""
    count, total = int((mask & of).sum()), int(of.sum())
    return {"share": count / total if total else None, "count": count, "of": total}


def summarize(features: list[list[float]], outcomes: list[bool], frame_skip: int) -> dict[str, Any]:
    """Episodes, successes, the timing-only AUC on all four features and on the last frames' two (None
    without FOLDS episodes of each outcome) and, per outcome, how many end with the previous-block equality / a last gap shorter than ``frame_skip``."""
    x, y = np.array(features, dtype=np.float64).reshape(-1, len(TIMING_FEATURES)), np.array(outcomes, dtype=bool)
    enough = min(int(y.sum()), int((~y).sum())) >= FOLDS
    equal, short = x[:, 3] == 1.0, x[:, 0] < frame_skip
    return {"episodes": len(y), "successes": int(y.sum()),
            "auc": cross_validated_auc(x, y, folds=FOLDS) if enough else None,
            "auc_last_frames": cross_validated_auc(x[:, LAST_FRAMES], y, folds=FOLDS) if enough else None,
            "successes_previous_block_equal": share(equal, y), "failures_previous_block_equal": share(equal, ~y),
            "successes_short_last_gap": share(short, y), "failures_short_last_gap": share(short, ~y)}


# ---------------------------------------------------------------------- simulated, old vs new
def simulate(tasks: list[str], episodes: int, frame_skips: list[int], seed: int,
             schedule: str | None) -> tuple[list[dict[str, Any]], list[str]]:
    from evta.data.collect import episode_seed
    from evta.envs.metaworld import MetaWorldEnv
    from evta.envs.policies import make_policy, rollout, schedule_entry

    caps = {task: int(schedule_entry(task, schedule)["max_steps"]) for task in tasks}
    kept = {k: [t for t in tasks if caps[t] % k == 0] for k in frame_skips}
    notes = [f"frame skip {k}: left out {', '.join(f'{t} (cap {caps[t]})' for t in tasks if t not in kept[k])}, "
             f"caps not a multiple of {k}" for k in frame_skips if len(kept[k]) < len(tasks)]
    # samples[(k, storing)][task] = (features, outcomes)
    samples: dict[tuple[int, str], dict[str, tuple[list, list]]] = {
        (k, storing): {t: ([], []) for t in kept[k]} for k in frame_skips for storing in STORING}
    mismatches = {k: 0 for k in frame_skips}
    ran_on = {k: 0 for k in frame_skips}
    for task in tasks:
        start = time.perf_counter()
        env = MetaWorldEnv(task, cameras=(), max_steps=caps[task], seed=seed)
        policy = make_policy("noisy", task, seed=seed, schedule=schedule)
        for i in range(episodes):
            episode = episode_seed(seed, task, i, namespace="timing-leak")
            full = rollout(env, policy, seed=episode)  # every step, ends at the first success
            for k in frame_skips:
                if task not in kept[k]:
                    continue
                steps, states = stored_the_old_way(full, k)
                features, outcomes = samples[(k, "old")][task]
                features.append(timing_features(steps, states, k))
                outcomes.append(full.success)
                stored = rollout(env, policy, seed=episode, frame_skip=k)
                features, outcomes = samples[(k, "new")][task]
                features.append(timing_features(stored.meta["frame_steps"], stored.observations["state"], k))
                outcomes.append(stored.success)
                mismatches[k] += stored.success != full.success
                ran_on[k] += stored.success and stored.meta["steps"] > stored.meta["success_step"]
        env.close()
        print(f"  {task}: {episodes} episodes, {time.perf_counter() - start:.1f} s", file=sys.stderr, flush=True)
    notes += [f"frame skip {k}: {ran_on[k]} successes ran on past their first success" for k in frame_skips if kept[k]]
    notes += [f"frame skip {k}: {mismatches[k]} episodes whose outcome differs between the two collections "
              "(expected 0: the same seeds, the outcome decided at the first success)"
              for k in frame_skips if mismatches[k]]
    rows = []
    for (k, storing), per_task in samples.items():
        if not per_task:
            continue
        features = [f for t in per_task for f in per_task[t][0]]
        outcomes = [o for t in per_task for o in per_task[t][1]]
        rows.append({"frame_skip": k, "storing": storing, "tasks": list(per_task),
                     **summarize(features, outcomes, k),
                     "per_task": {t: summarize(f, o, k) for t, (f, o) in per_task.items()}})
    return rows, notes


# ---------------------------------------------------------------------- an existing store
def from_store(path: str) -> list[dict[str, Any]]:
    from evta.data.store import open_store

    store = open_store(path)
    # by_skip[k][task] = (features, outcomes)
    by_skip: dict[int, dict[str, tuple[list, list]]] = {}
    for i, record in enumerate(store.records):
        episode = store[i]
        frame_steps = episode.meta.get("frame_steps")
        if frame_steps is None or "state" not in episode.observations:
            raise SystemExit(f"{path}: episode {record['id']} has no meta['frame_steps'] or no "
                             f"observations['state'] (keys {sorted(episode.observations)}): the timing cannot be read")
        task = str(record.get("provenance", {}).get("task", record["task"]))
        features, outcomes = by_skip.setdefault(episode.frame_skip, {}).setdefault(task, ([], []))
        features.append(timing_features(frame_steps, episode.observations["state"], episode.frame_skip))
        outcomes.append(episode.success)
    rows = []
    for k, per_task in sorted(by_skip.items()):
        features = [f for t in per_task for f in per_task[t][0]]
        outcomes = [o for t in per_task for o in per_task[t][1]]
        rows.append({"frame_skip": k, "storing": f"store {path}", "tasks": sorted(per_task),
                     **summarize(features, outcomes, k),
                     "per_task": {t: summarize(f, o, k) for t, (f, o) in sorted(per_task.items())}})
    return rows


# ---------------------------------------------------------------------- report
def fraction(entry: dict[str, Any]) -> str:
    return "–" if entry["share"] is None else f"{entry['share']:.2f} ({entry['count']}/{entry['of']})"


COLUMNS = [Column("frame_skip", "frame skip"), Column("stored"), Column("task_count", "tasks"), Column("episodes"),
           Column("successes"), Column("auc", "AUC, 4 timing features", ".3f"),
           Column("auc_last_frames", "AUC, last frames", ".3f"),
           Column("successes_previous_block_equal", "successes: prev-block equal"),
           Column("failures_previous_block_equal", "failures: prev-block equal"),
           Column("successes_short_last_gap", "successes: short last gap"),
           Column("failures_short_last_gap", "failures: short last gap")]
SHARES = ("successes_previous_block_equal", "failures_previous_block_equal", "successes_short_last_gap",
          "failures_short_last_gap")


def print_rows(rows: list[dict[str, Any]]) -> None:
    """The rows as one markdown table, the old storing before the new at each frame skip."""
    shown = [{**r, "stored": STORING.get(r["storing"], r["storing"]), "task_count": len(r["tasks"]),
              **{key: fraction(r[key]) for key in SHARES}}
             for r in sorted(rows, key=lambda r: (r["frame_skip"], r["storing"] != "old", r["storing"]))]
    print_table(shown, COLUMNS, markdown=True)


@dataclasses.dataclass
class TimingLeakConfig:
    """The options of ``timing_leak.py``."""

    tasks: list[str] = opt(["demo"], "MetaWorld tasks or presets", nargs="+")
    episodes: int = opt(50, "noisy-expert episodes per task")
    frame_skips: list[int] = opt([2, 3], "the k to store with", nargs="+")
    seed: int = opt(0, "episode seeds and the layout seed")
    schedule: str | None = opt(None, "noise schedule file (default: the packaged one)")
    store: list[str] | None = opt(None, "check these existing stores instead of running the simulator", nargs="+",
                                  metavar="PATH")
    out: str | None = opt(None, "JSON output (default runs/experiments/timing_leak.json, with --store "
                                "runs/experiments/timing_leak_store.json)")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(TimingLeakConfig, __doc__, argv)
    start = time.perf_counter()
    if args.store:
        rows = [row for path in args.store for row in from_store(path)]
        notes: list[str] = []
        report: dict[str, Any] = {"stores": args.store}
    else:
        from evta.envs.tasks import resolve_tasks

        if args.episodes < FOLDS:
            raise SystemExit(f"timing_leak.py: --episodes must be >= {FOLDS} (the cross-validation folds)")
        if any(k < 2 for k in args.frame_skips):
            raise SystemExit("timing_leak.py: --frame-skips: each must be >= 2 (a frame skip of 1 stores every step, "
                             "no gap to see)")
        tasks = resolve_tasks(args.tasks)
        rows, notes = simulate(tasks, args.episodes, args.frame_skips, args.seed, args.schedule)
        report = {"tasks": tasks, "episodes_per_task": args.episodes, "frame_skips": args.frame_skips,
                  "seed": args.seed, "schedule": args.schedule, "policy": "noisy"}
    print_rows(rows)
    for note in notes:
        print(f"- {note}")
    seconds = time.perf_counter() - start
    out = args.out or ("runs/experiments/timing_leak_store.json" if args.store else "runs/experiments/timing_leak.json")
    report.update(features=list(TIMING_FEATURES), folds=FOLDS, notes=notes, seconds=round(seconds, 1))
    write_result(out, "timing_leak", kind="experiment", config=args, rows=rows, summary=report,
                 headline="; ".join(f"k={r['frame_skip']} {r['storing']}: AUC {r['auc']}" for r in rows))

if __name__ == "__main__":
    main()
