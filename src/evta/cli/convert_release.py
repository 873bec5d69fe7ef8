"""``evta convert-release``: a checkpoint of the authors' released eVTA0 code → an evta model directory
(:func:`evta.models.release.convert_release`)."""

from __future__ import annotations

import argparse
import dataclasses

from evta.config import add_dataclass_arguments, dataclass_from_args, opt


@dataclasses.dataclass
class ConvertReleaseConfig:
    checkpoint: str = opt("", "the released checkpoint file (checkpoint_epoch_N.pth); read without running code "
                              "from it", positional=True)
    out: str = opt("", "directory to write (adapter.safetensors + config.json), for --model / load_model")
    cameras: list[str] = opt([], "observation keys the model reads: the third-person camera, then the wrist "
                                 "camera (omit it for a single-camera checkpoint)", nargs="+")
    base_model: str | None = opt(None, "the base Qwen3-VL (hub id or local directory); default: the one the "
                                       "checkpoint names")
    image_size: tuple[int, int] = opt((256, 256), "height and width evta rl renders at (the model itself reads "
                                                  "images at their own size)", nargs=2)
    local_files_only: bool = opt(False, "load the base model from local files only")

    def __post_init__(self) -> None:
        if not self.checkpoint or not self.out:
            raise ValueError("evta convert-release needs a checkpoint file and --out")
        if not self.cameras:
            raise ValueError("--cameras: name the observation keys (third-person camera, then wrist camera)")


CONFIGS = (ConvertReleaseConfig,)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, ConvertReleaseConfig)


def run(args: argparse.Namespace) -> int:
    from evta.models.release import convert_release

    cfg = dataclass_from_args(ConvertReleaseConfig, args)
    out = convert_release(cfg.checkpoint, cfg.out, cameras=cfg.cameras, base_model=cfg.base_model,
                          image_size=tuple(cfg.image_size), local_files_only=cfg.local_files_only)
    print(f"wrote {out} (release prompt style); load it with --model {out} or evta.load_model")
    return 0
