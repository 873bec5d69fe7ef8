"""``evta export``: write an episode store in the paper's HDF5 rollout layout (``traj_<i>`` groups)."""

from __future__ import annotations

import argparse

from . import parse_key_map


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="episode store to read")
    parser.add_argument("--out", required=True, help="HDF5 file to write (replaced atomically)")
    parser.add_argument("--camera-map", nargs="*", default=None, metavar="EVTA=LAYOUT",
                        help="evta key -> layout name, e.g. corner=main gripperPOV=wrist (default: the "
                             "third-person key becomes main, the wrist key wrist)")
    parser.add_argument("--round", type=int, default=None, help="export only episodes of this RLER round")
    parser.add_argument("--task", default=None, help="export only episodes of this task")
    parser.add_argument("--no-compression", action="store_true", help="store images uncompressed")
    parser.add_argument("--allow-incompatible", action="store_true",
                        help="write episodes the paper authors' loader would misread (no main or wrist camera, "
                             "frame_skip > 1); by default they are refused and no file is written")


def run(args: argparse.Namespace) -> int:
    from ..store import open_store
    from .hdf5 import write_paper_hdf5

    store = open_store(args.store)
    match = {k: v for k, v in (("round", args.round), ("task", args.task)) if v is not None}
    indices = store.select(**match) if match else list(range(len(store)))
    key_map = parse_key_map(args.camera_map) if args.camera_map is not None else None
    count = write_paper_hdf5((store[i] for i in indices), args.out, key_map=key_map,
                             compression=None if args.no_compression else "gzip",
                             allow_incompatible=args.allow_incompatible)
    print(f"exported {count} episodes from {args.store} to {args.out}")
    return 0
