"""evta: demonstration-free success-probability reward learning (eVTA0) and RL with Evolving Rewards."""

from evta.data.episode import Episode, EpisodeError
from evta.data.store import EpisodeStore, StoreError, open_store

__version__ = "0.1.0"

__all__ = ["Episode", "EpisodeError", "EpisodeStore", "StoreError", "open_store", "__version__"]


def __getattr__(name):  # lazy: importing evta must not pay for torch until a model is needed
    if name in ("RewardModel", "ModelConfig"):
        from evta.models import reward_model
        return getattr(reward_model, name)
    if name in ("load_model", "CheckpointError", "SuccessModel"):
        from evta import models
        return getattr(models, name)
    if name in ("TrainConfig", "train"):
        from evta import training
        return getattr(training, name)
    raise AttributeError(f"module 'evta' has no attribute {name!r}")
