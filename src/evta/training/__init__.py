"""Training reward models: the loop (:mod:`evta.training.loop`: TD, MC, progress; resume, validation, early
stopping), accelerate (:mod:`evta.training.distributed`), soft targets (:mod:`evta.training.augment`) and the
paper-scale presets (:mod:`evta.training.presets`).

``from evta.training import TrainConfig, train`` keeps working; the loop's torch import waits until then."""

__all__ = ["TrainConfig", "train"]


def __getattr__(name):
    if name in __all__:
        from evta.training import loop

        return getattr(loop, name)
    raise AttributeError(f"module 'evta.training' has no attribute {name!r}")
