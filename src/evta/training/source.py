"""Where training data enters: :class:`EpisodeSource` (a list of episodes, a store or several, streamed
through a small cache), each episode's observation spec, and the fingerprint a resumed run must match."""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

from evta.data.episode import Episode
from evta.data.store import EpisodeStore


class EpisodeSource:
    """Uniform access to a list of episodes, a store, or several stores; stores are streamed through a
    small LRU cache, so memory does not grow with the amount of stored data."""

    def __init__(self, episodes: Sequence[Episode] | EpisodeStore | Sequence[EpisodeStore], cache: int = 32):
        if isinstance(episodes, EpisodeStore):
            episodes = [episodes]
        self.stores = [e for e in episodes if isinstance(e, EpisodeStore)]
        if self.stores and len(self.stores) != len(episodes):
            raise TypeError("EpisodeSource: give episodes or stores, not a mix")
        self.is_store = bool(self.stores)
        self.items = episodes
        self.cache: OrderedDict[int, Episode] = OrderedDict()
        self.cache_size = max(1, cache)
        if self.is_store:
            self.locations = [(s, j) for s in self.stores for j in range(len(s))]
            self.meta = [(r["num_frames"], r["task"], float(r["target"]), bool(r["success"]),
                          int(r.get("frame_skip", 1))) for s in self.stores for r in s.records]
        else:
            self.meta = [(e.num_frames, e.task, float(e.target), e.success, e.frame_skip) for e in episodes]

    def __len__(self) -> int:
        return len(self.meta)

    def layout_view(self, i: int) -> Episode:
        """Episode ``i`` as far as :func:`evta.data.layouts.episode_layout` reads it: from a store, its
        ``state`` vector alone when it has one (the images are not decoded), else the whole episode."""
        if self.is_store and i not in self.cache:
            store, j = self.locations[i]
            if "state" in store.record(j)["spec"]:
                return store.read(j, keys=("state",))
        return self[i]

    def __getitem__(self, i: int) -> Episode:
        if not self.is_store:
            return self.items[i]
        if i in self.cache:
            self.cache.move_to_end(i)
            return self.cache[i]
        store, j = self.locations[i]
        ep = store[j]
        self.cache[i] = ep
        if len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return ep


def _spec_and_where(source: EpisodeSource, i: int) -> tuple[dict[str, Any], str]:
    """Episode ``i``'s observation spec (from the store index when streaming) and how errors name it."""
    if source.is_store:
        store, j = source.locations[i]
        return store.record(j)["spec"], f"{store.root / 'episodes' / store.record(j)['file']} (episode {j})"
    label = source.items[i]._where()
    return source.items[i].spec(), label if label != "episode" else f"episode {i} of the training list"


def data_fingerprint(source: EpisodeSource) -> str:
    """What a resumed run must train on: the stored episodes' checksums in order (a store, several stores or
    a subset), or, for in-memory episodes, each one's length, task, target, outcome and frame skip."""
    digest = hashlib.sha256()
    if source.is_store:
        for store in source.stores:
            for record in store.records:
                digest.update(record["sha256"].encode() + b"\n")
    else:
        for meta in source.meta:
            digest.update(json.dumps(list(meta)).encode() + b"\n")
    return f"{len(source)}:{digest.hexdigest()[:16]}"
