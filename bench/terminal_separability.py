"""How well does the *final state* of a rollout tell its outcome? A per-task gradient-boosted classifier
fit on the terminal 39-d states of training rollouts, scored on held-out rollouts.

    .venv/bin/python bench/terminal_separability.py --train DIR/data/seed0/train_rollouts \
        --test DIR/data/seed0/eval_rollouts [--name fault]

A reward model that reads the last few frames cannot do better at the terminal step than the outcome
is identifiable there. Noisy experts that fail by running out of time a little short of success leave
terminal states that look like successes; perception faults leave them elsewhere. Prints a table and
writes bench/out/terminal_separability_<name>.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from sklearn.ensemble import GradientBoostingClassifier

from evta.data.store import open_store


def terminal_states(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    store = open_store(path)
    states, outcomes, tasks = [], [], []
    for i, record in enumerate(store.records):
        states.append(store[i].observations["state"][-1])
        outcomes.append(bool(record["success"]))
        tasks.append(str(record["provenance"].get("task", record["task"])))
    return np.array(states), np.array(outcomes), np.array(tasks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--train", required=True, help="store of training rollouts")
    ap.add_argument("--test", required=True, help="store of held-out rollouts")
    ap.add_argument("--name", default="run", help="label for the output file")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON output (default bench/out/terminal_separability_<name>.json)")
    args = ap.parse_args()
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
    print(f"{'task':24s} {'train':>5s} {'test':>5s} {'success':>8s} {'MSE':>6s} {'acc':>5s}")
    for r in scored:
        print(f"{r['task']:24s} {r['train']:5d} {r['test']:5d} {r['test_success']:8.2f} {r['mse']:6.3f} {r['accuracy']:5.2f}")
    print(f"{'mean':24s} {'':5s} {'':5s} {'':8s} {mean['mse']:6.3f} {mean['accuracy']:5.2f}")
    out = Path(args.out or f"bench/out/terminal_separability_{args.name}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"train": args.train, "test": args.test, "tasks": rows, "mean": mean}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
