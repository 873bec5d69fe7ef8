"""An episode's initial object/goal layout: what a layout-grouped validation split groups by.

MetaWorld's MT1 builds 50 layouts per (task, collection seed), so the training rollouts of one collection
repeat layouts: an episode-level validation split then holds many episodes whose layout some training
episode had, while held-out rollouts from another collection seed have none. Grouping the split by layout
keeps every validation layout new to training, as on the held-out data.

The layout comes from the episode's ``meta["layout"]`` when a collector recorded one (any hashable value,
e.g. an init-state index), otherwise from the first frame of MetaWorld's 39-d simulator ``state``, which
every MetaWorld store keeps (the model need not read it): the goal position ``state[36:39]`` and the first
object's position ``state[4:7]``, rounded to 0.1 mm.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

METAWORLD_STATE_DIM = 39
METAWORLD_GOAL = slice(36, 39)
METAWORLD_OBJECT = slice(4, 7)


class MetaWorldLayout(NamedTuple):
    goal: tuple[float, ...]
    object: tuple[float, ...]


def metaworld_layout(state0: np.ndarray) -> MetaWorldLayout:
    """(goal position, first object's position) of a MetaWorld state vector, rounded to 0.1 mm."""
    state0 = np.asarray(state0, dtype=np.float64)
    return MetaWorldLayout(tuple(np.round(state0[METAWORLD_GOAL], 4).tolist()),
                           tuple(np.round(state0[METAWORLD_OBJECT], 4).tolist()))


def _hashable(value: Any) -> Any:
    """A recorded layout as a hashable key (a store's JSON header gives lists for tuples)."""
    if isinstance(value, (list, tuple)):
        return tuple(_hashable(v) for v in value)
    if isinstance(value, dict):
        return tuple(sorted((k, _hashable(v)) for k, v in value.items()))
    return value


def episode_layout(episode, where: str = "episode") -> tuple[str, Any]:
    """``(task, layout)`` of an episode; ``where`` names it in the error when neither source is there."""
    if episode.meta.get("layout") is not None:
        return episode.task, _hashable(episode.meta["layout"])
    state = episode.observations.get("state")
    if state is None or state.ndim != 2 or state.shape[-1] != METAWORLD_STATE_DIM:
        raise ValueError(f"{where}: a layout-grouped split needs each episode's layout, but this episode has no "
                         f"meta['layout'] and no {METAWORLD_STATE_DIM}-d MetaWorld 'state' observation to read it "
                         f"from; record meta['layout'] at collection or split by episode")
    return episode.task, metaworld_layout(state[0])
