"""``evta export``: write an episode store as the paper's HDF5 rollouts (``traj_<i>`` groups, the default) or
as a LeRobot v3.0 dataset (``--format lerobot``)."""

from __future__ import annotations

import argparse

from evta.data.io import parse_key_map


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--store", required=True, help="episode store to read")
    parser.add_argument("--out", required=True,
                        help="hdf5: the file to write (replaced atomically); lerobot: the dataset directory to "
                             "create (must not exist, or be empty, unless --overwrite)")
    parser.add_argument("--format", choices=("hdf5", "lerobot"), default="hdf5",
                        help="hdf5: the paper's traj_<i> rollout layout (default); lerobot: a LeRobot v3.0 "
                             "dataset (parquet + mp4) that LeRobotDataset and `evta import --format lerobot` read")
    parser.add_argument("--camera-map", nargs="*", default=None, metavar="EVTA=NAME",
                        help="evta key -> layout name. hdf5: e.g. corner=main gripperPOV=wrist (default: the "
                             "third-person key becomes main, the wrist key wrist); lerobot: e.g. corner=top "
                             "writes observation.images.top (default: the evta key)")
    parser.add_argument("--round", type=int, default=None, help="export only episodes of this RLER round")
    parser.add_argument("--task", default=None, help="export only episodes of this task")
    hdf5 = parser.add_argument_group("hdf5 only")
    hdf5.add_argument("--no-compression", action="store_true", help="store images uncompressed")
    hdf5.add_argument("--allow-incompatible", action="store_true",
                      help="write episodes the paper authors' loader would misread (no main or wrist camera, "
                           "frame_skip > 1); by default they are refused and no file is written")
    lerobot = parser.add_argument_group("lerobot only")
    lerobot.add_argument("--fps", type=int, default=None,
                         help="frames per second of the dataset (timestamps are frame_index / fps; default: the "
                              "first episode's fps metadata, else 10)")
    lerobot.add_argument("--vcodec", choices=("auto", "h264", "av1"), default="auto",
                         help="video codec (auto: H.264 when this PyAV build can encode it, else AV1)")
    lerobot.add_argument("--crf", type=int, default=None,
                         help="video quality, lower is better and larger (default 18)")
    lerobot.add_argument("--pix-fmt", choices=("yuv444p", "yuv420p"), default=None,
                         help="video pixel format (default: yuv444p for H.264, full colour resolution; yuv420p "
                              "halves it, plays in web browsers, and is the only choice for AV1)")
    lerobot.add_argument("--no-actions", action="store_true",
                         help="leave out the action feature (by default it is written when the first episode "
                              "has one action between consecutive frames)")
    lerobot.add_argument("--robot-type", default=None, help="robot_type recorded in meta/info.json")
    lerobot.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")


def _refuse_foreign_options(args: argparse.Namespace) -> None:
    if args.format == "lerobot":
        given = [flag for flag, on in (("--no-compression", args.no_compression),
                                       ("--allow-incompatible", args.allow_incompatible)) if on]
    else:
        given = [flag for flag, on in (("--fps", args.fps is not None), ("--vcodec", args.vcodec != "auto"),
                                       ("--crf", args.crf is not None), ("--pix-fmt", args.pix_fmt is not None),
                                       ("--no-actions", args.no_actions),
                                       ("--robot-type", args.robot_type is not None),
                                       ("--overwrite", args.overwrite)) if on]
    if given:
        raise ValueError(f"{', '.join(given)}: not an option of --format {args.format}")


def run(args: argparse.Namespace) -> int:
    from evta.data.store import open_store

    _refuse_foreign_options(args)
    store = open_store(args.store)
    match = {k: v for k, v in (("round", args.round), ("task", args.task)) if v is not None}
    indices = store.select(**match) if match else list(range(len(store)))
    key_map = parse_key_map(args.camera_map) if args.camera_map is not None else None
    episodes = (store[i] for i in indices)
    if args.format == "lerobot":
        from evta.data.io.lerobot_export import DEFAULT_CRF, write_lerobot

        summary = write_lerobot(episodes, args.out, fps=args.fps, key_map=key_map, vcodec=args.vcodec,
                                crf=DEFAULT_CRF if args.crf is None else args.crf, pix_fmt=args.pix_fmt,
                                actions=False if args.no_actions else None, robot_type=args.robot_type,
                                overwrite=args.overwrite)
        print(f"exported {summary.episodes} episodes ({summary.frames} frames, {summary.tasks} tasks) from "
              f"{args.store} to {args.out} as a LeRobot v3.0 dataset"
              + (f"; videos {', '.join(summary.video_keys)} encoded with {summary.encoder}" if summary.video_keys
                 else ""))
        if summary.actions_left_out:
            print(f"note: actions of {summary.actions_left_out} episodes were left out: "
                  + ("--no-actions was given" if args.no_actions else
                     "the first episode has no one-action-per-frame sequence (episodes stored every frame_skip > 1 "
                     "env steps keep an action per env step), so the dataset has no action feature"))
        return 0
    from evta.data.io.hdf5 import write_paper_hdf5

    count = write_paper_hdf5(episodes, args.out, key_map=key_map,
                             compression=None if args.no_compression else "gzip",
                             allow_incompatible=args.allow_incompatible)
    print(f"exported {count} episodes from {args.store} to {args.out}")
    return 0
