"""Success-probability models: the contract (:mod:`.base`), the small CPU backbone (:mod:`.reward_model`) and its
image encoders registered by name (:mod:`.encoders`), Qwen3-VL + LoRA (:mod:`.qwen3vl`), and :func:`load_model`
for a directory written by either."""

from evta.models.factory import checkpoint_kind, load_model, observation_spec

__all__ = ["CheckpointError", "SuccessModel", "checkpoint_kind", "load_model", "observation_spec"]


def __getattr__(name):  # lazy: the factory imports no torch until it loads something
    if name in ("CheckpointError", "SuccessModel"):
        from evta.models import base
        return getattr(base, name)
    raise AttributeError(f"module 'evta.models' has no attribute {name!r}")
