"""Image encoders of the small backbone, registered by name.

An image encoder maps ``N`` stored frames of one camera kind, ``[N, H, W, C]`` in the stored dtype (uint8
RGB, float or uint16 depth), to ``[N, d_model]`` features. It takes its input channels and how to scale the
values to ``[0, 1]`` from the key's declared :class:`~evta.data.schema.Feature`, so one encoder class
serves RGB and depth keys alike. ``ModelConfig.image_encoder`` names the encoder a model uses.

Adding one is one new file plus one registration line beside the class::

    @register_encoder("my-encoder")
    class MyEncoder(nn.Module):
        def __init__(self, feature: Feature, config: ModelConfig): ...
        def forward(self, frames: torch.Tensor) -> torch.Tensor: ...   # [N, H, W, C] -> [N, d_model]

An encoder whose weights are frozen (``requires_grad`` False, e.g. a pretrained one) is shared between the
online and the target network rather than copied (:meth:`evta.models.base.SuccessModel.make_target`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

    from evta.data.schema import Feature

__all__ = ["ENCODERS", "encoder_names", "make_encoder", "register_encoder"]

ENCODERS: dict[str, Callable[..., nn.Module]] = {}
"""name -> encoder class (called as ``cls(feature, config)``)."""


def register_encoder(name: str) -> Callable[[type], type]:
    """Class decorator: make the encoder class available as ``name`` (refuses a name already taken by
    another class)."""

    def register(cls: type) -> type:
        known = ENCODERS.get(name)
        if known is not None and known.__qualname__ != cls.__qualname__:
            raise ValueError(f"image encoder {name!r} is already registered ({known.__module__}.{known.__qualname__})")
        ENCODERS[name] = cls
        return cls

    return register


def _load_builtin() -> None:
    import evta.models.reward_model  # noqa: F401  (registers "conv")


def encoder_names() -> list[str]:
    """The registered encoder names (the built-in ones included)."""
    _load_builtin()
    return sorted(ENCODERS)


def check_encoder_name(name: str, field: str = "image_encoder") -> str:
    if name not in ENCODERS:
        _load_builtin()
    if name not in ENCODERS:
        raise ValueError(f"{field}: unknown image encoder {name!r}; registered: {sorted(ENCODERS)} (a new one "
                         "registers with @register_encoder(name) beside its class, in a module imported before "
                         "the model is built)")
    return name


def make_encoder(name: str, feature: Feature, config: Any) -> nn.Module:
    """The encoder registered as ``name`` for frames declared as ``feature``, built from the model ``config``."""
    return ENCODERS[check_encoder_name(name)](feature, config)
