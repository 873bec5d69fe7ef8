"""``evta score``: p̂ at every stored observation of every episode of a store, streamed to JSONL.

One line per episode: ``{"id", "task", "success", "target", "num_frames", "p": [...]}``. The file is
written under a temporary name and renamed when complete, so a killed run never leaves a partial file
under the final name.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from evta.data.store import open_store
from evta.models.factory import load_model


def score_store(model, store, out_path: str | os.PathLike, progress: bool = True) -> dict:
    """Write per-step predictions for every episode; returns timing statistics."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    frames = 0
    start = time.perf_counter()
    iterator = range(len(store))
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="score", unit="episode")
    with open(tmp, "w") as fh:
        for i in iterator:
            ep = store[i]
            p = model.predict(ep)
            frames += ep.num_frames
            fh.write(json.dumps({"id": i, "task": ep.task, "success": ep.success, "target": ep.target,
                                 "num_frames": ep.num_frames, "p": [round(float(x), 6) for x in p]}) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, out_path)
    seconds = time.perf_counter() - start
    return {"episodes": len(store), "frames": frames, "seconds": seconds, "frames_per_second": frames / seconds}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="model directory (save_pretrained output; either backbone)")
    parser.add_argument("--store", required=True, help="episode store to score")
    parser.add_argument("--out", required=True, help="output JSONL path")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    store = open_store(args.store)
    model = load_model(args.model)
    stats = score_store(model, store, args.out, progress=not args.no_progress)
    print(f"scored {stats['episodes']} episodes ({stats['frames']} frames, "
          f"{stats['frames_per_second']:.0f} frames/s) -> {args.out}")
    return 0
