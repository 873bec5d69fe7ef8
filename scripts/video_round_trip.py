"""Pixel error of camera frames through ``evta export --format lerobot`` and ``evta import`` on a real store.

Collect a small MetaWorld store first (README), e.g.::

    MUJOCO_GL=egl .venv/bin/evta collect --out /tmp/mw_store --tasks push-v3 drawer-close-v3 --policy noisy \\
        --episodes 3 --workers 1 --frame-skip 2
    .venv/bin/python scripts/video_round_trip.py --store /tmp/mw_store --json video_round_trip.json

Each encoding (the default H.264 yuv444p crf 18, yuv420p, crf 12, crf 0, and AV1 where this PyAV build can
encode it) exports the whole store, reads it back with the same reader ``evta import`` uses, and compares
every frame of every camera with the stored one. Errors are in 0-255 pixel units: the mean absolute error
over all pixels, the worst per-frame mean, and the worst single pixel. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ENCODINGS = [  # (name, write_lerobot options)
    ("H.264 yuv444p crf 18 (default)", {"vcodec": "h264"}),
    ("H.264 yuv444p crf 12", {"vcodec": "h264", "crf": 12}),
    ("H.264 yuv420p crf 18", {"vcodec": "h264", "pix_fmt": "yuv420p"}),
    ("H.264 yuv444p crf 0", {"vcodec": "h264", "crf": 0}),
    ("AV1 yuv420p crf 18", {"vcodec": "av1"}),
]


def measure(store, options: dict, tmp: Path) -> dict:
    from evta.data.io.lerobot import read_lerobot
    from evta.data.io.lerobot_export import write_lerobot

    root = tmp / "dataset"
    summary = write_lerobot(iter(store), root, overwrite=True, **options)
    total = count = 0.0
    worst_frame = 0.0
    worst_pixel = 0
    frames = 0
    for original, episode in zip(store, read_lerobot(root)):
        for key in original.image_keys:
            diff = np.abs(episode.observations[key].astype(np.int16) - original.observations[key].astype(np.int16))
            total += float(diff.sum())
            count += diff.size
            worst_frame = max(worst_frame, float(diff.mean(axis=(1, 2, 3)).max()))
            worst_pixel = max(worst_pixel, int(diff.max()))
            frames += len(diff)
    size = sum(p.stat().st_size for p in (root / "videos").rglob("*.mp4"))
    return {"encoder": summary.encoder, "frames": frames, "mean_error": total / count,
            "worst_frame_mean_error": worst_frame, "worst_pixel_error": worst_pixel, "video_bytes": size}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--store", required=True, help="an evta episode store with camera observations")
    parser.add_argument("--json", default="video_round_trip.json", help="where to write the results")
    args = parser.parse_args()
    from evta.data.io.lerobot_export import video_encoder
    from evta.data.store import open_store

    store = open_store(args.store)
    first = store[0]
    shapes = {k: list(first.observations[k].shape[1:]) for k in first.image_keys}
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, options in ENCODINGS:
            try:
                video_encoder(options["vcodec"])
            except RuntimeError as exc:
                print(f"{name}: skipped ({exc})")
                continue
            results.append({"encoding": name, **options, **measure(store, options, Path(tmp))})
    print(f"{args.store}: {len(store)} episodes, cameras {shapes}")
    print(f"{'encoding':34s} {'frames':>7s} {'mean':>6s} {'worst frame':>12s} {'worst pixel':>12s} {'video KiB':>10s}")
    for r in results:
        print(f"{r['encoding']:34s} {r['frames']:7d} {r['mean_error']:6.2f} {r['worst_frame_mean_error']:12.2f} "
              f"{r['worst_pixel_error']:12d} {r['video_bytes'] / 1024:10.1f}")
    Path(args.json).write_text(json.dumps({"store": str(args.store), "episodes": len(store), "cameras": shapes,
                                           "results": results}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
