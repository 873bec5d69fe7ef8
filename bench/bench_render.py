"""What one stored observation costs to render, and where that time goes (MetaWorld, offscreen, CPU).

    .venv/bin/python bench/bench_render.py [--task push-v3] [--size 64] [--renders 100]

Collection is bound by rendering: every stored observation renders each camera once. This times one
render per camera (``update_scene`` + ``render``, the fast renderer collection uses), then the same with
each visual geom group hidden in turn, to show which part of the scene the time goes to, and the
triangle count of each group's meshes. Pixel changes are reported beside each so a cheaper scene's cost
to the image is visible. Mesa's llvmpipe thread count (``LP_NUM_THREADS``) is read from the environment:
rerun with it set to compare. Writes bench/out/bench_render.json.
"""

from __future__ import annotations

import collections
import dataclasses
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from _common import BenchOptions, out_option, parse_timing_config
from evta.config import opt, same_as
from evta.results import Column, machine, print_table, write_result


@dataclasses.dataclass
class RenderConfig:
    """The options of ``bench_render.py``."""

    task: str = opt("push-v3", "MetaWorld task")
    cameras: list[str] = opt(["corner", "gripperPOV"], "cameras rendered", nargs="+")
    size: int = same_as(BenchOptions, "size")
    renders: int = opt(100, "renders per measurement (best of 3 blocks)")
    out: str = out_option("bench_render")


def main() -> None:
    args, load = parse_timing_config(RenderConfig, __doc__, "bench_render")

    import mujoco
    import numpy as np

    from evta.envs.metaworld import MetaWorldEnv

    env = MetaWorldEnv(args.task, cameras=args.cameras, size=args.size, max_steps=150, seed=0, render_every=1)
    env.reset(seed=0)
    renderer = env.renderer.renderer
    model, data = env.sim.model, env.sim.data

    def render(camera: str) -> np.ndarray:
        renderer.update_scene(data, camera=camera)
        return renderer.render()

    def ms_per_render(camera: str) -> float:
        render(camera)
        blocks = []
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(args.renders):
                render(camera)
            blocks.append((time.perf_counter() - start) / args.renders)
        return 1000 * min(blocks)

    faces: dict[int, int] = collections.Counter()
    geoms: dict[int, int] = collections.Counter()
    for g in range(model.ngeom):
        geoms[int(model.geom_group[g])] += 1
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            faces[int(model.geom_group[g])] += int(model.mesh_facenum[model.geom_dataid[g]])
    option = renderer._scene_option  # the MjvOption mujoco.Renderer passes to mjv_updateScene
    shown = [int(i) for i in range(len(option.geomgroup)) if option.geomgroup[i]]
    rows = []
    for camera in args.cameras:
        base_image = render(camera).copy()
        base = ms_per_render(camera)
        rows.append({"camera": camera, "hidden": None, "ms_per_render": round(base, 2), "pixels_changed": 0.0})
        for group in shown:
            if not geoms.get(group):
                continue
            option.geomgroup[group] = 0
            try:
                image = render(camera).copy()
                rows.append({"camera": camera, "hidden": f"group {group}", "ms_per_render": round(ms_per_render(camera), 2),
                             "pixels_changed": round(float((image != base_image).any(-1).mean()), 3)})
            finally:
                option.geomgroup[group] = 1
    env.close()

    per_obs = sum(r["ms_per_render"] for r in rows if r["hidden"] is None)
    print(f"\n{args.task}, {args.size}x{args.size}, LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'unset')}")
    print("geoms by group:", dict(geoms), " mesh triangles by group:", dict(faces))
    columns = [Column("camera"), Column("hidden"), Column("ms_per_render", "ms/render", ".2f"),
               Column("pixels_changed", "pixels changed", ".3f")]
    print_table(rows, columns)
    print(f"one stored observation ({len(args.cameras)} cameras): {per_obs:.1f} ms of rendering = "
          f"{1000 / per_obs:.0f} observations/s per core")
    summary = {"geoms_by_group": dict(geoms), "mesh_faces_by_group": dict(faces),
               "ms_render_per_observation": round(per_obs, 2), "lp_num_threads": os.environ.get("LP_NUM_THREADS")}
    write_result(args.out, "bench_render", config=vars(args), rows=rows, columns=columns, summary=summary,
                 headline=f"{summary['ms_render_per_observation']} ms rendering per stored observation",
                 machine_info=machine(load))

if __name__ == "__main__":
    main()
