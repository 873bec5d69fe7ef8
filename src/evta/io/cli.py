"""``evta import``: read a LeRobot dataset or HDF5 rollouts/demos and append them to an episode store."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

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
    parser.add_argument("--limit", type=int, default=None, help="stop after this many episodes")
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


def run(args: argparse.Namespace) -> int:
    from ..store import EpisodeStore

    store = EpisodeStore(args.out)
    before = len(store)
    successes = 0
    for count, episode in enumerate(episodes_from(args), start=1):
        store.append(episode, source=f"import:{args.format}", round=args.round)
        successes += episode.success
        if args.limit is not None and count >= args.limit:
            break
    added = len(store) - before
    print(f"imported {added} episodes ({successes} successes) from {args.src} into {args.out} "
          f"(store holds {len(store)})")
    return 0
