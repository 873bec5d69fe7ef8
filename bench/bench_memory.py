"""Peak memory of training as the store grows 10x (goal: flat: episodes are streamed, not loaded).

    .venv/bin/python bench/bench_memory.py [--episodes 30 300] [--frames 33] [--steps 12] [--obs-set cameras]

For each size a store of N episodes (two 64x64 cameras, a 39-d state and ``proprio`` = its first 4 values,
``--frames`` observations each) is written, then a fresh process trains TD on it (``train(open_store(path),
...)`` reading ``--obs-set``, default ``cameras+proprio``; a fixed number of optimizer steps, so the time
stays bounded while the chunks are drawn from the whole store) and reports
its peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``). A second process only materialises
``list(store)`` (what a loader that keeps every episode in memory would hold) for contrast. Peak RSS
includes torch itself (~300 MB); the difference between sizes is what the data adds.

What bounds the flat line: ``TrainConfig.cache_episodes`` decoded episodes (default 32) plus one batch;
the index (one JSON record per episode) grows linearly but is tiny. Writes bench/out/bench_memory.json.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import BenchOptions, out_option
from evta.config import opt, same_as
from evta.results import Column, machine, parse_config, print_table, write_result

CHILD_TRAIN = """
import json, resource, sys, torch
torch.set_num_threads({threads})
from evta.data.store import open_store
from evta.training.config import TrainConfig
from evta.training.trainer import train
store = open_store(sys.argv[1])
train(store, TrainConfig(method="td", epochs=1, max_steps={steps}, text_encoder="hash", progress_bar=False,
                         cache_episodes={cache}, obs_set={obs_set!r}))
print(json.dumps({{"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}}))
"""

CHILD_LOAD_ALL = """
import json, resource, sys, torch
from evta.data.store import open_store
episodes = list(open_store(sys.argv[1]))
print(json.dumps({"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "frames": sum(e.num_frames for e in episodes)}))
"""


def write_store(path: Path, n: int, frames: int, size: int) -> float:
    """A store of ``n`` episodes with smooth (compressible, camera-like) images; returns its size in MB."""
    from evta.data.episode import Episode
    from evta.data.store import EpisodeStore

    store = EpisodeStore(path)
    yy, xx = np.mgrid[0:size, 0:size]
    for i in range(n):
        rng = np.random.default_rng(i)
        state = rng.standard_normal((frames, 39)).astype(np.float32)
        t = np.arange(frames)[:, None, None]
        base = (128 + 100 * np.sin((xx[None] + 3 * t + i) / 9.0) * np.cos(yy[None] / 7.0)).astype(np.uint8)
        cam = np.repeat(base[..., None], 3, axis=-1)
        noise = rng.integers(0, 8, cam.shape, dtype=np.uint8)
        store.append(Episode(task=["push the puck", "open the drawer"][i % 2],
                             observations={"corner": cam, "gripperPOV": cam[:, ::-1] + noise,
                                           "state": state, "proprio": state[:, :4].copy()},
                             success=bool(i % 2)), source="bench", seed=i)
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def child(code: str, store: Path) -> dict:
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code, str(store)], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["wall_s"] = round(time.perf_counter() - start, 1)
    return result


@dataclasses.dataclass
class MemoryConfig:
    """The options of ``bench_memory.py``."""

    episodes: list[int] = opt([30, 300], "store sizes, in episodes, measured in turn", nargs="+")
    frames: int = same_as(BenchOptions, "frames", default=33)
    size: int = same_as(BenchOptions, "size")
    steps: int = opt(12, "optimizer steps per training run")
    cache: int = opt(32, "TrainConfig.cache_episodes")
    threads: int = same_as(BenchOptions, "threads")
    obs_set: str = same_as(BenchOptions, "obs_set")
    out: str = out_option("bench_memory")
    busy_ok: bool = opt(False, "accepted for run_all.py: peak RSS does not "
                        "depend on machine load, so this benchmark never refuses")


def main() -> None:
    args = parse_config(MemoryConfig, __doc__)

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.episodes:
            path = Path(tmp) / f"store{n}"
            disk = write_store(path, n, args.frames, args.size)
            raw = n * args.frames * (2 * args.size * args.size * 3 + (39 + 4) * 4) / 2**20
            train = child(CHILD_TRAIN.format(threads=args.threads, steps=args.steps, cache=args.cache,
                                             obs_set=args.obs_set), path)
            load_all = child(CHILD_LOAD_ALL, path)
            rows.append({"episodes": n, "frames": n * args.frames, "store_mb": round(disk, 1),
                         "decoded_mb": round(raw, 1), "train_peak_rss_mb": round(train["peak_rss_mb"], 1),
                         "train_wall_s": train["wall_s"], "load_all_peak_rss_mb": round(load_all["peak_rss_mb"], 1)})
            print(rows[-1], flush=True)

    print(f"\npeak RSS of TD training ({args.steps} steps, cache_episodes={args.cache}) as the store grows")
    columns = [Column("episodes"), Column("frames"), Column("store_mb", "store MB", ".1f"),
               Column("decoded_mb", "decoded MB", ".1f"), Column("train_peak_rss_mb", "train peak MB", ".1f"),
               Column("train_wall_s", "train s", ".1f"), Column("load_all_peak_rss_mb", "list(store) peak MB", ".1f")]
    print_table(rows, columns)
    growth = rows[-1]["train_peak_rss_mb"] / rows[0]["train_peak_rss_mb"]
    data_growth = rows[-1]["decoded_mb"] / rows[0]["decoded_mb"]
    goal = "train peak RSS flat (< 1.15x) as the store grows 10x"
    summary = {"train_peak_growth": round(growth, 3), "data_growth": round(data_growth, 1),
               "train_peak_added_mb": round(rows[-1]["train_peak_rss_mb"] - rows[0]["train_peak_rss_mb"], 1),
               "note": "peak RSS is not timing: it does not depend on machine load"}
    print(f"peak RSS x{growth:.3f} for x{data_growth:.0f} data; goal {goal}: {'met' if growth < 1.15 else 'NOT met'}")
    write_result(args.out, "bench_memory", config=vars(args), rows=rows, columns=columns, summary=summary, goal=goal,
                 goal_met=growth < 1.15,
                 headline=f"x{summary['train_peak_growth']} RSS for x{summary['data_growth']} data",
                 machine_info=machine(threads=args.threads))

if __name__ == "__main__":
    main()
