"""``evta export``: write an episode store as the paper's HDF5 rollouts (``traj_<i>`` groups, the default;
:func:`evta.data.io.hdf5.write_paper_hdf5`) or as a LeRobot v3.0 dataset (``--format lerobot``, layout v3.0 or ``--lerobot-version 2.1``;
:func:`evta.data.io.lerobot_export.write_lerobot`)."""

from __future__ import annotations

import argparse
import dataclasses

from evta.config import add_dataclass_arguments, dataclass_from_args, opt, required
from evta.data.io import parse_key_map


@dataclasses.dataclass
class ExportConfig:
    """Every option of ``evta export``; those marked "hdf5 only" or "lerobot only" are refused with the other
    format."""

    store: str = required("episode store to read")
    out: str = required("hdf5: the file to write (replaced atomically); lerobot: the dataset directory to create "
                        "(must not exist, or be empty, unless --overwrite)")
    format: str = opt("hdf5", "hdf5: the paper's traj_<i> rollout layout; lerobot: a LeRobot v3.0 dataset "
                              "(parquet + mp4) that LeRobotDataset and `evta import --format lerobot` read",
                      choices=["hdf5", "lerobot"])
    camera_map: list[str] | None = opt(None, "evta key -> layout name. hdf5: e.g. corner=main gripperPOV=wrist "
                                             "(default: the third-person key becomes main, the wrist key wrist); "
                                             "lerobot: e.g. corner=top writes observation.images.top (default: the "
                                             "evta key)", metavar="EVTA=NAME")
    round: int | None = opt(None, "export only episodes of this RLER round")
    task: str | None = opt(None, "export only episodes of this task")
    compression: bool = opt(True, "hdf5 only: gzip-compress images (--no-compression: store them uncompressed)")
    allow_incompatible: bool = opt(False, "hdf5 only: write episodes the paper authors' loader would misread (no "
                                          "main or wrist camera, frame_skip > 1); by default they are refused and "
                                          "no file is written")
    fps: int | None = opt(None, "lerobot only: frames per second of the dataset (timestamps are frame_index / fps; "
                                "default: the first episode's fps metadata, else 10)")
    vcodec: str = opt("auto", "lerobot only: video codec (auto: H.264 when this PyAV build can encode it, else AV1)",
                      choices=["auto", "h264", "av1"])
    crf: int | None = opt(None, "lerobot only: video quality, lower is better and larger (default 18)")
    pix_fmt: str | None = opt(None, "lerobot only: video pixel format (default: yuv444p for H.264, full colour "
                                    "resolution; yuv420p halves it, plays in web browsers, and is the only choice "
                                    "for AV1)", choices=["yuv444p", "yuv420p"])
    actions: bool = opt(True, "lerobot only: write the action feature when the first episode has actions: one "
                              "row per frame, holding the frame_skip env steps' actions to the next frame "
                              "(--no-actions: leave it out)")
    lerobot_version: str = opt("3.0", "lerobot only: the dataset layout (3.0: several episodes per file, what "
                                      "current LeRobotDataset writes; 2.1: one file per episode and "
                                      "meta/episodes.jsonl, for readers of LeRobot 2.x datasets)",
                               choices=["3.0", "2.1"])
    images: str = opt("video", "lerobot only: how camera frames are stored: video (an mp4 per camera) or parquet "
                               "(lossless PNG cells in the data files, for readers that decode images from "
                               "parquet, such as the paper authors' VOC/VROC evaluation)", choices=["video", "parquet"])
    robot_type: str | None = opt(None, "lerobot only: robot_type recorded in meta/info.json")
    overwrite: bool = opt(False, "lerobot only: replace an existing dataset at --out")


CONFIGS = (ExportConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, ExportConfig)


def _refuse_foreign_options(cfg: ExportConfig) -> None:
    if cfg.format == "lerobot":
        given = [flag for flag, on in (("--no-compression", not cfg.compression),
                                       ("--allow-incompatible", cfg.allow_incompatible)) if on]
    else:
        given = [flag for flag, on in (("--fps", cfg.fps is not None), ("--vcodec", cfg.vcodec != "auto"),
                                       ("--crf", cfg.crf is not None), ("--pix-fmt", cfg.pix_fmt is not None),
                                       ("--no-actions", not cfg.actions),
                                       ("--robot-type", cfg.robot_type is not None),
                                       ("--lerobot-version", cfg.lerobot_version != "3.0"),
                                       ("--overwrite", cfg.overwrite)) if on]
    if given:
        raise ValueError(f"{', '.join(given)}: not an option of --format {cfg.format}")


def run(args: argparse.Namespace) -> int:
    from evta.data.store import open_store

    cfg = dataclass_from_args(ExportConfig, args)
    _refuse_foreign_options(cfg)
    store = open_store(cfg.store)
    match = {k: v for k, v in (("round", cfg.round), ("task", cfg.task)) if v is not None}
    indices = store.select(**match) if match else list(range(len(store)))
    key_map = parse_key_map(cfg.camera_map) if cfg.camera_map is not None else None
    episodes = (store[i] for i in indices)
    if cfg.format == "lerobot":
        from evta.data.io.lerobot_export import DEFAULT_CRF, write_lerobot

        summary = write_lerobot(episodes, cfg.out, fps=cfg.fps, key_map=key_map, vcodec=cfg.vcodec,
                                crf=DEFAULT_CRF if cfg.crf is None else cfg.crf, pix_fmt=cfg.pix_fmt,
                                actions=None if cfg.actions else False, robot_type=cfg.robot_type,
                                overwrite=cfg.overwrite, version=cfg.lerobot_version, images=cfg.images)
        print(f"exported {summary.episodes} episodes ({summary.frames} frames, {summary.tasks} tasks) from "
              f"{cfg.store} to {cfg.out} as a LeRobot v{cfg.lerobot_version} dataset"
              + (f"; videos {', '.join(summary.video_keys)} encoded with {summary.encoder}" if summary.video_keys
                 else ""))
        if summary.actions_left_out:
            print(f"note: actions of {summary.actions_left_out} episodes were left out: "
                  + ("--no-actions was given" if not cfg.actions else
                     "the first episode's actions fill neither one action between consecutive frames nor one per "
                     "env step (frame_skip), so the dataset has no action feature"))
        return 0
    from evta.data.io.hdf5 import write_paper_hdf5

    count = write_paper_hdf5(episodes, cfg.out, key_map=key_map,
                             compression="gzip" if cfg.compression else None,
                             allow_incompatible=cfg.allow_incompatible)
    print(f"exported {count} episodes from {cfg.store} to {cfg.out}")
    return 0
