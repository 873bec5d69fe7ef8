"""Readers and writers between evta episodes and the formats users already have.

* :mod:`evta.data.io.lerobot` — LeRobot datasets, layouts v2.1 and v3.0 (pyarrow + PyAV, no lerobot import)
* :mod:`evta.data.io.hdf5` — the paper's released rollout layout (``traj_<i>`` groups; read and write) and
  LIBERO / robomimic demonstrations (``data/demo_<i>``; read)

Every reader streams: it yields one :class:`~evta.data.episode.Episode` at a time. Heavy dependencies
(pyarrow, av, h5py: the ``io`` extra) are imported only when a reader runs.
"""

from __future__ import annotations

from typing import Any


class FormatError(ValueError):
    """A file that does not hold what its format promises. The message names file, episode and field."""


def parse_key_map(items: list[str] | None) -> dict[str, str]:
    """``["src=dst", ...]`` (command-line form) -> ``{src: dst}``."""
    out: dict[str, str] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"key mapping {item!r}: expected SRC=DST")
        src, dst = item.split("=", 1)
        if not src or not dst:
            raise ValueError(f"key mapping {item!r}: expected SRC=DST with both names non-empty")
        out[src] = dst
    return out


def require(module: str, extra: str = "io") -> Any:
    """Import an optional dependency, or fail with the install command that provides it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise RuntimeError(f"{module} is needed for this format: pip install 'evta[{extra}]'") from exc


__all__ = ["FormatError", "parse_key_map", "require"]
