"""``evta import``: read a LeRobot dataset or HDF5 rollouts/demos and append them to an episode store.

Importing is idempotent: each episode records its ``origin`` (format, resolved file or dataset root, and the
episode's key there) in its provenance, and an episode whose origin the store already holds is skipped, so
importing a dataset twice, or again after an import that failed halfway, adds each episode once. The store
is created only once the first episode has been read, so an import that fails at once leaves no store.
"""

from __future__ import annotations

import argparse
import itertools
from collections.abc import Iterator
from pathlib import Path

from ..episode import Episode
from . import parse_key_map

FORMATS = ("lerobot", "hdf5", "robomimic")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", help="dataset root (LeRobot), or an .hdf5 file / a directory of them")
    parser.add_argument("--format", required=True, choices=FORMATS,
                        help="lerobot: LeRobot v2.1/v3.0; hdf5: the paper's traj_<i> rollouts; "
                             "robomimic: LIBERO/robomimic data/demo_<i> demonstrations (all successes)")
    parser.add_argument("--out", required=True, help="episode store to append to (created if absent)")
    parser.add_argument("--success-field", default=None,
                        help="lerobot: per-frame column or episode-metadata field holding the outcome "
                             "(default: next.success, success, is_success, episode_success)")
    parser.add_argument("--assume-success", action="store_true",
                        help="lerobot: every episode is a success (demonstration datasets)")
    parser.add_argument("--camera-map", nargs="*", default=[], metavar="SRC=DST",
                        help="rename observation keys, e.g. top=corner main=corner agentview_rgb=main")
    parser.add_argument("--keys", nargs="*", default=None, help="import only these evta observation keys")
    parser.add_argument("--no-truncate", action="store_true",
                        help="keep frames after the first success (the protocol ends episodes there)")
    parser.add_argument("--flip", choices=("auto", "yes", "no"), default="auto",
                        help="robomimic: rotate images 180 degrees (auto: yes for LIBERO files)")
    parser.add_argument("--task", default=None, help="robomimic: task string overriding the file's instruction")
    parser.add_argument("--limit", type=int, default=None, help="stop after adding this many episodes")
    parser.add_argument("--round", type=int, default=None, help="provenance: RLER round of these episodes")


def episodes_from(args: argparse.Namespace) -> Iterator[Episode]:
    camera_map = parse_key_map(args.camera_map)
    truncate = not args.no_truncate
    if args.format == "lerobot":
        from .lerobot import read_lerobot
        return read_lerobot(args.src, success_field=args.success_field, assume_success=args.assume_success,
                            camera_map=camera_map, truncate_at_success=truncate, keys=args.keys)
    if args.format == "hdf5":
        from .hdf5 import read_paper_hdf5
        return read_paper_hdf5(args.src, camera_map=camera_map, keys=args.keys)
    from .hdf5 import read_robomimic
    flip = {"auto": "auto", "yes": True, "no": False}[args.flip]
    return read_robomimic(args.src, camera_map=camera_map, flip=flip, task=args.task, keys=args.keys,
                          truncate_at_success=truncate)


def origin(args: argparse.Namespace, episode: Episode) -> str:
    """Where an imported episode came from: ``<format>:<file or dataset root>#<episode key>``."""
    meta = episode.meta
    if args.format == "lerobot":
        return f"lerobot:{Path(args.src).resolve()}#episode_{int(meta['episode_index'])}"
    key = meta.get("traj_key") if args.format == "hdf5" else meta.get("demo_key")
    return f"{args.format}:{Path(meta['file']).resolve()}#{key}"


def run(args: argparse.Namespace) -> int:
    from ..store import EpisodeStore

    episodes = iter(episodes_from(args))
    first = next(episodes, None)  # read before the store exists: a source that fails at once leaves none
    if first is None:
        print(f"no episodes in {args.src}; {args.out} left as it was")
        return 0
    store = EpisodeStore(args.out)
    before = len(store)
    seen = {(r.get("provenance") or {}).get("origin") for r in store.records}
    added = successes = skipped = 0
    for episode in itertools.chain([first], episodes):
        key = origin(args, episode)
        if key in seen:
            skipped += 1
            continue
        store.append(episode, source=f"import:{args.format}", round=args.round, origin=key)
        seen.add(key)
        added += 1
        successes += episode.success
        if args.limit is not None and added >= args.limit:
            break
    print(f"imported {len(store) - before} episodes ({successes} successes) from {args.src} into {args.out} "
          f"(store holds {len(store)}" + (f"; {skipped} already there, skipped)" if skipped else ")"))
    return 0
