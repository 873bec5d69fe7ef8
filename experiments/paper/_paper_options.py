"""What the paper's RL scripts (``rl_table.py``, ``rler_compare.py``) share: the options both take, each written
once, and their command line, which parses into the script's typed config by the machinery of the ``evta``
commands (:mod:`evta.config`), the algorithms' ``--<algo>-<field>`` options after the config's where a script
takes them."""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from typing import Any

from evta.config import add_dataclass_arguments, dataclass_from_args, opt

ALGORITHM_OPTIONS = "algorithm_options"
"""the config field that holds the values of the ``--<algo>-<field>`` options, by their ``dest``"""


@dataclasses.dataclass
class PaperOptions:
    """The options both scripts take, each written once: a script's config takes one with
    ``same_as(PaperOptions, name, default=...)``."""

    seeds: list[int] = opt([0, 1, 2, 3], "seeds: every run of a seed starts from the same BC policy and sees the same "
                                         "training layouts and exploration noise", nargs="+")
    sigma: float = opt(0.2, "exploration std of the policy optimiser and of the rollouts the reward models are "
                            "trained and scored on")
    workers: int = opt(2, "jobs side by side, one process each")
    out_dir: str = opt("runs", "everything is written here; a rerun resumes what is unfinished and skips what is "
                               "finished")
    background: bool = opt(False, "rerun this command detached from the terminal, with the same options, and "
                                  "return; its log is written in --out-dir")


class ConfigParser(argparse.ArgumentParser):
    """The command line of a script whose options are the dataclass ``cls`` (fields made with
    :func:`evta.config.opt`), followed by every registered algorithm's ``--<algo>-<field>`` options where
    ``algorithms``: :meth:`parse_args` gives the config, those options' values in its field ``algorithm_options``
    (read them with :func:`evta.rl.algorithms.algorithm_from_args`). A value the config refuses (a ``ValueError``
    of its ``__post_init__``) is an error of the command line, shown with the usage."""

    def __init__(self, cls: type, doc: str | None, epilog: str | None = None, algorithms: bool = False):
        super().__init__(description=(doc or "").split("\n")[0], epilog=epilog)
        self.config_cls = cls
        add_dataclass_arguments(self, cls)
        self.algorithm_dests: list[str] = []
        if algorithms:  # generated from the registry when the parser is built, so a newly registered one is in
            from evta.rl.algorithms import add_algorithm_arguments, option_classes

            add_algorithm_arguments(self)
            self.algorithm_dests = [f.name for options in option_classes() for f in dataclasses.fields(options)]

    def parse_args(self, args: Sequence[str] | None = None, namespace: Any = None) -> Any:  # type: ignore[override]
        parsed = super().parse_args(args, namespace)
        extra = {ALGORITHM_OPTIONS: {d: getattr(parsed, d) for d in self.algorithm_dests}} if self.algorithm_dests \
            else {}
        try:
            return dataclass_from_args(self.config_cls, parsed, **extra)
        except ValueError as e:
            self.error(str(e))


def option_values(config: Any) -> dict[str, Any]:
    """A parsed config's values by option name, as a namespace's ``vars`` held them: its fields in order, then the
    algorithm options' (for the ``args`` a script records beside its results)."""
    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name != ALGORITHM_OPTIONS}
    return {**values, **getattr(config, ALGORITHM_OPTIONS, {})}
