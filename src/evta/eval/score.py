"""``evta score``: p̂ at every stored observation of every episode of a store, streamed to JSONL.

One line per episode: ``{"id", "task", "success", "target", "num_frames", "p": [...]}``. The file is
written under a temporary name and renamed when complete, so a killed run never leaves a partial file
under the final name.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

from evta.config import opt, required, same_as
from evta.data.collect import CollectConfig


def score_store(model, store, out_path: str | os.PathLike, progress: bool = True) -> dict:
    """Write per-step predictions for every episode; returns timing statistics."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".{out_path.name}.tmp-{os.getpid()}")
    frames = 0
    start = time.perf_counter()
    iterator = range(len(store))
    if progress:
        from evta.progress import progress_bar

        iterator = progress_bar(iterator, desc="score", unit="episode")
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


@dataclasses.dataclass
class ScoreConfig:
    """Every option of ``evta score``."""

    model: str = required("model directory written by save_pretrained / evta train / evta train-dist (either "
                          "backbone)")
    store: str = required("episode store to score")
    out: str = required("output JSONL path")
    threads: int = opt(0, "torch CPU threads (0: torch's default)")
    progress: bool = same_as(CollectConfig, "progress")
