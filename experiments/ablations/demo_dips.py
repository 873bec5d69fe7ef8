"""How far a model's p̂ falls below its running maximum along held-out demonstrations, per task.

VOC / VROC reward a p̂ that rises along a successful demonstration. A model can rise on the whole and still
lose both where it drops for a few frames and recovers. Per demonstration this takes the deepest drop of p̂
below its running maximum (0: p̂ never falls), where in the demonstration it happens (a fraction of its
length), and, when the training rollouts store the simulator state, whether the state at the drop looks
like where the training rollouts fail. That check takes the 20 nearest training frames by hand and
object position (``state[0:7]``) and reports the share of them that belong to failed rollouts, beside the
failure share of all training rollouts. With ``proprio`` stored, it also gives the largest hand step
between stored frames in the 5 frames before the drop (median over demos), beside the training rollouts'
99th percentile of hand steps: whether the demonstrator moves faster there than the training data ever does;
and, with the state, how many stored frames the drop comes after the object first moves (by > 1 mm from
where it started; median over demos): whether it is tied to the moment of contact. Beside it, the same
mean deepest drop on the training rollouts' successes: a drop the model also makes on its own training
successes is not the demonstrator's doing.

    .venv/bin/python experiments/ablations/demo_dips.py --data runs/policy/data/seed0 \
        runs/policy/runs/seed0/td runs/policy/runs/seed0/mc

Nothing here is timed. Prints a table and writes runs/experiments/demo_dips.json.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from evta.config import opt, required
from evta.data.store import open_store
from evta.models.factory import load_model
from evta.results import Column, parse_config, print_table, write_result

NEIGHBOURS = 20


@dataclasses.dataclass
class DemoDipsConfig:
    """The options of ``demo_dips.py``."""

    data: str = required("an `evta demo` seed's data directory (eval_demos, train_rollouts)")
    out: str = opt("runs/experiments/demo_dips.json", "JSON written here")
    runs: list[str] = opt([], "run directories holding model/ (an `evta demo` method's or `evta train --out`)",
                          positional=True, nargs="+")


def deepest_drop(p: np.ndarray) -> tuple[float, int]:
    """The largest ``max(p[:t+1]) − p[t]`` over ``t``, and the first ``t`` where it is reached."""
    drop = np.maximum.accumulate(p) - p
    t = int(drop.argmax())
    return float(drop[t]), t


def _hand_steps(ep) -> np.ndarray | None:
    proprio = ep.observations.get("proprio")
    return None if proprio is None else np.linalg.norm(np.diff(np.asarray(proprio[:, :3], np.float64), axis=0), axis=1)


def first_motion(positions: np.ndarray | None) -> int | None:
    """The first stored frame whose object position (``state[4:7]`` of :func:`_positions`) is more than 1 mm
    from its start."""
    if positions is None:
        return None
    moved = np.flatnonzero(np.linalg.norm(positions[:, 4:7] - positions[0, 4:7], axis=1) > 1e-3)
    return int(moved[0]) if len(moved) else None


def _positions(ep) -> np.ndarray | None:
    state = ep.observations.get("state")
    return None if state is None or state.shape[-1] < 7 else np.asarray(state[:, :7], np.float64)


def main(argv: list[str] | None = None) -> None:
    args = parse_config(DemoDipsConfig, __doc__, argv)
    demos = open_store(Path(args.data) / "eval_demos")
    rollouts = open_store(Path(args.data) / "train_rollouts")
    frames: dict[str, list[np.ndarray]] = {}
    failed: dict[str, list[np.ndarray]] = {}
    steps: dict[str, list[np.ndarray]] = {}
    for i, record in enumerate(rollouts.records):
        hand = _hand_steps(rollouts[i])
        if hand is not None and len(hand):
            steps.setdefault(record["task"], []).append(hand)
        positions = _positions(rollouts[i])
        if positions is not None:
            frames.setdefault(record["task"], []).append(positions)
            failed.setdefault(record["task"], []).append(np.full(len(positions), not record["success"]))
    pooled = {task: (np.concatenate(frames[task]), np.concatenate(failed[task])) for task in frames}
    step_p99 = {task: float(np.quantile(np.concatenate(v), 0.99)) for task, v in steps.items()}
    fail_rate = {task: float(np.mean([not r["success"] for r in rollouts.records if r["task"] == task]))
                 for task in {r["task"] for r in rollouts.records}}
    rows = []
    for run in args.runs:
        model = load_model(Path(run) / "model").eval()
        per_task: dict[str, list[tuple[float, float, float, float, float]]] = {}
        for i, record in enumerate(demos.records):
            ep = demos[i]
            p = model.predict(ep)
            depth, t = deepest_drop(p)
            near = np.nan
            positions = _positions(ep)
            if positions is not None and record["task"] in pooled:
                where, fails = pooled[record["task"]]
                nearest = np.argsort(np.linalg.norm(where - positions[t], axis=1))[:NEIGHBOURS]
                near = float(fails[nearest].mean())
            hand = _hand_steps(ep)
            before = hand[max(0, t - 5):t] if hand is not None else None
            fast = float(before.max()) if before is not None and len(before) else np.nan
            contact = first_motion(positions)
            after = float(t - contact) if contact is not None else np.nan
            per_task.setdefault(record["task"], []).append((depth, t / max(len(p) - 1, 1), near, fast, after))
        own: dict[str, list[float]] = {}
        for i, record in enumerate(rollouts.records):
            if record["success"]:
                own.setdefault(record["task"], []).append(deepest_drop(model.predict(rollouts[i]))[0])
        for task, values in per_task.items():
            depth, at, near, fast, after = np.array(values, np.float64).T
            rows.append({"run": run, "task": task, "demos": len(values), "drop": float(depth.mean()),
                         "drop_max": float(depth.max()), "at": float(np.median(at)),
                         "near_failures": float(np.nanmean(near)) if np.isfinite(near).any() else None,
                         "failure_rate": fail_rate.get(task),
                         "hand_step": float(np.nanmedian(fast)) if np.isfinite(fast).any() else None,
                         "hand_step_p99": step_p99.get(task),
                         "after_contact": float(np.nanmedian(after)) if np.isfinite(after).any() else None,
                         "train_success_drop": float(np.mean(own[task])) if own.get(task) else None})
    columns = [Column("run"), Column("task"), Column("demos"), Column("drop", "mean deepest drop", ".2f"),
               Column("drop_max", "largest", ".2f"), Column("at", "where (median fraction)", ".2f"),
               Column("near_failures", f"{NEIGHBOURS} nearest training frames: failed share", ".2f"),
               Column("failure_rate", "training failure rate", ".2f"),
               Column("hand_step", "hand step before the drop", ".4f"),
               Column("hand_step_p99", "training hand steps, 99th pct", ".4f"),
               Column("after_contact", "frames after the object first moves", ".0f"),
               Column("train_success_drop", "same on training successes", ".2f")]
    print_table(rows, columns, title="")
    write_result(args.out, "demo_dips", kind="experiment", config=args, rows=rows, columns=columns,
                 headline="; ".join(f"{Path(r['run']).name} {r['task']}: {r['drop']:.2f}" for r in rows))


if __name__ == "__main__":
    main()
