"""Training reward models, one job a module:

* :mod:`~evta.training.config`: :class:`TrainConfig` (objective and model settings nested) and
  :class:`AccelerateConfig`;
* :mod:`~evta.training.source`: where the episodes come from (:class:`EpisodeSource`);
* :mod:`~evta.training.batching`: anchors, chunks and batches;
* :mod:`~evta.training.objectives`: the objectives, registered by name (``td``, ``mc``, ``progress``), and the loss;
* :mod:`~evta.training.validation`: the validation split, its metrics and the early-stopping floor;
* :mod:`~evta.training.prepare`: the model built for and checked against the data;
* :mod:`~evta.training.checkpoint`: resumable checkpoints;
* :mod:`~evta.training.trainer`: :func:`train`, the loop;
* accelerate (:mod:`~evta.training.distributed`), soft targets (:mod:`~evta.training.augment`) and the
  paper-scale presets (:mod:`~evta.training.presets`).

``from evta.training import TrainConfig, train`` keeps working; torch is imported when a name is first used."""

_WHERE = {
    "TrainConfig": "config", "AccelerateConfig": "config", "ObjectiveConfig": "config", "ModelOptions": "config",
    "EpisodeSource": "source", "data_fingerprint": "source",
    "Batch": "batching", "Chunk": "batching", "build_batch": "batching", "epoch_chunks": "batching",
    "sampled_anchors": "batching", "shift_images": "batching",
    "Objective": "objectives", "register_objective": "objectives", "make_objective": "objectives",
    "get_objective": "objectives", "objective_names": "objectives", "lambda_returns": "objectives",
    "loss_and_stats": "objectives.loss", "regression_targets": "objectives.loss",
    "split_validation": "validation", "validation_metrics": "validation", "propagation_floor": "validation",
    "build_model": "prepare", "prepare_training": "prepare",
    "save_checkpoint": "checkpoint", "load_checkpoint": "checkpoint",
    "train": "trainer", "Trainer": "trainer",
}

__all__ = sorted(_WHERE)


def __getattr__(name):
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"evta.training.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'evta.training' has no attribute {name!r}")
