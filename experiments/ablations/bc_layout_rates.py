"""How a BC policy's stochastic success depends on the set of layouts it is measured on.

For each task, the policy of a BC schedule (default: the packaged one) is rolled out state-only (no cameras)
on ``--fresh`` episodes each on its own fresh layout, and on ``--mt1`` episodes on MT1's 50 layouts of each
``--construction-seeds`` seed (the benchmark's collections draw their layouts from seeds 0, 1, …, 4 per
benchmark seed). A schedule calibrated on one construction seed's layouts records a rate that another
construction seed's layouts need not reproduce; this shows by how much.

    .venv/bin/python experiments/ablations/bc_layout_rates.py --tasks demo --out runs/bc_fresh/check.json

Nothing here is timed.
"""

from __future__ import annotations

import dataclasses

from evta.config import opt
from evta.results import Column, parse_config, print_table, write_result


@dataclasses.dataclass
class LayoutRatesConfig:
    """The options of ``bc_layout_rates.py``."""

    tasks: list[str] = opt(["demo"], "MetaWorld env names or presets", nargs="+")
    schedule: str | None = opt(None, "BC schedule (default: the packaged one)", metavar="PATH")
    fresh: int = opt(80, "episodes on fresh layouts (episode seeds from 1000)")
    mt1: int = opt(40, "episodes on each construction seed's MT1 layouts (episode seeds from 0)")
    construction_seeds: list[int] = opt([0, 1, 3], "MT1 construction seeds", nargs="+")
    out: str = opt("runs/bc_fresh/check.json", "JSON written here")


def main(argv: list[str] | None = None) -> None:
    from evta.envs.bc import bc_entry, make_bc_policy, stochastic_success
    from evta.envs.tasks import resolve_tasks

    cfg = parse_config(LayoutRatesConfig, __doc__, argv)
    rows = []
    for task in resolve_tasks(list(cfg.tasks)):
        entry, policy = bc_entry(task, cfg.schedule), make_bc_policy(task, cfg.schedule)
        row = {"task": task, "calibrated": entry.success_rate,
               "fresh": stochastic_success(task, policy, range(1000, 1000 + cfg.fresh), 0, entry.max_steps,
                                           layouts="fresh")}
        for seed in cfg.construction_seeds:
            row[f"mt1_{seed}"] = stochastic_success(task, policy, range(cfg.mt1), seed, entry.max_steps)
        rows.append(row)
        print(row, flush=True)
    columns = [Column("task"), Column("calibrated", spec=".2f"), Column("fresh", f"fresh layouts ({cfg.fresh})", ".2f"),
               *[Column(f"mt1_{s}", f"MT1 seed {s} ({cfg.mt1})", ".2f") for s in cfg.construction_seeds]]
    print_table(rows, columns)
    write_result(cfg.out, "bc_layout_rates", kind="experiment", config=cfg, columns=columns, rows=rows)


if __name__ == "__main__":
    main()
