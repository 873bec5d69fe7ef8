"""Cost of the online reward wrapper per environment step vs encoding one observation per env.

Eight MetaWorld envs (corner + gripperPOV at 64x64 + state), the small RewardModel (w=5, s=2). Frames
are real renders collected once, then replayed so that rendering does not hide the scorer's cost:

* ``encode``: ``model.encode_frames`` on the 8 newest observations — the least any scorer must pay;
* ``wrapper``: ``OnlineScorer.observe`` (encode the 8 newest frames + gather windows + one
  ``score_features`` batch) — what ``SuccessRewardVectorWrapper`` adds to each step;
* ``rescore``: the naive alternative, ``score_windows`` re-encoding every env's whole window each step.

Goal: ``wrapper / encode <= 1.5``. Writes bench/out/bench_wrapper.json.

    .venv/bin/python bench/bench_wrapper.py [--envs 8] [--steps 40] [--threads 1]
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from _common import BenchOptions, out_option, parse_timing_config
from evta.config import opt, same_as
from evta.results import Column, machine, print_table, write_result


def collect_frames(num_envs: int, steps: int, size: int) -> list[dict[str, np.ndarray]]:
    """``steps`` batched observations of ``num_envs`` MetaWorld envs under random actions."""
    from evta.envs.metaworld import make_env

    envs = [make_env("push-v3", cameras=("corner", "gripperPOV"), size=size, max_steps=500, seed=0)
            for _ in range(num_envs)]
    rng = np.random.default_rng(0)
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]
    batches = []
    for _ in range(steps):
        batches.append({k: np.stack([o[k] for o in obs]) for k in obs[0]})
        obs = [env.step(rng.uniform(-1, 1, 4))[0] for env in envs]
    for env in envs:
        env.close()
    return batches


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


@dataclasses.dataclass
class WrapperConfig:
    """The options of ``bench_wrapper.py``."""

    envs: int = opt(8, "environments stepped at once")
    steps: int = same_as(BenchOptions, "steps", default=40)
    size: int = same_as(BenchOptions, "size")
    threads: int = same_as(BenchOptions, "threads", default=1)
    out: str = out_option("bench_wrapper")


def main() -> None:
    args, load_at_start = parse_timing_config(WrapperConfig, __doc__, "bench_wrapper")
    torch.set_num_threads(args.threads)

    from evta.data.windows import window_indices
    from evta.models.reward_model import ModelConfig, RewardModel
    from evta.rl.wrapper import OnlineScorer

    batches = collect_frames(args.envs, args.steps, args.size)
    spec = {"corner": {"kind": "image", "shape": [args.size, args.size, 3]},
            "gripperPOV": {"kind": "image", "shape": [args.size, args.size, 3]},
            "state": {"kind": "vector", "shape": [39]}}
    model = RewardModel(ModelConfig(obs_spec=spec, window=5, stride=2, text_encoder="hash")).eval()
    tasks = ["push the puck to the goal"] * args.envs

    def encode_all():
        with torch.no_grad():
            for b in batches:
                model.encode_frames({k: torch.from_numpy(b[k]) for k in model.observation_keys})

    def wrapper_all():
        scorer = OnlineScorer(model, args.envs, tasks)
        for t, b in enumerate(batches):
            scorer.observe(b, t == 0)

    # the naive scorer keeps raw frames and re-encodes each env's whole window every step
    history = {k: np.stack([b[k] for b in batches], axis=1) for k in batches[0]}  # [envs, steps, ...]

    def rescore_all():
        with torch.no_grad():
            for t in range(len(batches)):
                idx = window_indices(t, model.window, model.stride)
                for e in range(args.envs):
                    model.score_windows(tasks[e], {k: v[e] for k, v in history.items()}, idx)

    repeats = 3
    per_step = {name: timed(fn, repeats) / len(batches) for name, fn in
                (("encode", encode_all), ("wrapper", wrapper_all), ("rescore", rescore_all))}
    ratio = per_step["wrapper"] / per_step["encode"]
    rows = [{"scorer": k, "ms_per_step": 1000 * v, "over_encode": v / per_step["encode"]} for k, v in per_step.items()]
    columns = [Column("scorer"), Column("ms_per_step", f"ms / step ({args.envs} envs)", ".2f"),
               Column("over_encode", "x encode", ".2f")]
    print_table(rows, columns)
    print(f"wrapper/encode = {ratio:.2f} (goal <= 1.5: {'met' if ratio <= 1.5 else 'NOT met'})")
    config = {**vars(args), "cameras": ["corner", "gripperPOV"], "window": model.window, "stride": model.stride}
    write_result(args.out, "bench_wrapper", config=config, rows=rows, columns=columns,
                 summary={"wrapper_over_encode": ratio, "rescore_over_wrapper": per_step["rescore"] / per_step["wrapper"]},
                 goal="wrapper_over_encode <= 1.5", goal_met=ratio <= 1.5, headline=f"{round(ratio, 2)}x",
                 machine_info=machine(load_at_start, args.threads))

if __name__ == "__main__":
    main()
