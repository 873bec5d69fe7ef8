"""Validation against held-out terminal error, by whether an episode's object/goal layout was trained on.

MetaWorld's MT1 builds 50 object/goal layouts per (task, collection seed). The validation split is held out
of the training rollouts, so it draws from the same 50 layouts (often the very layouts of training
episodes); the held-out rollouts come from another collection seed and so from layouts never trained on.
This splits the terminal MSE ``(p̂(x_T) − z)²`` of a trained model by that: validation episodes whose layout
(the goal and object positions of their first frame, read from the stored simulator state, which the model
does not read) occurs among the training episodes or not, and held-out episodes whose goal position
occurs among them or not. ``wrong side`` counts the episodes whose terminal p̂ is on the wrong side of 0.5.

    .venv/bin/python bench/layout_gap.py --data runs/demo/data/seed0 --seed 0 runs/demo/runs/seed0/td

``--goal-pixels TASK ...`` also counts, per task and camera, the pixels the goal markers (MetaWorld's
sites named ``*goal*``) occupy after a few resets: each camera is rendered with the markers shown and
hidden, at the stores' size.

Prints the tables and writes bench/out/layout_gap.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from evta.data.layouts import MetaWorldLayout, episode_layout
from evta.data.store import open_store
from evta.models.factory import load_model
from evta.training.loop import EpisodeSource, split_validation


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="an `evta demo` seed's data directory (train_rollouts, eval_rollouts)")
    ap.add_argument("--seed", type=int, default=0, help="the run's seed (it draws the validation split)")
    ap.add_argument("--val-fraction", type=float, default=0.15)
    ap.add_argument("--val-split", choices=["episode", "layout"], default="episode",
                    help="how the runs drew their validation split (TrainConfig.val_split)")
    ap.add_argument("--out", default="bench/out/layout_gap.json")
    ap.add_argument("--goal-pixels", nargs="*", default=[], metavar="TASK",
                    help="also count the goal markers' pixels per camera for these tasks (give it after the runs)")
    ap.add_argument("runs", nargs="*", help="run directories holding model/ (an `evta demo` method's or `evta train "
                                            "--out`); none: only count the layouts")
    args = ap.parse_args()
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
    print(f"{'task (training rollouts)':40s} {'episodes':>8s} {'distinct layouts':>16s}")
    for task, row in counts.items():
        print(f"{task[:40]:40s} {row['episodes']:8d} {row['layouts']:16d}")
    print()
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
    print(f"{'run':40s} {'episodes':>8s} {'terminal MSE':>12s} {'wrong side':>10s}  group")
    for r in rows:
        print(f"{r['run'][-40:]:40s} {r['episodes']:8d} {r['terminal_mse']:12.4f} {r['wrong_side']:10d}  {r['group']}")
    size = int(held_out.records[0]["spec"]["corner"]["shape"][0]) if "corner" in held_out.records[0]["spec"] else 64
    pixels = {task: goal_pixels(task, size) for task in args.goal_pixels}
    if pixels:
        print(f"\ngoal-marker pixels at {size}x{size} (mean over 4 resets; a camera has {size * size})")
        for task, row in pixels.items():
            print(f"  {task:20s} sites {row['goal_sites']}  corner {row['corner']:5.1f}  gripperPOV {row['gripperPOV']:5.1f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"data": args.data, "seed": args.seed, "train_layouts": len(layouts),
                               "layouts_per_task": counts, "rows": rows,
                               "goal_pixels": pixels}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
