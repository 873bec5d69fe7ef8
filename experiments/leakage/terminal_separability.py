"""How well does the *final state* of a rollout tell its outcome? A per-task gradient-boosted classifier
fit on the terminal 39-d states of training rollouts, scored on held-out rollouts.

    .venv/bin/python experiments/leakage/terminal_separability.py --train DIR/data/seed0/train_rollouts \
        --test DIR/data/seed0/eval_rollouts [--name fault]

A reward model that reads the last few frames cannot do better at the terminal step than the outcome
is identifiable there. Noisy experts that fail by running out of time a little short of success leave
terminal states that look like successes; perception faults leave them elsewhere. Prints a table and
writes runs/experiments/terminal_separability_<name>.json.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from sklearn.ensemble import GradientBoostingClassifier

from evta.config import opt, required
from evta.data.store import open_store
from evta.results import Column, parse_config, print_table, write_result


def terminal_states(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    store = open_store(path)
    states, outcomes, tasks = [], [], []
    for i, record in enumerate(store.records):
        states.append(store[i].observations["state"][-1])
        outcomes.append(bool(record["success"]))
        tasks.append(str(record["provenance"].get("task", record["task"])))
    return np.array(states), np.array(outcomes), np.array(tasks)


@dataclasses.dataclass
class TerminalSeparabilityConfig:
    """The options of ``terminal_separability.py``."""

    train: str = required("store of training rollouts")
    test: str = required("store of held-out rollouts")
    name: str = opt("run", "label for the output file")
    seed: int = opt(0, "the classifier's random state")
    out: str | None = opt(None, "JSON output (default runs/experiments/terminal_separability_<name>.json)")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(TerminalSeparabilityConfig, __doc__, argv)
    x, y, tasks = terminal_states(args.train)
    xt, yt, tasks_t = terminal_states(args.test)
    rows = []
    for task in sorted(set(tasks) & set(tasks_t)):
        tr, te = tasks == task, tasks_t == task
        if len(set(y[tr])) < 2:
            rows.append({"task": task, "mse": None, "accuracy": None, "note": "one outcome in training"})
            continue
        clf = GradientBoostingClassifier(random_state=args.seed).fit(x[tr], y[tr])
        p = clf.predict_proba(xt[te])[:, 1]
        rows.append({"task": task, "train": int(tr.sum()), "test": int(te.sum()),
                     "test_success": float(yt[te].mean()), "mse": float(np.mean((p - yt[te]) ** 2)),
                     "accuracy": float(np.mean((p > 0.5) == yt[te]))})
    scored = [r for r in rows if r["mse"] is not None]
    mean = {"mse": float(np.mean([r["mse"] for r in scored])), "accuracy": float(np.mean([r["accuracy"] for r in scored]))}
    columns = [Column("task"), Column("train"), Column("test"), Column("test_success", "success", ".2f"),
               Column("mse", "MSE", ".3f"), Column("accuracy", "acc", ".2f")]
    print_table([*scored, {"task": "mean", **mean}], columns)
    write_result(args.out or f"runs/experiments/terminal_separability_{args.name}.json", "terminal_separability",
                 kind="experiment", config=args, rows=rows, columns=columns, summary={"mean": mean},
                 headline=f"mean terminal-state MSE {mean['mse']:.3f}, accuracy {mean['accuracy']:.2f}")

if __name__ == "__main__":
    main()
