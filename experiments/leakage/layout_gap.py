"""Validation against held-out terminal error, by whether an episode's object/goal layout was trained on.

MetaWorld's MT1 builds 50 object/goal layouts per (task, collection seed). The validation split is held out
of the training rollouts, so it draws from the same 50 layouts (often the very layouts of training
episodes); the held-out rollouts come from another collection seed and so from layouts never trained on.
This splits the terminal MSE ``(p̂(x_T) − z)²`` of a trained model by that: validation episodes whose layout
(the goal and object positions of their first frame, read from the stored simulator state, which the model
does not read) occurs among the training episodes or not, and held-out episodes whose goal position
occurs among them or not. ``wrong side`` counts the episodes whose terminal p̂ is on the wrong side of 0.5.

    .venv/bin/python experiments/leakage/layout_gap.py --data runs/demo/data/seed0 --seed 0 runs/demo/runs/seed0/td

``--goal-pixels TASK ...`` also counts, per task and camera, the pixels the goal markers (MetaWorld's
sites named ``*goal*``) occupy after a few resets: each camera is rendered with the markers shown and
hidden, at the stores' size.

Prints the tables and writes runs/experiments/layout_gap.json.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from evta.config import opt, required, same_as
from evta.data.layouts import MetaWorldLayout, episode_layout
from evta.data.store import open_store
from evta.models.factory import load_model
from evta.results import Column, parse_config, print_table, write_result
from evta.training import TrainConfig
from evta.training.source import EpisodeSource
from evta.training.validation import split_validation


def layout_of(ep) -> tuple:
    return episode_layout(ep)


def goal_part(key: tuple) -> tuple:
    """The goal part of a MetaWorld layout key; a layout recorded in the episode's meta is taken whole."""
    task, layout = key
    return task, layout.goal if isinstance(layout, MetaWorldLayout) else layout


def goal_of(ep) -> tuple:
    return goal_part(layout_of(ep))


def goal_pixels(task: str, size: int, resets: int = 4) -> dict[str, float]:
    """Mean number of pixels per camera that change when the goal markers are hidden."""
    import mujoco

    from evta.envs.metaworld import MetaWorldEnv

    env = MetaWorldEnv(task, cameras=("corner", "gripperPOV"), size=size, max_steps=10, seed=0)
    model = env.sim.model
    sites = [i for i in range(model.nsite)
             if "goal" in (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) or "").lower()]
    counts: dict[str, list[int]] = {}
    for r in range(resets):
        env.reset(seed=r)
        alpha = model.site_rgba[sites, 3].copy()
        for camera in ("corner", "gripperPOV"):
            shown = env.render_camera(camera)
            model.site_rgba[sites, 3] = 0.0
            hidden = env.render_camera(camera)
            model.site_rgba[sites, 3] = alpha
            counts.setdefault(camera, []).append(int(np.any(shown != hidden, axis=-1).sum()))
    env.close()
    return {"goal_sites": len(sites), **{camera: float(np.mean(v)) for camera, v in counts.items()}}


@dataclasses.dataclass
class LayoutGapConfig:
    """The options of ``layout_gap.py``."""

    data: str = required("an `evta demo` seed's data directory (train_rollouts, eval_rollouts)")
    seed: int = same_as(TrainConfig, "seed", help="the run's seed (it draws the validation split)")
    val_fraction: float = same_as(TrainConfig, "val_fraction", default=0.15)
    val_split: str = same_as(TrainConfig, "val_split")
    out: str = opt("runs/experiments/layout_gap.json", "JSON written here")
    goal_pixels: list[str] = opt([], "also count the goal markers' pixels per camera for these tasks (give it after "
                                     "the runs)", metavar="TASK")
    runs: list[str] = opt([], "run directories holding model/ (an `evta demo` method's or `evta train --out`); none: "
                              "only count the layouts", positional=True, nargs="*")


def main(argv: list[str] | None = None) -> None:
    args = parse_config(LayoutGapConfig, __doc__, argv)
    source = EpisodeSource(open_store(Path(args.data) / "train_rollouts"), cache=512)
    train_ids, val_ids = split_validation(source, args.val_fraction, args.seed, args.val_split)
    layout_by_id = [layout_of(source[i]) for i in range(len(source))]
    layouts = {layout_by_id[i] for i in train_ids}
    goals = {goal_part(layout_by_id[i]) for i in train_ids}
    held_out = open_store(Path(args.data) / "eval_rollouts")
    per_task: dict[str, list[tuple]] = {}
    for layout in layout_by_id:
        per_task.setdefault(layout[0], []).append(layout)
    counts = {task: {"episodes": len(v), "layouts": len(set(v))} for task, v in per_task.items()}
    print_table([{"task": task, **row} for task, row in counts.items()],
                [Column("task", "task (training rollouts)"), Column("episodes"), Column("layouts", "distinct layouts")])
    rows = []
    for run in args.runs:
        model = load_model(Path(run) / "model").eval()
        groups: dict[str, list[float]] = {}
        for split, episodes, seen in (("validation", [source[i] for i in val_ids], lambda ep: layout_of(ep) in layouts),
                                      ("held-out", [held_out[i] for i in range(len(held_out))],
                                       lambda ep: goal_of(ep) in goals)):
            for ep in episodes:
                err = float((model.predict(ep)[-1] - float(ep.success)) ** 2)
                groups.setdefault(f"{split}, all", []).append(err)
                key = "layout" if split == "validation" else "goal"
                groups.setdefault(f"{split}, {key} {'trained on' if seen(ep) else 'new'}", []).append(err)
        for group, errs in groups.items():
            rows.append({"run": run, "group": group, "episodes": len(errs), "terminal_mse": float(np.mean(errs)),
                         "wrong_side": int(np.sum(np.asarray(errs) > 0.25))})
    columns = [Column("run"), Column("episodes"), Column("terminal_mse", "terminal MSE", ".4f"),
               Column("wrong_side", "wrong side"), Column("group")]
    print_table(rows, columns, title="")
    size = int(held_out.records[0]["spec"]["corner"]["shape"][0]) if "corner" in held_out.records[0]["spec"] else 64
    pixels = {task: goal_pixels(task, size) for task in args.goal_pixels}
    if pixels:
        print_table([{"task": task, **row} for task, row in pixels.items()],
                    [Column("task"), Column("goal_sites", "sites"), Column("corner", "corner", ".1f"),
                     Column("gripperPOV", "gripperPOV", ".1f")],
                    title=f"goal-marker pixels at {size}x{size} (mean over 4 resets; a camera has {size * size})")
    write_result(args.out, "layout_gap", kind="experiment", config=args, rows=rows, columns=columns,
                 summary={"train_layouts": len(layouts), "layouts_per_task": counts, "goal_pixels": pixels},
                 headline="; ".join(f"{r['group']}: terminal MSE {r['terminal_mse']:.4f}" for r in rows)
                 or f"{len(layouts)} training layouts")

if __name__ == "__main__":
    main()
