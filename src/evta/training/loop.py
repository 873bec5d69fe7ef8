"""The names :mod:`evta.training` was once one module of, importable from here as before; each now lives in
the module of its job (see :mod:`evta.training`)."""

from evta.training.batching import (  # noqa: F401
    Batch,
    Chunk,
    _gather,
    _offset,
    _union,
    anchor_every_frames,
    batches_ahead,
    build_batch,
    chunk_anchors,
    chunks_per_step,
    config_epoch_chunks,
    encode_batch_frames,
    epoch_chunks,
    sampled_anchors,
    shares_frame_features,
    shift_images,
    split_step,
)
from evta.training.checkpoint import (  # noqa: F401
    _optimizer_tensors,
    checkpoint_state,
    load_checkpoint,
    load_checkpoint_state,
    save_checkpoint,
)
from evta.training.config import PRECISIONS, VAL_SPLITS, AccelerateConfig, TrainConfig  # noqa: F401
from evta.training.objectives import bf16_autocast, forward_windows, lambda_returns, objective_names  # noqa: F401
from evta.training.objectives.loss import loss_and_stats, regression_targets  # noqa: F401
from evta.training.prepare import (  # noqa: F401
    build_model,
    check_observation_specs,
    fit_normalizers,
    prepare_training,
)
from evta.training.source import EpisodeSource, _spec_and_where, data_fingerprint  # noqa: F401
from evta.training.trainer import enable_gradient_checkpointing, train  # noqa: F401
from evta.training.validation import propagation_floor, split_validation, validation_metrics  # noqa: F401
