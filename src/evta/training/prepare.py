"""Before the first step: the source, the train/validation split, and a model built for (or checked
against) the config and the data."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from evta.data.observations import missing_key_error, select_spec
from evta.models.base import SuccessModel
from evta.training.config import TrainConfig
from evta.training.objectives import make_objective
from evta.training.source import EpisodeSource, _spec_and_where
from evta.training.validation import split_validation


def fit_normalizers(model: SuccessModel, source: EpisodeSource, episodes: Sequence[int]) -> None:
    keys = list(model.vector_keys)
    if not keys:
        return
    sums = {k: 0.0 for k in keys}
    squares = {k: 0.0 for k in keys}
    count = 0
    for i in episodes:
        ep = source[i]
        for k in keys:
            x = ep.observations[k].astype(np.float64)
            sums[k] = sums[k] + x.sum(0)
            squares[k] = squares[k] + (x ** 2).sum(0)
        count += ep.num_frames
    for k in keys:
        mean = sums[k] / count
        model.fit_normalizer(k, mean, np.sqrt(np.maximum(squares[k] / count - mean ** 2, 0.0)))


def check_observation_specs(model: SuccessModel, source: EpisodeSource, episodes: Sequence[int]) -> None:
    """Every episode must carry the observations the model reads (its observation set; other keys are
    ignored), in the shapes it was built for (checked up front from the store index or the episodes'
    specs, so a bad episode fails with its name, not mid-run)."""
    config = getattr(model, "config", None)
    want = getattr(config, "obs_spec", None)
    if not want:
        return
    for i in episodes:
        spec, where = _spec_and_where(source, i)
        for key in model.observation_keys:
            if key not in spec:
                raise missing_key_error(where, key, spec, model.obs_set)
            if list(spec[key]["shape"]) != list(want[key]["shape"]):
                raise ValueError(f"{where}: field 'observations[{key!r}]': shape {list(spec[key]['shape'])} but "
                                 f"the model expects {list(want[key]['shape'])}")


def build_model(source: EpisodeSource, episodes: Sequence[int], cfg: TrainConfig) -> SuccessModel:
    """A small-backbone model for the keys ``cfg.obs_set`` selects from the first training episode."""
    from evta.models.reward_model import RewardModel

    torch.manual_seed(cfg.seed)
    spec, where = _spec_and_where(source, episodes[0])
    model = RewardModel(cfg.model.model_config(select_spec(spec, cfg.obs_set, where), cfg.window, cfg.stride))
    fit_normalizers(model, source, episodes)
    return model


def prepare_training(episodes, cfg: TrainConfig, model: SuccessModel | None, who: str = "train",
                     val_fraction: float | None = None):
    """Source, train/validation split, and a model checked against the config and the data: shared by
    :func:`train` and the accelerate loop. Returns ``(source, train_ids, val_ids, model)``."""
    model_set = model.obs_set if model is not None else None
    if model_set is not None and model_set != cfg.obs_set:
        raise ValueError(f"{who}: the model passed in reads obs_set {model_set!r} but the config asks obs_set "
                         f"{cfg.obs_set!r}; train it with obs_set={model_set!r} (--obs-set {model_set}) or start "
                         f"a new model")
    source = EpisodeSource(episodes, cfg.cache_episodes)
    if len(source) == 0:
        raise ValueError(f"{who}: no episodes to train on")
    fraction = cfg.val_fraction if val_fraction is None else val_fraction
    train_ids, val_ids = split_validation(source, fraction, cfg.seed, cfg.val_split)
    train_ids = make_objective(cfg).training_episodes(source, train_ids, who)
    model = model if model is not None else build_model(source, train_ids, cfg)
    if (model.window, model.stride) != (cfg.window, cfg.stride):
        raise ValueError(f"{who}: the model's protocol is w={model.window}, s={model.stride} but the config asks "
                         f"w={cfg.window}, s={cfg.stride}")
    check_observation_specs(model, source, train_ids + val_ids)
    return source, train_ids, val_ids, model
