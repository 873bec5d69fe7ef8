"""The one interface of a policy optimiser, and the registry of them by name.

An algorithm fine-tunes a start policy with a reward (:class:`evta.rl.reward.RewardSpec`) for a
:class:`Budget`, on envs it makes with an env factory, calling :class:`Callbacks` on the way, and returns a
:class:`Result` (the final policy and its history). Where the reward enters is the algorithm's business:
per finished episode (:meth:`RewardSpec.episode`), through the env (:meth:`RewardSpec.wrap`), or, for an
offline algorithm, by relabelling its data once.

Adding an algorithm is one file with a config dataclass and an :class:`Algorithm` subclass, plus one
:func:`register` line in :mod:`evta.rl.algorithms`. The config's fields that carry help text
(:func:`evta.config.opt`) become options of ``evta rl`` and ``experiments/paper/rl_table.py``, prefixed with the
algorithm's name (``--ppo-gamma``); fields without help are set by the runner (budget, seeds).
"""

from __future__ import annotations

import argparse
import dataclasses
import typing
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

from evta.config import add_dataclass_arguments, dataclass_from_args

EnvFactory = Callable[[], Any]
"""A fresh training env (dict observations with the policy's state key; it renders the cameras the reward
reads). The algorithm closes every env it makes."""


@dataclasses.dataclass
class Budget:
    """How much an algorithm may use, and where its episodes sit in the run's stream of training layouts."""

    episodes: int
    """Interaction episodes (online); for an offline algorithm given no data, the rollouts it collects."""
    updates: int = 0
    """Gradient updates of an offline algorithm."""
    layout_seed: int | None = None
    """The stream of training layouts and exploration noise (None: the algorithm's seed)."""
    first_episode: int = 0
    """Index of this run's first episode in that stream (RLER's rounds continue one stream)."""


@dataclasses.dataclass
class Callbacks:
    """``on_mark(progress, policy)`` runs once the progress (interaction episodes, or updates offline) first
    reaches each of ``marks`` (ascending; at most one mark per check). ``on_rollouts(layout, episodes)``
    sees each group of training rollouts from one layout as soon as it is sampled, where the algorithm
    has such groups (:attr:`Algorithm.groups_rollouts`)."""

    marks: Sequence[int] = ()
    on_mark: Callable[[int, Any], None] | None = None
    on_rollouts: Callable[[int, list[Any]], None] | None = None


class Marks:
    """The marks of :class:`Callbacks`, consumed in order."""

    def __init__(self, marks: Sequence[int], on_mark: Callable[[int, Any], None] | None):
        self.pending, self.on_mark = sorted(int(m) for m in marks), on_mark

    def reached(self, progress: int) -> bool:
        """True once per mark, at the first check whose progress is at or past it (then call ``on_mark``;
        the caller builds the policy only then)."""
        if self.on_mark is not None and self.pending and progress >= self.pending[0]:
            self.pending.pop(0)
            return True
        return False


@dataclasses.dataclass
class Result:
    policy: Any
    """The fine-tuned policy (the start policy is left untouched)."""
    history: list[dict[str, Any]]
    """One row per iteration (online) or per logged update (offline); empty where the optimiser keeps none."""
    record: dict[str, Any]
    """A short summary of the run (what it used and measured), written beside the history."""
    episodes_used: int
    """Interaction episodes the run consumed (offline: episodes in its data)."""
    config: Any = None
    """The config the run used (the algorithm's, with the budget and seeds filled in); None: the algorithm's."""


class Algorithm:
    """A policy optimiser behind the one interface; subclasses set the class attributes and :meth:`train`."""

    name: ClassVar[str]
    config_cls: ClassVar[type]
    online: ClassVar[bool] = True
    """False: learns from a fixed data set (relabelled with the reward), its budget counted in updates."""
    lr_field: ClassVar[str] = "lr"
    """The config field that a generic ``--lr`` sets (the policy's step size)."""
    exact_marks: ClassVar[bool] = True
    """Whether calling ``on_mark`` leaves the run as it would be without it (PPO's copy of the actor draws
    from torch's global generator, so saving checkpoints on the way would change the run)."""
    groups_rollouts: ClassVar[bool] = False
    """Whether its training rollouts come in groups per layout (``Callbacks.on_rollouts``): such rollouts can
    be kept as reward-model data."""
    progress_key: ClassVar[str] = "episodes"
    """The key a learning-curve point gives its progress under."""

    def __init__(self, config: Any = None):
        self.config = self.config_cls() if config is None else config

    def with_options(self, seed: int | None = None, lr: float | None = None, **fields: Any) -> Algorithm:
        """A copy whose config has ``seed``, the policy learning rate ``lr`` (None: the config's) and ``fields``."""
        changes = dict(fields)
        if seed is not None:
            changes["seed"] = seed
        if lr:
            changes[self.lr_field] = lr
        return type(self)(dataclasses.replace(self.config, **changes))

    def episodes_used(self, budget: Budget) -> int:
        """The interaction episodes a budget buys (an algorithm that rounds to whole iterations says so)."""
        return budget.episodes

    def describe(self) -> str:
        """A few words for tables and reports."""
        return self.name

    @property
    def budget_unit(self) -> str:
        """What its budget counts."""
        return "interaction episodes" if self.online else f"{self.name.upper()} updates"

    def train(self, start: Any, reward: Any, make_env: EnvFactory, budget: Budget,
              callbacks: Callbacks | None = None, data: Any = None) -> Result:
        """Fine-tune ``start`` with ``reward`` for ``budget``. An offline algorithm learns from ``data``
        (:class:`evta.rl.iql.Transitions`, rewards already relabelled) or, without it, from
        ``budget.episodes`` rollouts of ``start`` it collects and relabels with ``reward``."""
        raise NotImplementedError


ALGORITHMS: dict[str, type[Algorithm]] = {}
"""name → algorithm class; fill with :func:`register`."""


def register(cls: type[Algorithm]) -> type[Algorithm]:
    """Add an algorithm under its ``name`` (usable as a class decorator)."""
    if not dataclasses.is_dataclass(cls.config_cls):
        raise TypeError(f"{cls.__name__}.config_cls must be a dataclass")
    ALGORITHMS[cls.name] = cls
    return cls


class _Names(Sequence):
    """The registered names in registration order, read when used: choices that see later registrations."""

    def __getitem__(self, index: Any) -> Any:
        return list(ALGORITHMS)[index]

    def __len__(self) -> int:
        return len(ALGORITHMS)

    def __repr__(self) -> str:
        return repr(tuple(ALGORITHMS))


def names() -> Sequence[str]:
    """The registered names, a live view (what ``--algo`` accepts)."""
    return _Names()


def get_algorithm(name: str, config: Any = None) -> Algorithm:
    if name not in ALGORITHMS:
        raise ValueError(f"--algo: unknown {name!r}; choose from {tuple(ALGORITHMS)}")
    return ALGORITHMS[name](config)


def _options_class(cls: type[Algorithm]) -> type:
    """A dataclass of the config's option fields renamed ``<name>_<field>`` (``--<name>-<field>``)."""
    hints = typing.get_type_hints(cls.config_cls)
    fields = []
    for f in dataclasses.fields(cls.config_cls):
        if not f.metadata.get("help"):
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        fields.append((f"{option_prefix(cls)}{f.name}", hints[f.name],
                       dataclasses.field(default=default, metadata=f.metadata)))
    return dataclasses.make_dataclass(cls.config_cls.__name__, fields)


def option_prefix(cls: type[Algorithm]) -> str:
    return cls.name.replace("-", "_") + "_"


def option_classes() -> tuple[type, ...]:
    """One dataclass per registered algorithm: its config's option fields, named ``<name>_<field>``."""
    return tuple(_options_class(cls) for cls in ALGORITHMS.values())


def add_algorithm_arguments(parser: argparse.ArgumentParser) -> None:
    """Every registered algorithm's options, ``--<name>-<field>``, generated from its config."""
    for options in option_classes():
        add_dataclass_arguments(parser, options)


def algorithm_from_args(name: str, args: argparse.Namespace) -> Algorithm:
    """The algorithm ``name`` with its config from the parsed options of :func:`add_algorithm_arguments`."""
    cls = type(get_algorithm(name))
    prefix = option_prefix(cls)
    options = dataclass_from_args(_options_class(cls), args)
    values = {k[len(prefix):]: v for k, v in dataclasses.asdict(options).items()}
    return cls(dataclasses.replace(cls.config_cls(), **values))


def changed_options(algorithm: Algorithm) -> dict[str, Any]:
    """The option fields of an algorithm's config that differ from their defaults (for naming a run)."""
    default = algorithm.config_cls()
    return {f.name: getattr(algorithm.config, f.name) for f in dataclasses.fields(algorithm.config)
            if f.metadata.get("help") and getattr(algorithm.config, f.name) != getattr(default, f.name)}
