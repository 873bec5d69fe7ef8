"""A start policy by a written rule like the paper's SFT starts: it succeeds in distribution, not out of it.

The paper's RLER starts from supervised policies that succeed on about 60 % of in-distribution trials and on
about a third or less out of distribution (Pick Carrot 32/50 overall, 8/25 OOD). The rule written here:

* in-distribution deterministic success in [``--id-low``, ``--id-high``] (default 0.5–0.8), and
* out-of-distribution deterministic success ≤ ``--ood-high`` (default 0.3) under a stated shift
  (``--shifts``, the ``--ood`` variants of ``evta rler``: ``shift-x:D`` moves every object and goal by D m
  along x), where
* the shifted task is solvable: the scripted expert (``--expert-episodes`` episodes) or one of the task's
  starts in the pilot succeeds under that shift on at least ``--solvable`` of its episodes (the start's
  failures there are the start's, not an impossible task; MetaWorld's scripted experts themselves fail on
  some shifted layouts that a cloned policy solves).

For each task × demo count the start is built exactly as ``evta rler --task T --num-demos N --bc-epochs E``
builds it (the expert on MT1's layouts of construction seed 0, episode seeds 0 … N−1; behaviour cloning on
the successful demos) and evaluated with deterministic actions on ``--episodes`` fresh layouts in
distribution and as many per shift (``layouts="fresh"``: a new layout at every reset, episode seeds from
50 000, which no other step of ``evta rler`` uses). State only, no cameras. Each finished (task, demos) row
is written at once; a rerun skips them.

    .venv/bin/python experiments/rler/start_rule.py --tasks hammer-v3 push-v3 coffee-push-v3 plate-slide-v3 \\
        button-press-v3 --demos 5 10 20 40 --shifts shift-x:0.1 shift-x:0.2 --out runs/experiments/start_rule.json
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from evta.config import opt
from evta.results import Column, parse_config, print_table, write_result

EVAL_SEED = 50_000
"""First episode seed of the pilot's fresh-layout evaluation (apart from every seed range of evta rler)."""


@dataclasses.dataclass
class StartRuleConfig:
    """The options of ``start_rule.py``."""

    tasks: list[str] = opt(["hammer-v3", "push-v3", "coffee-push-v3", "plate-slide-v3", "button-press-v3"],
                           "MetaWorld tasks", nargs="+")
    demos: list[int] = opt([5, 10, 20, 40], "expert demo counts of the BC start", nargs="+")
    shifts: list[str] = opt(["shift-x:0.1", "shift-x:0.2"], "out-of-distribution variants (evta rler's --ood)",
                            nargs="+")
    episodes: int = opt(50, "evaluation episodes per split, each on a fresh layout")
    expert_episodes: int = opt(10, "episodes of the scripted expert per shift (is the shifted task solvable?)")
    bc_epochs: int = opt(100, "BC epochs of the start (evta rler's --bc-epochs)")
    max_steps: int = opt(150, "episode cap")
    id_low: float = opt(0.5, "least in-distribution success of an accepted start")
    id_high: float = opt(0.8, "most in-distribution success of an accepted start")
    ood_high: float = opt(0.3, "most out-of-distribution success of an accepted start")
    solvable: float = opt(0.7, "least success of the expert or of one of the task's starts under a shift for "
                               "the shift to count (the shifted task is solvable)")
    threads: int = opt(1, "torch threads")
    out: str = opt("runs/experiments/start_rule.json", "JSON written here (rows already in it are skipped)")

    def __post_init__(self) -> None:
        from evta.pipelines.rler import parse_ood

        for spec in self.shifts:
            parse_ood(spec)
        if any(n < 1 for n in self.demos) or self.episodes < 1:
            raise ValueError("--demos and --episodes must be >= 1")
        if not 0 <= self.id_low <= self.id_high <= 1 or not 0 <= self.ood_high <= 1:
            raise ValueError("--id-low <= --id-high and --ood-high must lie in [0, 1]")


def ood_env(task: str, spec: str, max_steps: int, layouts: str = "fresh") -> Any:
    """The task's env under an ``--ood`` variant (``shift-x:D`` or ``layouts:S``), with fresh layouts."""
    from evta.envs.metaworld import make_env
    from evta.pipelines.rler import parse_ood, shift_layouts

    kind, value = parse_ood(spec)
    if kind == "layouts":
        return make_env(task, cameras=(), max_steps=max_steps, seed=int(value), layouts=layouts)
    return shift_layouts(make_env(task, cameras=(), max_steps=max_steps, seed=0, layouts=layouts), value)


def best_under_shift(rows: list[dict[str, Any]], task: str, spec: str) -> float:
    """The best success under a shift of the expert or any of the task's starts in ``rows``."""
    mine = [r for r in rows if r["task"] == task]
    return max([r[f"expert_{spec}"] for r in mine] + [r[f"success_{spec}"] for r in mine], default=0.0)


def verdict(row: dict[str, Any], cfg: StartRuleConfig, rows: list[dict[str, Any]]) -> tuple[list[str], list[str]]:
    """(shifts under which the start is accepted, reasons it is not under the others); ``rows``: every row
    measured, for whether a shifted task is solvable."""
    accepted, reasons = [], []
    if not cfg.id_low <= row["success_id"] <= cfg.id_high:
        return [], [f"ID {row['success_id']:.2f} outside [{cfg.id_low}, {cfg.id_high}]"]
    for spec in cfg.shifts:
        ood, best = row[f"success_{spec}"], best_under_shift(rows, row["task"], spec)
        if best < cfg.solvable:
            reasons.append(f"{spec}: not solvable (best of expert and starts {best:.2f} < {cfg.solvable})")
        elif ood > cfg.ood_high:
            reasons.append(f"{spec}: OOD {ood:.2f} > {cfg.ood_high}")
        else:
            accepted.append(spec)
    return accepted, reasons


def task_rows(task: str, cfg: StartRuleConfig, done: set[tuple[str, int]]) -> Iterator[dict[str, Any]]:
    """One row per demo count not in ``done``, each as soon as it is measured."""
    from evta.envs.metaworld import make_env
    from evta.envs.policies import ExpertPolicy, rollout
    from evta.rl.bc import BCConfig, clone_demos, collect_demos
    from evta.rl.policies import evaluate_policy

    todo = [n for n in cfg.demos if (task, n) not in done]
    if not todo:
        return
    mt1 = make_env(task, cameras=(), max_steps=cfg.max_steps, seed=0)
    envs = {"id": make_env(task, cameras=(), max_steps=cfg.max_steps, seed=0, layouts="fresh"),
            **{spec: ood_env(task, spec, cfg.max_steps) for spec in cfg.shifts}}
    seeds = range(EVAL_SEED, EVAL_SEED + cfg.episodes)
    try:
        # evta rler's start: collect_demos(task, N, seed 0) on MT1's layouts of seed 0; a prefix of the
        # largest count's demos is the smaller count's (every demo is a pure function of its seed)
        demos = collect_demos(task, max(todo), max_steps=cfg.max_steps, env=mt1)
        expert = ExpertPolicy(task)
        experts = {spec: float(np.mean([rollout(envs[spec], expert, seed=EVAL_SEED + i).success
                                        for i in range(cfg.expert_episodes)])) for spec in cfg.shifts}
        for n in todo:
            policy, fit = clone_demos(demos[:n], BCConfig(epochs=cfg.bc_epochs))
            row: dict[str, Any] = {"task": task, "demos": n, "demo_successes": int(sum(d.success for d in demos[:n])),
                                   "bc_transitions": fit["transitions"], "episodes": cfg.episodes}
            ev = evaluate_policy(envs["id"], policy, seeds)
            row.update(success_id=ev["success_rate"], layouts_id=ev["layouts"])
            for spec in cfg.shifts:
                ev = evaluate_policy(envs[spec], policy, seeds)
                row[f"success_{spec}"] = ev["success_rate"]
                row[f"expert_{spec}"] = experts[spec]
            print(f"{task} {n} demos: ID {row['success_id']:.2f}, "
                  + ", ".join(f"{s} {row[f'success_{s}']:.2f} (expert {experts[s]:.2f})" for s in cfg.shifts),
                  flush=True)
            yield row
    finally:
        mt1.close()
        for env in envs.values():
            env.close()


def main(argv: list[str] | None = None) -> None:
    cfg = parse_config(StartRuleConfig, __doc__, argv)
    torch.set_num_threads(cfg.threads)
    rows: list[dict[str, Any]] = []
    out = Path(cfg.out)
    if out.exists():
        try:
            rows = [r for r in json.loads(out.read_text())["rows"] if r["task"] in cfg.tasks and r["demos"] in cfg.demos
                    and all(f"success_{s}" in r for s in cfg.shifts) and r.get("episodes") == cfg.episodes]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"{out}: not a start_rule.py result ({exc}); delete it or use another --out") from exc
    columns = [Column("task"), Column("demos"), Column("success_id", "ID", ".2f")]
    for spec in cfg.shifts:
        columns += [Column(f"success_{spec}", f"OOD {spec}", ".2f"), Column(f"expert_{spec}", f"expert {spec}", ".2f")]
    columns += [Column("accepted_text", "accepted under")]

    def write() -> None:
        for r in rows:
            r["accepted"], r["reasons"] = verdict(r, cfg, rows)
            r["accepted_text"] = ", ".join(r["accepted"]) or "no"
        accepted = [r for r in rows if r["accepted"]]
        write_result(cfg.out, "start_rule", kind="experiment", config=cfg, columns=columns, rows=rows,
                     summary={"accepted": [{"task": r["task"], "demos": r["demos"], "shifts": r["accepted"]}
                                           for r in accepted]},
                     goal=f"a start with ID success in [{cfg.id_low}, {cfg.id_high}] and OOD success <= "
                          f"{cfg.ood_high} under a solvable shift", goal_met=bool(accepted),
                     headline="accepted: " + (", ".join(f"{r['task']} {r['demos']} demos ({', '.join(r['accepted'])})"
                                                        for r in accepted) or "none"))

    done = {(r["task"], r["demos"]) for r in rows}
    for task in cfg.tasks:
        for row in task_rows(task, cfg, done):
            rows.append(row)
            write()
    rows.sort(key=lambda r: (cfg.tasks.index(r["task"]), r["demos"]))
    write()
    print_table(rows, columns)


if __name__ == "__main__":
    main()
