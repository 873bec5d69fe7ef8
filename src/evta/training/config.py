"""The training settings: :class:`TrainConfig` (with its objective's and its model's settings nested, each
field also an option of ``evta train``), what a resumed run must share with the run that wrote a checkpoint,
and :class:`AccelerateConfig` (devices, processes, precision, accumulation)."""

from __future__ import annotations

import dataclasses
from typing import Any

from evta.config import flat_dict, flat_fields, nested, opt
from evta.data.observations import DEFAULT_OBS_SET, OBS_SETS, check_obs_set
from evta.models.encoders import check_encoder_name, encoder_names
from evta.models.reward_model import CONV_CHANNELS, ModelConfig, conv_channels_tuple
from evta.training.objectives import get_objective, objective_names

PRECISIONS = ("fp32", "bf16-target", "bf16")
VAL_SPLITS = ("episode", "layout")
#: What early stopping minimises on the validation split (:func:`evta.training.validation.validation_metrics`).
VAL_METRICS = ("brier", "terminal_mse")
CONTEXTS = ("window", "all")


@dataclasses.dataclass
class ObjectiveConfig:
    """Which objective trains the model (:mod:`evta.training.objectives`) and the settings objectives read."""

    method: str = opt("td", "objective: td (eVTA0), mc (Monte-Carlo regression) or progress (demos)",
                      choices=objective_names)
    ema_every: int = opt(16, "target update interval K, in optimizer steps")
    ema_alpha: float = opt(0.1, "target update rate alpha")
    shifted_next: bool = opt(False, "x_t+ as the w-frame window ending at t+s instead of x_t plus one frame")
    terminal_weight: float = opt(1.0, "loss weight of terminal tuples (d_t = 1) against the others")
    td_lambda: float = opt(0.0, "TD(lambda) inside each chunk of consecutive anchors: the truncated "
                                "lambda-return, bootstrapped at the chunk's end (0: one-step TD)")
    include_failures: bool = opt(False, "progress method: also train on failures with label 0")

    def __post_init__(self) -> None:
        get_objective(self.method)
        if not 0.0 < self.ema_alpha <= 1.0 or self.ema_every < 1:
            raise ValueError("TrainConfig: ema_alpha must be in (0, 1] and ema_every >= 1")
        if self.terminal_weight <= 0:
            raise ValueError(f"TrainConfig.terminal_weight must be > 0, got {self.terminal_weight}")
        if not 0.0 <= self.td_lambda <= 1.0:
            raise ValueError(f"TrainConfig.td_lambda must be in [0, 1], got {self.td_lambda}")


@dataclasses.dataclass
class ModelOptions:
    """The small backbone's settings :func:`evta.training.prepare.build_model` builds a
    :class:`~evta.models.reward_model.ModelConfig` from (its observation spec comes from the data)."""

    text_encoder: str = opt("minilm", "frozen task-text encoder", choices=["minilm", "hash"])
    obs_set: str = opt(DEFAULT_OBS_SET, "observations the model reads: cameras+proprio (cameras + the robot's own "
                       "'proprio' state), cameras, or privileged (every stored key, simulator state included)",
                       choices=list(OBS_SETS))
    context: str = opt("all", "frames the temporal core reads: window (the newest w of what it is "
                              "given) or all (x_t+ read whole)", choices=list(CONTEXTS))
    d_model: int = opt(128, "model width")
    n_layers: int = opt(2, "temporal transformer layers")
    conv_channels: tuple[int, ...] = opt(CONV_CHANNELS, "output channels of the conv encoder's stride-2 layers, "
                                                       "one per layer (each halves the image side)")
    image_encoder: str = opt("conv", "image encoder of the small backbone, by its registered name "
                                     "(evta.models.encoders)", choices=encoder_names)

    def __post_init__(self) -> None:
        check_obs_set(self.obs_set, "TrainConfig.obs_set")  # before any data is read
        check_encoder_name(self.image_encoder, "TrainConfig.image_encoder")
        if self.context not in CONTEXTS:
            raise ValueError(f"TrainConfig.context must be 'window' or 'all', got {self.context!r}")
        self.conv_channels = conv_channels_tuple(self.conv_channels, "TrainConfig.conv_channels")

    def model_config(self, obs_spec: dict[str, Any], window: int, stride: int) -> ModelConfig:
        return ModelConfig(obs_spec=obs_spec, obs_set=self.obs_set, window=window, stride=stride,
                           text_encoder=self.text_encoder, d_model=self.d_model, n_layers=self.n_layers,
                           context=self.context, conv_channels=self.conv_channels,
                           image_encoder=self.image_encoder)


#: Fields a resumed run need not share with the run that wrote its checkpoint.
NOT_RESUME_KEY = ("progress_bar", "out_dir", "max_steps", "cache_episodes", "checkpoint_every", "threads", "epochs")
#: What a logged config without a field trained with (the field did not exist yet).
LOGGED_DEFAULTS = {"conv_channels": CONV_CHANNELS, "shift_pixels": 0, "val_split": "episode", "weight_average": 0.0,
                   "patience_steps": 0, "min_steps": 0, "image_encoder": "conv", "val_metric": "brier"}


@flat_fields
@dataclasses.dataclass
class TrainConfig:
    """How a reward model is trained. The objective's settings (``cfg.objective``) and the model's
    (``cfg.model``) are nested configs; their fields are also keywords and attributes of this one
    (``TrainConfig(method="mc", d_model=64).d_model``), as they were before they nested."""

    window: int = opt(5, "frames per window w")
    stride: int = opt(2, "environment steps between window frames s")
    epochs: int = opt(5, "passes over the training anchors")
    batch_size: int = opt(32, "windows per optimizer step")
    chunk: int = opt(8, "consecutive anchors per chunk (frames shared inside a chunk are encoded once)")
    lr: float = opt(3e-4, "AdamW learning rate")
    weight_decay: float = opt(0.01, "AdamW weight decay")
    grad_clip: float = opt(1.0, "gradient-norm clip (0 disables)")
    anchor_every: int = opt(16, "anchors every k environment steps (a random phase per episode and epoch) plus "
                               "the terminal frame, each tuple drawn on its own as in the authors' release; "
                               "0: every stored frame, in chunks of consecutive anchors")
    long_windows: float = opt(0.5, "share of chunks whose online windows hold w+1 frames, so that a model "
                                   "reading all of x_t+ (context 'all') is trained on both lengths")
    shift_pixels: int = opt(0, "random-shift image augmentation (as in DrQ/RAD): each training tuple's camera "
                               "images are edge-padded by this many pixels and cropped back at a random "
                               "offset, the same offset for every frame of x_t and x_t+ (0: off)")
    precision: str = opt("fp32", "arithmetic of the training step: fp32, bf16-target (the TD target pass under "
                              "bf16 autocast) or bf16 (the whole forward pass too); bf16 pays only on CPUs "
                              "with AMX or AVX-512-bf16 and on GPUs", choices=list(PRECISIONS))
    weight_average: float = opt(0.0, "decay of a running average of the trainable weights per optimizer step "
                                     "(Polyak/EMA, e.g. 0.98: about the last 50 steps); validation, the best "
                                     "epoch and the returned model use the average, training is unchanged "
                                     "(0: off)")
    patience: int = opt(0, "early stopping: stop after this many epochs without a better validation "
                           "score (needs val_fraction > 0; 0: run every epoch)")
    patience_steps: int = opt(0, "early stopping in optimizer steps: stop once this many steps have passed since "
                                 "the best validation score (validated at each epoch's end; needs val_fraction > 0; "
                                 "0: off). Epochs of sampled anchors are short, so this is the budget-independent "
                                 "form of patience")
    min_steps: int = opt(0, "early stopping never stops, and never picks a best epoch, before this many optimizer "
                            "steps; training may run past --epochs: up to twice the floor plus the patience. -1: "
                            "for TD, the steps its targets need to travel from the terminal frame back to the first "
                            "(K / alpha steps per bootstrap hop of s env steps, over the longest training episode); "
                            "0 for MC and progress. 0: no floor")
    val_fraction: float = opt(0.0, "fraction of training episodes held out for early stopping (0: none)")
    val_split: str = opt("episode", "how the validation split is drawn: episode (per task and outcome) or layout "
                                    "(whole initial object/goal layouts per task, so none of them is trained on; "
                                    "MetaWorld's is read from the stored simulator state)", choices=list(VAL_SPLITS))
    val_metric: str = opt("brier", "what early stopping minimises on the validation split: brier (the Brier score of "
                                   "p̂ at every anchor against the outcome) or terminal_mse (of the terminal p̂ only; "
                                   "TD and MC)", choices=list(VAL_METRICS))
    seed: int = opt(0, "seed for initialisation, data order and the validation split")
    threads: int = opt(0, "torch CPU threads (0: leave torch's default)")
    checkpoint_every: int = opt(200, "optimizer steps between resumable checkpoints (needs out_dir)")
    max_steps: int = opt(0, "pause after this many optimizer steps in total: with an output directory the "
                            "checkpoint is written and model/ is not (rerun without it to finish); 0: no limit")
    cache_episodes: int = opt(32, "decoded episodes kept in memory when streaming from a store")
    progress_bar: bool = opt(True, "show a progress bar")
    out_dir: str | None = None
    objective: ObjectiveConfig = nested(ObjectiveConfig)
    model: ModelOptions = nested(ModelOptions)

    def __post_init__(self) -> None:
        for name in ("batch_size", "chunk", "epochs"):
            least = 0 if name == "epochs" else 1
            if getattr(self, name) < least:
                raise ValueError(f"TrainConfig.{name} must be >= {least}, got {getattr(self, name)}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"TrainConfig.val_fraction must be in [0, 1), got {self.val_fraction}")
        for name in ("anchor_every", "patience", "patience_steps", "shift_pixels"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.weight_average < 1.0:
            raise ValueError(f"TrainConfig.weight_average must be in [0, 1), got {self.weight_average}")
        get_objective(self.method).check_config(self)
        if not 0.0 <= self.long_windows <= 1.0:
            raise ValueError(f"TrainConfig.long_windows must be in [0, 1], got {self.long_windows}")
        if self.val_metric not in VAL_METRICS:
            raise ValueError(f"TrainConfig.val_metric must be one of {VAL_METRICS}, got {self.val_metric!r}")
        if self.val_metric == "terminal_mse" and not get_objective(self.method).reports_outcome:
            raise ValueError(f"TrainConfig.val_metric 'terminal_mse' needs an objective that predicts the outcome "
                             f"(TD, MC), not {self.method!r}")
        if self.val_split not in VAL_SPLITS:
            raise ValueError(f"TrainConfig.val_split must be one of {VAL_SPLITS}, got {self.val_split!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.patience and self.val_fraction <= 0:
            raise ValueError("TrainConfig.patience needs a validation split (val_fraction > 0)")
        if self.patience_steps and self.val_fraction <= 0:
            raise ValueError("TrainConfig.patience_steps needs a validation split (val_fraction > 0)")
        if self.min_steps < -1:
            raise ValueError(f"TrainConfig.min_steps must be >= -1 (-1: TD's propagation floor), got {self.min_steps}")

    @property
    def early_stopping(self) -> bool:
        return bool(self.val_fraction > 0 and (self.patience or self.patience_steps))

    def to_dict(self) -> dict[str, Any]:
        """Every field, the nested configs' included, as one flat dict (the layout training logs are saved in)."""
        return flat_dict(self)

    def resume_key(self) -> dict[str, Any]:
        """Fields a resumed run must share with the run that wrote the checkpoint. The epoch cap is not one
        of them: nothing in training depends on it but where the loop ends (there is no learning-rate
        schedule), so a run that reached its cap continues, exactly, when it is resumed with a larger one."""
        return {k: v for k, v in self.to_dict().items() if k not in NOT_RESUME_KEY}

    def resume_differences(self, logged: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
        """The resume-key fields where a training run that wrote ``logged`` (a checkpoint's or a finished run's
        config, flat or with the nested configs as dicts, which may hold fields this version no longer
        compares) differs from this config, as ``{field: (logged, now)}``. JSON gives lists for tuples; a run
        logged before the encoder's size was an option trained the default encoder."""
        logged = {**LOGGED_DEFAULTS, **flatten_logged(logged)}
        differences = {}
        for k, now in self.resume_key().items():
            then = logged.get(k)
            then = tuple(then) if isinstance(now, tuple) and isinstance(then, list) else then
            if then != now:
                differences[k] = (then, now)
        return differences

    def same_run(self, logged: dict[str, Any]) -> bool:
        """Whether a training run that wrote ``logged`` shares this config's resume key."""
        return not self.resume_differences(logged)

    def reproduces(self, log: dict[str, Any]) -> bool:
        """Whether a finished run's training log (``train_log.json``) is what this config would train: the
        same resume key, and the same epoch cap or a run that stopped early within this config's cap."""
        logged = flatten_logged(log.get("config", {}))
        if not self.same_run(logged):
            return False
        stopped_within = bool(log.get("stopped_early")) and log.get("epoch", 0) <= self.epochs
        return logged.get("epochs") == self.epochs or stopped_within


def flatten_logged(logged: dict[str, Any]) -> dict[str, Any]:
    """A logged training config in the flat layout: the nested configs' dicts (``objective``, ``model``) merged
    into it; a flat one as it is."""
    flat = {k: v for k, v in logged.items() if not (k in ("objective", "model") and isinstance(v, dict))}
    for key in ("objective", "model"):
        if isinstance(logged.get(key), dict):
            flat.update(logged[key])
    return flat


@dataclasses.dataclass
class AccelerateConfig:
    """How :func:`~evta.training.trainer.train` runs: devices, processes, precision, accumulation (``accelerate
    launch`` sets the processes; a plain call is one process)."""

    mixed_precision: str = opt("auto", "no | bf16 | fp16 | auto (bf16 on GPU, none on CPU)",
                               choices=["auto", "no", "bf16", "fp16"])
    grad_accum: int = opt(1, "micro-batches per optimizer step (the global batch stays batch_size)")
    gradient_checkpointing: bool = opt(False, "recompute activations in the backward pass (VLM backbone)")
    memory_plan: bool = opt(True, "one process, Qwen3-VL: print the memory estimate and, on a GPU the batch would "
                                  "not fit in one pass, choose --grad-accum and --gradient-checkpointing from it")
    find_unused_parameters: bool | None = opt(None, "DDP: search for parameters that get no gradient (default: "
                                                "on for the small backbone, which has some, e.g. camera embeddings "
                                                "of a state-only model; off for the VLM, whose trainable LoRA "
                                                "weights and head are all used)")
    cpu: bool = opt(False, "force CPU (gloo between processes)")
    prefetch: bool = opt(True, "build and preprocess the next micro-batch in a background thread while the step "
                               "runs (backbones with their own image preprocessing: the VLM)")

    def __post_init__(self) -> None:
        if self.grad_accum < 1:
            raise ValueError(f"AccelerateConfig.grad_accum must be >= 1, got {self.grad_accum}")
