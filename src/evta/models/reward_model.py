"""The small CPU backbone: ``p̂(success | task, last w frames)``.

Per frame, each camera image goes through an image encoder (``ModelConfig.image_encoder``, registered by name
in :mod:`evta.models.encoders`; one per input format, shared by the cameras of that format) plus a learned
camera embedding, and each state vector through an MLP, giving ``F`` tokens per frame. A temporal
transformer reads ``[task, frame tokens (oldest first, padded frames masked out), [REWARD]]`` and a
small head on the ``[REWARD]`` query's last hidden state gives ``sigmoid(g(h))``.

The keys it reads are those of its observation set (``ModelConfig.obs_set``, :mod:`evta.data.observations`);
an episode may carry more keys, which are ignored. There is no clock: the only position the model sees
is a frame's place inside its window, never the step, the time or the episode's length.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from evta.data import observations
from evta.data.episode import Episode
from evta.data.schema import KINDS, PIXEL_KINDS, Feature, ObservationSchema, SchemaError
from evta.models.base import CheckpointError, SuccessModel, check_protocol, read_safetensors_checkpoint
from evta.models.encoders import check_encoder_name, make_encoder, register_encoder
from evta.models.text import TEXT_DIMS, embed_texts
from evta.results import write_json

CHECKPOINT_FORMAT = "evta-reward-model"
CHECKPOINT_VERSION = 1
WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"


#: The conv encoder's output channels per stride-2 layer, by default; every run trained this size before it was
#: an option, so it is also what a logged config without the field means. A narrower 16-32-32-64 trains a
#: step about 2x faster but did not hold TD's quality on every seed (docs/DESIGN-NOTES.md, "The conv
#: encoder's width").
CONV_CHANNELS: tuple[int, ...] = (32, 64, 64, 128)


def conv_channels_tuple(channels: Iterable[int], where: str) -> tuple[int, ...]:
    """``channels`` as a tuple of ints; a ``ValueError`` naming ``where`` unless there are one or more, all positive."""
    channels = tuple(int(c) for c in channels)
    if not channels or min(channels) < 1:
        raise ValueError(f"{where} must be one or more positive channel counts, got {list(channels)}")
    return channels


@dataclasses.dataclass
class ModelConfig:
    obs_spec: dict[str, dict[str, Any]]
    """Observation keys the model reads: ``{key: {"kind": "image"|"depth"|"vector", "shape": [...]}}``, the
    compact form of their declared features (:meth:`evta.data.schema.Feature.spec`)."""
    obs_set: str | None = None
    """The observation set ``obs_spec`` was selected with (:mod:`evta.data.observations`): ``cameras+proprio``,
    ``cameras`` or ``privileged``; it must read exactly ``obs_spec``'s keys. ``None`` (also a checkpoint
    written before sets were recorded) is inferred from ``obs_spec``: ``cameras`` for images only,
    ``cameras+proprio`` for images plus ``proprio``, ``privileged`` for anything else (e.g. ``state``)."""
    window: int = 5
    """Frames per window ``w``."""
    stride: int = 2
    """Environment steps between window frames ``s``."""
    text_encoder: str = "minilm"
    """Frozen task-text encoder: ``minilm`` or ``hash``."""
    d_model: int = 128
    n_layers: int = 2
    n_heads: int = 4
    conv_channels: tuple[int, ...] = CONV_CHANNELS
    dropout: float = 0.0
    backbone: str = "small"
    image_encoder: str = "conv"
    """The image encoder, by its registered name (:mod:`evta.models.encoders`): ``conv`` (the stride-2 conv
    stack, sized by ``conv_channels``) or one registered with ``@register_encoder``."""
    context: str = "window"
    """Frames the temporal core reads: ``window`` = the newest ``w`` frames of what it is given (so the
    ``w+1``-frame ``x_t⁺`` is read as the window ending at ``t+s``), ``all`` = every frame given."""

    def __post_init__(self) -> None:
        self.conv_channels = conv_channels_tuple(self.conv_channels, "ModelConfig.conv_channels")
        if not self.obs_spec:
            raise ValueError("ModelConfig.obs_spec is empty: the model needs at least one observation key")
        for key, spec in self.obs_spec.items():
            if spec.get("kind") not in KINDS:
                raise ValueError(f"ModelConfig.obs_spec[{key!r}]: kind must be one of {list(KINDS)}, got {spec!r}")
            try:
                Feature.from_dict(spec)
            except SchemaError as exc:
                raise ValueError(f"ModelConfig.obs_spec[{key!r}]: {exc}") from exc
        check_encoder_name(self.image_encoder, "ModelConfig.image_encoder")
        if self.obs_set is None:
            self.obs_set = observations.infer_obs_set(self.obs_spec)
        observations.check_obs_set(self.obs_set, "ModelConfig.obs_set")
        observations.check_spec_matches(self.obs_spec, self.obs_set, "ModelConfig.obs_spec")
        if self.text_encoder not in TEXT_DIMS:
            raise ValueError(f"ModelConfig.text_encoder: unknown {self.text_encoder!r}; choose {sorted(TEXT_DIMS)}")
        if self.context not in ("window", "all"):
            raise ValueError(f"ModelConfig.context must be 'window' or 'all', got {self.context!r}")
        if self.window < 1 or self.stride < 1:
            raise ValueError(f"ModelConfig: window and stride must be >= 1, got {self.window}, {self.stride}")

    def protocol(self) -> dict[str, Any]:
        """What a checkpoint must agree on to be used for given data."""
        return {"window": self.window, "stride": self.stride, "text_encoder": self.text_encoder,
                "obs_set": self.obs_set,
                "obs_spec": {k: {**v, "shape": list(v["shape"])} for k, v in self.obs_spec.items()}}

    @property
    def schema(self) -> ObservationSchema:
        """The declared features of the keys the model reads."""
        return ObservationSchema.from_spec(self.obs_spec, "ModelConfig.obs_spec")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["conv_channels"] = list(self.conv_channels)
        return d


@register_encoder("conv")
class ConvEncoder(nn.Module):
    """Stride-2 conv stack with GroupNorm, then a linear map of the pooled 4x4 grid to ``d_model``.

    Built from a key's declared feature (:func:`evta.models.encoders.make_encoder`): its channels are the
    input channels, its ``scale`` takes the stored values to ``[0, 1]`` (then centred on 0)."""

    def __init__(self, feature: Feature | Sequence[int], config: ModelConfig | int, *, in_channels: int = 3,
                 scale: float = 255.0):
        super().__init__()
        if isinstance(feature, Feature):  # the registry's call: the declared feature and the model config
            channels, d_model = config.conv_channels, config.d_model
            in_channels, scale = feature.channels, float(feature.scale)
        else:  # ConvEncoder(channels, d_model): an RGB encoder of that size
            channels, d_model = feature, int(config)
        self.scale = scale
        layers: list[nn.Module] = []
        cin = in_channels
        for cout in channels:
            layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(8 if cout % 8 == 0 else 1, cout),
                       nn.SiLU()]
            cin = cout
        self.conv = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(4)
        self.proj = nn.Linear(cin * 16, d_model)

    micro_batch: int = 64
    """Images per convolution call. Every image is encoded on its own (GroupNorm is per image), so splitting
    a batch changes no result; on CPU it made a training step 1.18x (TD) and 1.32x (MC) faster than one call
    over its ~350 images (``bench/bench_td_vs_mc.py``, the ``one encoder call`` rows). 0: one call."""

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # [N, H, W, C] as stored -> [N, d]
        if self.micro_batch and images.shape[0] > self.micro_batch:
            return torch.cat([self._encode(part) for part in images.split(self.micro_batch)])
        return self._encode(images)

    def _encode(self, images: torch.Tensor) -> torch.Tensor:
        # NHWC uint8 permuted to NCHW is channels-last in memory, the layout oneDNN's convolutions run fastest in
        x = images.permute(0, 3, 1, 2).float().div_(self.scale).sub_(0.5)
        h = self.conv(x)
        if h.shape[-2:] != (4, 4):  # 64x64 through 4 stride-2 layers is already 4x4: pooling would be the identity
            h = self.pool(h)
        return self.proj(h.flatten(1))


class RewardModel(SuccessModel):
    """Small conv/MLP + temporal transformer success-probability model (the embedded default)."""

    reward_row_only: bool = True
    """Compute the last transformer layer at the ``[REWARD]`` row only (the same output, less work)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self._task_embeddings: dict[str, torch.Tensor] = {}
        self.config = config
        self.window, self.stride = config.window, config.stride
        d = config.d_model
        schema = config.schema
        self.image_keys = schema.keys_of(*PIXEL_KINDS)  # every camera key, RGB or depth
        self.vector_keys = schema.keys_of("vector")
        # Keys declared alike share one encoder; the first format's is ``conv`` (the name checkpoints use).
        formats: dict[Feature, list[str]] = {}
        for key in self.image_keys:
            formats.setdefault(schema[key], []).append(key)
        self.encoder_groups = list(formats.values())
        features = list(formats)
        self.conv = make_encoder(config.image_encoder, features[0], config) if features else None
        self.more_encoders = nn.ModuleList([make_encoder(config.image_encoder, f, config)
                                            for f in features[1:]]) if len(features) > 1 else None
        self.camera_embedding = nn.Parameter(torch.zeros(max(1, len(self.image_keys)), d))
        self.vector_mlps = nn.ModuleDict({
            k: nn.Sequential(nn.Linear(int(config.obs_spec[k]["shape"][0]), d), nn.SiLU(), nn.Linear(d, d))
            for k in self.vector_keys})
        for k in self.vector_keys:  # input standardisation, fitted on training data (see fit_normalizer)
            dim = int(config.obs_spec[k]["shape"][0])
            self.register_buffer(f"mean_{k}", torch.zeros(dim))
            self.register_buffer(f"std_{k}", torch.ones(dim))
        self.text_proj = nn.Linear(TEXT_DIMS[config.text_encoder], d)
        self.frame_position = nn.Parameter(torch.zeros(config.window + 1, d))  # index 0 = newest frame
        self.reward_query = nn.Parameter(torch.zeros(d))
        nn.init.normal_(self.frame_position, std=0.02)
        nn.init.normal_(self.camera_embedding, std=0.02)
        nn.init.normal_(self.reward_query, std=0.02)
        layer = nn.TransformerEncoderLayer(d, config.n_heads, 4 * d, config.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.temporal = nn.TransformerEncoder(layer, config.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.head = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, 1))

    # ---------------------------------------------------------------- construction
    @classmethod
    def for_episodes(cls, episodes: Iterable[Episode], obs_set: str = observations.DEFAULT_OBS_SET,
                     **overrides: Any) -> RewardModel:
        """Build a model for the keys ``obs_set`` reads from the first episode (the others may carry more)."""
        first = next(iter(episodes))
        spec = overrides.pop("obs_spec", None) or observations.select_spec(first.spec(), obs_set, first._where())
        return cls(ModelConfig(obs_spec=spec, obs_set=obs_set, **overrides))

    @property
    def image_encoders(self) -> list[nn.Module]:
        """One encoder per group of :attr:`encoder_groups` (the first is :attr:`conv`)."""
        return ([self.conv] if self.conv is not None else []) + list(self.more_encoders or [])

    @property
    def observation_keys(self) -> list[str]:
        return self.image_keys + self.vector_keys

    def observation_schema(self) -> ObservationSchema:
        return self.config.schema

    @property
    def frame_tokens(self) -> int:
        return len(self.image_keys) + len(self.vector_keys)

    @torch.no_grad()
    def fit_normalizer(self, key: str, mean: np.ndarray, std: np.ndarray) -> None:
        getattr(self, f"mean_{key}").copy_(torch.as_tensor(mean, dtype=torch.float32))
        getattr(self, f"std_{key}").copy_(torch.as_tensor(np.maximum(std, 1e-6), dtype=torch.float32))

    # ---------------------------------------------------------------- the contract
    def encode_frames(self, frames: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens = []
        if self.image_keys:
            by_key: dict[str, torch.Tensor] = {}
            for encoder, keys in zip(self.image_encoders, self.encoder_groups):
                n = frames[keys[0]].shape[0]
                stacked = torch.cat([frames[k] for k in keys])  # one encoder pass for the cameras of a format
                feats = encoder(stacked).view(len(keys), n, -1)
                by_key.update({k: feats[i] for i, k in enumerate(keys)})
            tokens += [by_key[k] + self.camera_embedding[i] for i, k in enumerate(self.image_keys)]
        for k in self.vector_keys:
            x = (frames[k].float() - getattr(self, f"mean_{k}")) / getattr(self, f"std_{k}")
            tokens.append(self.vector_mlps[k](x))
        return torch.stack(tokens, dim=1)  # [N, F, d]

    def task_tokens(self, tasks: Sequence[str]) -> torch.Tensor:
        """``[B, d]`` task tokens: the frozen embedding of each distinct task is looked up once per model (kept
        on the device) and projected once per call, then gathered for the ``B`` windows."""
        order: dict[str, int] = {}
        index = [order.setdefault(t, len(order)) for t in tasks]
        cache = self._task_embeddings
        missing = [t for t in order if t not in cache]
        if missing:
            for t, e in zip(missing, embed_texts(missing, self.config.text_encoder)):
                cache[t] = torch.from_numpy(e).to(self.device)
        projected = self.text_proj(torch.stack([cache[t] for t in order]))
        if len(order) == 1:
            return projected.expand(len(index), -1)
        return projected[torch.as_tensor(index, device=projected.device)]

    def _apply(self, fn, recurse: bool = True):  # .to(device) / .half() etc.: drop the cached embeddings
        self._task_embeddings = {}
        return super()._apply(fn, recurse)

    def _temporal_reward_row(self, seq: torch.Tensor, pad: torch.Tensor) -> torch.Tensor:
        """The temporal core's hidden state at the ``[REWARD]`` query (the last token), ``[B, d]``.

        Every layer but the last runs on the whole sequence; the last one is needed only at the query row, so
        its attention takes that row as the only query (keys and values: every token) and its feed-forward
        block runs on that row alone. The same numbers as the full stack's last row, for less work."""
        layers = self.temporal.layers
        if not self.reward_row_only:
            return self.temporal(seq, src_key_padding_mask=pad)[:, -1]
        for layer in layers[:-1]:
            seq = layer(seq, src_key_padding_mask=pad)
        last = layers[-1]
        if last.norm_first:
            kv = last.norm1(seq)
            attn = last.self_attn(kv[:, -1:], kv, kv, key_padding_mask=pad, need_weights=False)[0]
            row = seq[:, -1:] + last.dropout1(attn)
            row = row + last._ff_block(last.norm2(row))
        else:
            attn = last.self_attn(seq[:, -1:], seq, seq, key_padding_mask=pad, need_weights=False)[0]
            row = last.norm1(seq[:, -1:] + last.dropout1(attn))
            row = last.norm2(row + last._ff_block(row))
        return row[:, 0]

    def score_features(self, tasks: Sequence[str], features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.config.context == "window" and features.shape[1] > self.window:
            # A small transformer trained on w-frame windows reads a (w+1)-frame x_t⁺ with a small
            # systematic shift, which undiscounted bootstrapping accumulates along the trajectory
            # (docs/DESIGN-NOTES.md, measured on the random walk). Reading the newest w frames avoids it.
            features, mask = features[:, -self.window:], mask[:, -self.window:]
        b, length, f, d = features.shape
        # Positions count back from the newest frame, so x_t⁺ (x_t plus o_{t+s}) reads as the window ending
        # at t+s with one extra, older frame: the online network never sees w+1 frames, only the target does.
        x = features + self.frame_position[:length].flip(0)[None, :, None, :]
        x = x.reshape(b, length * f, d)
        text = self.task_tokens(tasks)[:, None, :]
        query = self.reward_query.expand(b, 1, d)
        seq = torch.cat([text, x, query], dim=1)
        frame_pad = (~mask.bool())[:, :, None].expand(b, length, f).reshape(b, length * f)
        keep = torch.zeros(b, 1, dtype=torch.bool, device=features.device)
        pad = torch.cat([keep, frame_pad, keep], dim=1)
        h = self._temporal_reward_row(seq, pad)
        return torch.sigmoid(self.head(self.norm(h)).squeeze(-1))

    def check_episode(self, episode: Episode) -> None:
        spec = episode.spec()  # keys the model does not read are ignored
        for key in self.observation_keys:
            if key not in spec:
                raise observations.missing_key_error(episode._where(), key, spec, self.config.obs_set)
            want = list(self.config.obs_spec[key]["shape"])
            if spec[key]["shape"] != want:
                raise ValueError(f"{episode._where()}: field 'observations[{key!r}]': shape {spec[key]['shape']} "
                                 f"but the model was trained on {want}")
            if episode.schema[key] != self.config.schema[key]:
                raise ValueError(f"{episode._where()}: field 'observations[{key!r}]': declared "
                                 f"{episode.schema[key].to_dict()} but the model was trained on "
                                 f"{self.config.schema[key].to_dict()}")

    # ---------------------------------------------------------------- save / load
    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """``model.safetensors`` (weights, with the config in its metadata) + a readable ``config.json``.

        Each file is replaced atomically and the weights file alone is authoritative, so a save killed at
        any moment leaves the previous checkpoint loadable.
        """
        from safetensors.torch import save

        from evta.data.store import write_atomic

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        header = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "class": type(self).__name__,
                  "config": self.config.to_dict()}
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        write_atomic(directory / WEIGHTS_NAME, save(tensors, metadata={"evta": json.dumps(header)}))
        write_json(directory / CONFIG_NAME, header, indent=2)
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, expect: dict[str, Any] | None = None,
                        map_location: str = "cpu") -> RewardModel:
        """Load a checkpoint. ``expect`` (e.g. ``{"window": 5, "stride": 2, "obs_set": "cameras+proprio"}``) must
        match its protocol. A checkpoint without a recorded ``obs_set`` gets the one its ``obs_spec`` implies
        (:class:`ModelConfig`): one that read ``state`` loads as ``privileged``."""
        path = Path(directory) / WEIGHTS_NAME
        header, tensors = read_checkpoint(path)
        try:
            config = ModelConfig(**header["config"])
        except (TypeError, ValueError, KeyError) as exc:  # a header from another evta version, or edited
            raise CheckpointError(f"{path}: invalid model config in the checkpoint header: {exc}") from exc
        if expect:
            check_protocol(config.protocol(), expect, Path(directory))
        model = cls(config)
        try:
            missing, unexpected = model.load_state_dict(tensors, strict=False)
        except RuntimeError as exc:  # shape mismatches; torch's message spans many lines
            first = next((line.strip() for line in str(exc).splitlines() if "size mismatch" in line), str(exc))
            raise CheckpointError(f"{path}: weights do not match the config ({first})") from exc
        if missing or unexpected:
            raise CheckpointError(f"{path}: weights do not match the config (missing {missing[:3]}, "
                                  f"unexpected {unexpected[:3]})")
        return model.to(map_location)


def read_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    return read_safetensors_checkpoint(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
