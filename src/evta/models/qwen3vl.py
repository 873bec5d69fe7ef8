"""The paper-scale backbone: Qwen3-VL + LoRA + a learned ``[REWARD]`` token (``pip install evta[vlm]``).

``x_t = [I, ℓ, o_{t-(w-1)s} … o_t, [REWARD]]`` is laid out in Qwen's chat format::

    <|im_start|>system\\n{I}<|im_end|>\\n<|im_start|>user\\nTask: {ℓ}\\nObservations:
    <|vision_start|><|image_pad|>…<|vision_end|>   (third-person image of the oldest valid frame)
    <|vision_start|><|image_pad|>…<|vision_end|>   (its wrist image), … up to o_t
    <|im_end|>\\n<|im_start|>assistant\\n[REWARD]

Padded frames (before the episode starts) are left out of the sequence. The last hidden state at
``[REWARD]`` feeds a linear head and a sigmoid: ``p̂ = σ(g_φ(h))``.

**Per-frame cache.** The vision tower is frozen (LoRA only adapts the language model's attention and
MLP projections), so :meth:`Qwen3VLRewardModel.encode_frames` runs it once per frame and returns, per
frame, the merged visual tokens of every camera with the deepstack features concatenated along the
feature axis: ``[N, F, d]`` with ``F = cameras · tokens_per_image`` and ``d = D·(1 + n_deepstack)``.
:meth:`score_features` scatters those rows into the placeholder positions of the language model's
input embeddings, adds the deepstack features after the first decoder layers and computes the 3-D
M-RoPE positions from the token layout — what ``Qwen3VLModel.forward`` does with pixels, minus the
vision tower (a test checks both give the same ``p̂``).

**EMA target without a second base model.** θ⁻ is a second LoRA adapter ("target") plus separate
copies of the ``[REWARD]`` embedding and head; the target pass switches the active adapter.

**Checkpoints** hold only the LoRA weights, the ``[REWARD]`` embedding and the head (safetensors) and a
JSON header naming the base model and recording the protocol; loading checks both.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from evta.data.episode import Episode
from evta.data.schema import IMAGE
from evta.models.base import CheckpointError, SuccessModel, check_protocol, read_safetensors_checkpoint
from evta.results import write_json

PAPER_PROMPT = (
    "You are a reward model for robotic manipulation. Given the task instruction and the ordered history of "
    "observations, predict the probability of successful task completion. Return a scalar reward in [0,1], "
    "where 1 indicates a high probability of success and 0 indicates a high probability of failure. The "
    "multimodal inputs are provided in the following order: task prompt, history observation images, reward "
    "token.")
"""The instruction prompt of the paper's appendix B."""

RELEASE_PROMPT = PAPER_PROMPT.replace("[0,1]", "[0, 1]")
"""The same instruction as the authors' released code words it (``[0, 1]`` with a space)."""

REWARD_TOKEN = "[REWARD]"
RELEASE_REWARD_TOKEN = "<|reward_token|>"
"""The reward token's name in the authors' released code."""
PROMPT_STYLES = ("evta", "release")
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
CHECKPOINT_FORMAT = "evta-qwen3vl-reward"
CHECKPOINT_VERSION = 1
TEMPLATE_VERSION = 1
WEIGHTS_NAME = "adapter.safetensors"
CONFIG_NAME = "config.json"
ONLINE, TARGET = "online", "target"


def require_vlm() -> None:
    """Raise a clear error when the optional VLM dependencies are missing."""
    missing = []
    for module in ("transformers", "peft", "tokenizers"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        raise ImportError(f"the qwen3-vl backbone needs {', '.join(missing)}: pip install 'evta[vlm]'")


@dataclasses.dataclass
class Qwen3VLRewardConfig:
    base_model: str = "Qwen/Qwen3-VL-4B-Instruct"
    """Hugging Face id or local directory of the base Qwen3-VL checkpoint."""
    cameras: tuple[str, ...] = ("corner", "gripperPOV")
    """Image observation keys in prompt order: the third-person camera, then the wrist camera."""
    obs_set: str = "cameras"
    """The observation set (:mod:`evta.data.observations`): the VLM reads camera images only, so ``cameras``
    is the one value; recorded in the protocol (a checkpoint written before it was recorded loads as
    ``cameras``). Other keys of an episode are ignored."""
    window: int = 5
    stride: int = 2
    image_size: tuple[int, int] = (256, 256)
    """(H, W) every image is resized to; multiples of 32 (patch 16 × merge 2)."""
    prompt: str | None = None
    """The instruction ``I``; default: the paper's appendix-B prompt in the wording of ``prompt_style``."""
    prompt_style: str = "evta"
    """How a window becomes the model's input. ``evta``: system message = the prompt, user = ``Task: … /
    Observations:`` and the valid frames' images (padding left out), assistant = ``[REWARD]``; images resized
    to ``image_size``; ``[REWARD]``'s embedding starts as the mean of all rows. ``release``: as the authors'
    released code builds it (needed to score their checkpoints): one user message holding the prompt,
    ``Task prompt: …``, every frame of the window (padding as black images) and ``<|reward_token|>``, then the
    generation prompt; images at their own size through the processor's defaults (``image_size`` is then
    only the size ``evta rl`` renders at); the token's embedding starts as a copy of its own row. See
    docs/VLM.md."""
    lora_rank: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.05
    lora_targets: tuple[str, ...] = LORA_TARGETS
    local_files_only: bool = False
    dtype: str = "auto"
    """``auto`` (bfloat16 on CUDA, float32 on CPU), ``bfloat16``, ``float16`` or ``float32``."""
    attn_implementation: str = "sdpa"
    gradient_checkpointing: bool = False
    score_batch_size: int = 16
    """Windows per language-model pass when scoring (memory, not results)."""
    backbone: str = "qwen3-vl"

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.lora_targets = tuple(self.lora_targets)
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))
        if self.prompt_style not in PROMPT_STYLES:
            raise ValueError(f"Qwen3VLRewardConfig.prompt_style: unknown {self.prompt_style!r} "
                             f"(one of {list(PROMPT_STYLES)})")
        if self.prompt is None:
            self.prompt = RELEASE_PROMPT if self.prompt_style == "release" else PAPER_PROMPT
        if not self.cameras:
            raise ValueError("Qwen3VLRewardConfig.cameras is empty: the VLM reads at least one camera")
        if self.obs_set != "cameras":
            raise ValueError(f"Qwen3VLRewardConfig.obs_set: the qwen3-vl backbone reads camera images only, so its "
                             f"observation set is 'cameras', not {self.obs_set!r} (the small backbone reads the others)")
        if any(s % 32 for s in self.image_size):
            raise ValueError(f"Qwen3VLRewardConfig.image_size {self.image_size}: both sides must be multiples "
                             "of 32 (patch 16 x merge 2)")
        if self.window < 1 or self.stride < 1:
            raise ValueError(f"Qwen3VLRewardConfig: window and stride must be >= 1, got {self.window}, "
                             f"{self.stride}")
        if self.dtype not in ("auto", "bfloat16", "float16", "float32"):
            raise ValueError(f"Qwen3VLRewardConfig.dtype: unknown {self.dtype!r}")

    @property
    def reward_token(self) -> str:
        return RELEASE_REWARD_TOKEN if self.prompt_style == "release" else REWARD_TOKEN

    def protocol(self) -> dict[str, Any]:
        """What a checkpoint must agree on to be used for given data."""
        out = {"window": self.window, "stride": self.stride, "prompt": self.prompt, "cameras": list(self.cameras),
               "obs_set": self.obs_set, "image_size": list(self.image_size), "template_version": TEMPLATE_VERSION,
               "reward_token": self.reward_token}
        if self.prompt_style != "evta":  # recorded only when not the default, so older checkpoints still match
            out["prompt_style"] = self.prompt_style
        return out

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["cameras"], d["lora_targets"], d["image_size"] = list(self.cameras), list(self.lora_targets), \
            list(self.image_size)
        return d


def resolve_dtype(name: str, device: torch.device | str | None = None) -> torch.dtype:
    if name == "auto":
        on_cuda = (torch.device(device).type == "cuda") if device is not None else torch.cuda.is_available()
        return torch.bfloat16 if on_cuda else torch.float32
    return getattr(torch, name)


def load_base_vlm(name_or_path: str, *, local_files_only: bool = False, dtype: torch.dtype = torch.float32,
                  attn_implementation: str = "sdpa") -> tuple[Any, Any]:
    """``(Qwen3VLForConditionalGeneration, processor)`` from a hub id or a local directory."""
    require_vlm()
    from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    from evta.models.tiny_qwen import image_only_processor

    try:
        tokenizer = AutoTokenizer.from_pretrained(name_or_path, local_files_only=local_files_only)
        image_processor = Qwen2VLImageProcessorPil.from_pretrained(name_or_path, local_files_only=local_files_only)
        model = Qwen3VLForConditionalGeneration.from_pretrained(
            name_or_path, dtype=dtype, local_files_only=local_files_only, attn_implementation=attn_implementation,
            use_safetensors=True)  # never fall back to unpickling a pytorch_model.bin
    except OSError as exc:
        raise FileNotFoundError(f"base model {name_or_path!r}: cannot load a Qwen3-VL checkpoint "
                                f"(local_files_only={local_files_only}): {exc}") from exc
    return model.eval(), image_only_processor(image_processor, tokenizer)


def resize_images(images: Sequence[np.ndarray], size: tuple[int, int]) -> list[np.ndarray]:
    """Bicubic resize (PIL, as Qwen's processor does) of ``[H, W, 3]`` uint8 images to ``size = (H, W)``."""
    from PIL import Image

    h, w = size
    out = []
    for img in images:
        img = np.asarray(img)
        if img.shape[:2] != (h, w):
            img = np.asarray(Image.fromarray(img).resize((w, h), Image.BICUBIC))
        out.append(img)
    return out


def base_fingerprint(model: Any, tokenizer: Any) -> dict[str, Any]:
    """Identity of a base model: an architecture hash plus weight checksums (robust to dtype casts)."""
    cfg = model.config.to_dict()
    drop = {"_name_or_path", "torch_dtype", "dtype", "transformers_version", "architectures", "use_cache",
            "_attn_implementation_autoset", "_attn_implementation", "output_attentions", "output_hidden_states"}

    def clean(d: Any) -> Any:
        if isinstance(d, dict):
            return {k: clean(v) for k, v in sorted(d.items()) if k not in drop}
        return d

    arch = hashlib.sha256(json.dumps(clean(cfg), sort_keys=True, default=str).encode()).hexdigest()[:16]
    embed = model.get_input_embeddings().weight
    q_proj = model.model.language_model.layers[0].self_attn.q_proj
    q_weight = getattr(q_proj, "base_layer", q_proj).weight
    with torch.no_grad():
        checks = [float(embed[:256].detach().double().abs().sum()), float(q_weight.detach().double().abs().sum())]
    return {"architecture": arch, "weights_abs_sum": checks, "tokenizer_size": len(tokenizer)}


def _fingerprint_mismatch(have: dict[str, Any], want: dict[str, Any]) -> str | None:
    if have["architecture"] != want["architecture"]:
        return "architecture (config) differs"
    if have["tokenizer_size"] != want["tokenizer_size"]:
        return f"tokenizer size {have['tokenizer_size']} != {want['tokenizer_size']}"
    for a, b in zip(have["weights_abs_sum"], want["weights_abs_sum"]):
        if abs(a - b) > 1e-3 * max(abs(a), abs(b), 1e-12):
            return f"weight checksums differ ({have['weights_abs_sum']} vs {want['weights_abs_sum']})"
    return None


class Qwen3VLRewardModel(SuccessModel):
    """``p̂(success | prompt, task, last w frames)`` from Qwen3-VL with LoRA and a ``[REWARD]`` token."""

    all_trainable_weights_used = True
    """Every trainable weight (LoRA, the head) gets a gradient from every step (tested): DDP needs no
    unused-parameter search."""
    frame_features_shared_with_target = True
    """The vision tower is frozen and serves both adapters: a TD step encodes x_t's and x_t⁺'s frames once."""

    def __init__(self, config: Qwen3VLRewardConfig, base: Any | None = None, processor: Any | None = None,
                 device: str | torch.device | None = None):
        super().__init__()
        require_vlm()
        from peft import LoraConfig, get_peft_model

        self.config = config
        self.window, self.stride = config.window, config.stride
        dtype = resolve_dtype(config.dtype, device)
        if base is None or processor is None:
            base, processor = load_base_vlm(config.base_model, local_files_only=config.local_files_only,
                                            dtype=dtype, attn_implementation=config.attn_implementation)
        self.processor = processor
        self.tokenizer = processor.tokenizer
        self.image_processor = processor.image_processor
        self.release_style = config.prompt_style == "release"
        self.reward_token = config.reward_token
        if self.reward_token not in self.tokenizer.get_vocab():
            self.tokenizer.add_special_tokens({"additional_special_tokens": [self.reward_token]})
        self.reward_token_id = int(self.tokenizer.convert_tokens_to_ids(self.reward_token))
        resized = self.reward_token_id >= base.get_input_embeddings().weight.shape[0]
        if resized:
            base.resize_token_embeddings(len(self.tokenizer), mean_resizing=False)
        self.base_fingerprint = base_fingerprint(base, self.tokenizer)
        for p in base.parameters():
            p.requires_grad_(False)

        lora = LoraConfig(r=config.lora_rank, lora_alpha=config.lora_alpha, lora_dropout=config.lora_dropout,
                          target_modules=r".*language_model\.layers\.\d+\.(self_attn|mlp)\.(" +
                          "|".join(config.lora_targets) + r")$", bias="none")
        self.lora_config = lora
        self.peft = get_peft_model(base, lora, adapter_name=ONLINE)
        self.peft.add_adapter(TARGET, lora)
        self.peft.set_adapter(ONLINE)  # online adapter trainable, target adapter frozen
        self.qwen = self.peft.base_model.model  # Qwen3VLForConditionalGeneration with LoRA layers injected
        if config.gradient_checkpointing:
            self.enable_gradient_checkpointing()

        hidden = base.config.text_config.hidden_size
        with torch.no_grad():
            rows = base.get_input_embeddings().weight
            if not self.release_style:
                init = rows.float().mean(0)
            elif not resized:  # the released code starts from the token's own row
                init = rows[self.reward_token_id].float()
            else:  # a new row: the mean that the released code's mean-resizing draws it around
                init = rows[:self.reward_token_id].float().mean(0)
        self.reward_embedding = nn.Parameter(init.clone())
        self.head = nn.Linear(hidden, 1)
        self.register_buffer("target_reward_embedding", init.clone())
        self.register_buffer("target_head_weight", self.head.weight.detach().clone())
        self.register_buffer("target_head_bias", self.head.bias.detach().clone())
        self._online_target_pairs = self._adapter_pairs()
        self.sync_target()
        self._use_target = False
        self.qwen.get_input_embeddings().register_forward_hook(self._inject_reward_embedding)

        vision = base.config.vision_config
        self.merge = vision.spatial_merge_size
        h, w = config.image_size
        self.grid = (1, h // vision.patch_size, w // vision.patch_size)
        self.tokens_per_image = self.grid[1] * self.grid[2] // (self.merge ** 2)
        self.hidden_size = hidden
        self.num_deepstack = len(vision.deepstack_visual_indexes)
        self.image_token_id = base.config.image_token_id
        ids = self.tokenizer.convert_tokens_to_ids
        self._vision_start, self._vision_end = ids("<|vision_start|>"), ids("<|vision_end|>")
        self._suffix = self._tokenize(self._suffix_text())
        # The reward token's position counted from the end (left padding puts every row's there).
        self._reward_from_end = len(self._suffix) - self._suffix.index(self.reward_token_id)
        self._prefix_cache: dict[str, list[int]] = {}
        self._black_cache: dict[tuple, torch.Tensor] = {}
        if device is not None:
            self.to(device)

    def enable_gradient_checkpointing(self) -> None:
        """Recompute decoder activations in backward (non-reentrant: works with frozen inputs and LoRA)."""
        kwargs = {"use_reentrant": False}
        if hasattr(self.qwen, "activation_checkpointing_enable"):
            self.qwen.activation_checkpointing_enable(activation_checkpointing_kwargs=kwargs)
        else:  # transformers < 5.x: the older name
            self.qwen.gradient_checkpointing_enable(gradient_checkpointing_kwargs=kwargs)

    # ---------------------------------------------------------------- construction helpers
    @classmethod
    def for_episodes(cls, episodes: Sequence[Episode], **overrides: Any) -> Qwen3VLRewardModel:
        """Build a model for the cameras of the given episodes (wrist-like names go second)."""
        if "cameras" not in overrides:
            keys = list(episodes[0].image_keys)  # RGB cameras only: the processor reads no depth
            wrist = ("wrist", "gripper", "hand", "eye")
            overrides["cameras"] = tuple(sorted(keys, key=lambda k: (any(m in k.lower() for m in wrist), k)))
        device = overrides.pop("device", None)
        return cls(Qwen3VLRewardConfig(**overrides), device=device)

    def _tokenize(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def _prefix(self, task: str) -> list[int]:
        if task not in self._prefix_cache:
            self._prefix_cache[task] = self._tokenize(self.prompt_prefix(task))
        return self._prefix_cache[task]

    def prompt_prefix(self, task: str) -> str:
        """The text before the first image."""
        if self.release_style:  # one user message: the prompt and "Task prompt: …" as adjacent text parts
            return f"<|im_start|>user\n{self.config.prompt}Task prompt: {task}"
        return (f"<|im_start|>system\n{self.config.prompt}<|im_end|>\n<|im_start|>user\nTask: {task}\n"
                "Observations:")

    def _suffix_text(self) -> str:
        """The text after the last image."""
        if self.release_style:  # the token ends the user turn; the generation prompt follows it
            return f"{self.reward_token}<|im_end|>\n<|im_start|>assistant\n"
        return f"<|im_end|>\n<|im_start|>assistant\n{self.reward_token}"

    def prompt_text(self, task: str, num_frames: int) -> str:
        """The window's text with one ``<|image_pad|>`` per image (the processor expands them); ``num_frames``
        counts the frames in the sequence (all ``w`` in the release style, the valid ones otherwise)."""
        image = "<|vision_start|><|image_pad|><|vision_end|>"
        return self.prompt_prefix(task) + image * (num_frames * len(self.config.cameras)) + self._suffix_text()

    def _adapter_pairs(self) -> list[tuple[nn.Parameter, nn.Parameter]]:
        params = dict(self.peft.named_parameters())
        pairs = []
        for name, p in params.items():
            if f".{ONLINE}." in name:
                pairs.append((p, params[name.replace(f".{ONLINE}.", f".{TARGET}.")]))
        if not pairs:
            raise RuntimeError("LoRA matched no module of the base model: check lora_targets")
        return pairs

    @property
    def observation_keys(self) -> list[str]:
        return list(self.config.cameras)

    @property
    def device(self) -> torch.device:
        return self.reward_embedding.device

    def _inject_reward_embedding(self, module: nn.Module, args: tuple, output: torch.Tensor) -> torch.Tensor:
        ids = args[0]
        vector = self.target_reward_embedding if self._use_target else self.reward_embedding
        is_reward = (ids == self.reward_token_id)[..., None]
        return torch.where(is_reward, vector.to(output.dtype), output)

    @contextlib.contextmanager
    def use_adapter(self, name: str) -> Iterator[None]:
        """Run the language model with the ``online`` or ``target`` LoRA adapter (no requires_grad change)."""
        from peft.tuners.tuners_utils import BaseTunerLayer

        layers = [m for m in self.peft.modules() if isinstance(m, BaseTunerLayer)]
        saved = [m._active_adapter for m in layers]
        was_target = self._use_target
        for m in layers:
            m._active_adapter = [name]
        self._use_target = name == TARGET
        try:
            yield
        finally:
            for m, s in zip(layers, saved):
                m._active_adapter = s
            self._use_target = was_target

    # ---------------------------------------------------------------- images
    def preprocess_images(self, images: Sequence[np.ndarray]) -> dict[str, torch.Tensor]:
        """Resize to ``image_size`` and run Qwen's image processor: ``pixel_values``, ``image_grid_thw``."""
        return self.image_processor(images=self._resized(images), return_tensors="pt", **self._size_kwargs())

    def _size_kwargs(self) -> dict[str, Any]:
        if self.release_style:  # the processor's own sizing (min/max pixels of preprocessor_config.json)
            return {}
        pixels = self.config.image_size[0] * self.config.image_size[1]
        return {"size": {"shortest_edge": pixels, "longest_edge": pixels}}

    def _resized(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        if self.release_style:  # images go to the processor at their own size
            return [np.asarray(img) for img in images]
        return resize_images(images, self.config.image_size)

    # ---------------------------------------------------------------- the contract
    def encode_frames(self, frames: dict[str, torch.Tensor]) -> torch.Tensor:
        """Vision tower once per frame: ``[N, C·tokens, D·(1+deepstack)]`` (no gradient: it is frozen)."""
        return self.encode_prepared(self.prepare_frames(frames))

    def prepare_frames(self, frames: dict[str, torch.Tensor | np.ndarray]) -> dict[str, Any]:
        """The CPU half of :meth:`encode_frames` (resize + Qwen's image processor), which the training loop
        runs for the next batch in a background thread: ``pixel_values``, ``image_grid_thw`` and ``frames``."""
        cams = self.config.cameras
        arrays = {k: frames[k].detach().cpu().numpy() if isinstance(frames[k], torch.Tensor) else np.asarray(frames[k])
                  for k in cams}
        n = arrays[cams[0]].shape[0]
        images = [arrays[k][i] for i in range(n) for k in cams]  # frame-major, cameras in prompt order
        return {**self.preprocess_images(images), "frames": n}

    def encode_prepared(self, inputs: dict[str, Any]) -> torch.Tensor:
        """The vision tower on :meth:`prepare_frames`' output."""
        visual = self.qwen.model.visual
        with torch.no_grad():
            out = visual(inputs["pixel_values"].to(self.device, visual.dtype),
                         grid_thw=inputs["image_grid_thw"].to(self.device), return_dict=True)
        feats = torch.cat([out.pooler_output, *out.deepstack_features], dim=-1)
        if not self.release_style:
            return feats.view(inputs["frames"], len(self.config.cameras) * self.tokens_per_image, -1)
        # Native sizes: each camera's token count follows its image size. Row 0 of every frame records the
        # cameras' (height, width) in patches, so that windows gathered from these features can be laid out.
        n, cams = inputs["frames"], len(self.config.cameras)
        grids = inputs["image_grid_thw"].view(n, cams, 3)
        if not bool((grids == grids[:1]).all()):
            raise ValueError(f"camera images of one batch differ in size ({sorted({tuple(g) for g in grids.tolist()})}"
                             " patch grids); each camera's frames must share one size")
        header = feats.new_zeros(n, 1, feats.shape[-1])
        header[:, 0, :2 * cams] = grids[0, :, 1:].flatten().to(feats.dtype)
        return torch.cat([header, feats.view(n, -1, feats.shape[-1])], dim=1)

    def _grids_from_header(self, header: torch.Tensor) -> list[tuple[int, int]]:
        cams = len(self.config.cameras)
        values = [int(round(float(v))) for v in header[:2 * cams].tolist()]
        grids = [(values[2 * c], values[2 * c + 1]) for c in range(cams)]
        if any(h <= 0 or w <= 0 for h, w in grids):
            raise ValueError("score_features: the release-style features carry no patch grid in row 0 (features "
                             "from encode_frames of a release-style model are needed)")
        return grids

    def _black_frame(self, grids: list[tuple[int, int]], dtype: torch.dtype) -> torch.Tensor:
        """Visual rows of a frame of black images (the release's left padding) at the given patch grids."""
        key = (tuple(grids), dtype, str(self.device))
        if key not in self._black_cache:
            patch = self.qwen.model.visual.config.patch_size
            images = [np.zeros((h * patch, w * patch, 3), np.uint8) for h, w in grids]
            prepared = {**self.image_processor(images=images, return_tensors="pt"), "frames": 1}
            self._black_cache[key] = self.encode_prepared(prepared)[0, 1:].to(dtype)
        return self._black_cache[key]

    def score_features(self, tasks: Sequence[str], features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``p̂ [B]`` from per-frame visual features ``[B, L, F, d]`` (padded frames are left out)."""
        b, length, f, d = features.shape
        dev = self.device
        mask = mask.bool().to(features.device)
        merge2 = self.merge ** 2
        sequences, visual_rows, grid_rows = [], [], []
        for i in range(b):
            valid = torch.nonzero(mask[i]).flatten()
            if self.release_style:  # every frame of the window; padded ones as black images
                grids = self._grids_from_header(features[i, valid[-1], 0])
                frames = [features[i, j, 1:] if bool(mask[i, j]) else self._black_frame(grids, features.dtype)
                          for j in range(length)]
            else:  # the valid frames only
                grids = [self.grid[1:]] * len(self.config.cameras)
                frames = [features[i, j] for j in valid.tolist()]
            frame_ids = []
            for h, w in grids:
                frame_ids += [self._vision_start] + [self.image_token_id] * (h * w // merge2) + [self._vision_end]
            sequences.append(self._prefix(tasks[i]) + frame_ids * len(frames) + self._suffix)
            visual_rows.append(torch.cat(frames).reshape(-1, d) if frames else features.new_zeros(0, d))
            grid_rows += [(1, h, w) for h, w in grids] * len(frames)
        seq_len = max(len(s) for s in sequences)
        pad = self.tokenizer.pad_token_id if self.tokenizer.pad_token_id is not None else 0
        input_ids = torch.full((b, seq_len), pad, dtype=torch.long)
        attention = torch.zeros((b, seq_len), dtype=torch.long)
        for i, s in enumerate(sequences):  # left padding: [REWARD] is the last position of every row
            input_ids[i, seq_len - len(s):] = torch.tensor(s)
            attention[i, seq_len - len(s):] = 1
        input_ids, attention = input_ids.to(dev), attention.to(dev)
        image_mask = input_ids == self.image_token_id
        grid = torch.tensor(grid_rows, dtype=torch.long, device=dev)
        position_ids, _ = self.qwen.model.get_rope_index(input_ids, mm_token_type_ids=image_mask.int(),
                                                         image_grid_thw=grid, attention_mask=attention)
        rows = torch.cat(visual_rows).to(dev)
        embeds = self.qwen.get_input_embeddings()(input_ids)
        embeds = embeds.masked_scatter(image_mask[..., None], rows[:, :self.hidden_size].to(embeds.dtype))
        deepstack = [rows[:, (j + 1) * self.hidden_size:(j + 2) * self.hidden_size]
                     for j in range(self.num_deepstack)]
        out = self.qwen.model.language_model(inputs_embeds=embeds, attention_mask=attention,
                                             position_ids=position_ids, visual_pos_masks=image_mask,
                                             deepstack_visual_embeds=deepstack, use_cache=False)
        return self._head(out.last_hidden_state[:, -self._reward_from_end])

    def _head(self, hidden: torch.Tensor) -> torch.Tensor:
        if self._use_target:
            logit = hidden.float() @ self.target_head_weight.T + self.target_head_bias
        else:
            logit = self.head(hidden.float())
        return torch.sigmoid(logit.squeeze(-1))

    def forward(self, tasks: Sequence[str], features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return self.score_features(tasks, features, mask)

    def score_direct(self, tasks: Sequence[str], windows: Sequence[Sequence[dict[str, np.ndarray]]]) -> torch.Tensor:
        """Reference path: the processor on each window's images and the stock ``Qwen3VLModel.forward``.

        ``windows[i]`` lists the frames of window ``i`` (oldest first), each a ``{camera: image}`` dict or
        ``None`` for a padded frame (left out of the sequence, or a black image of the window's size in the
        release style). Slower than the cached path (the vision tower runs once per window and image); used
        to check it, and convenient for one-off scoring.
        """
        filled = []
        for w in windows:
            real = [frame for frame in w if frame is not None]
            if self.release_style:
                black = {k: np.zeros_like(real[-1][k]) for k in self.config.cameras}
                filled.append([black if frame is None else frame for frame in w])
            else:
                filled.append(real)
        texts = [self.prompt_text(t, len(w)) for t, w in zip(tasks, filled)]
        images = [frame[k] for w in filled for frame in w for k in self.config.cameras]
        inputs = self.processor(text=texts, images=self._resized(images), padding=True, padding_side="left",
                                return_tensors="pt", **self._size_kwargs())
        inputs = {k: v.to(self.device) for k, v in inputs.items()}
        out = self.qwen.model(input_ids=inputs["input_ids"], attention_mask=inputs["attention_mask"],
                              pixel_values=inputs["pixel_values"].to(self.qwen.model.visual.dtype),
                              image_grid_thw=inputs["image_grid_thw"], mm_token_type_ids=inputs["mm_token_type_ids"],
                              use_cache=False)
        return self._head(out.last_hidden_state[:, -self._reward_from_end])

    def score_windows(self, task: str, observations: dict[str, np.ndarray], indices: np.ndarray,
                      batch_size: int = 256) -> torch.Tensor:
        # The LM pass over a window is long (hundreds of tokens): cap the batch for memory.
        return super().score_windows(task, observations, indices, min(batch_size, self.config.score_batch_size))

    def check_episode(self, episode: Episode) -> None:
        for key in self.config.cameras:
            if key not in episode.observations:  # keys the model does not read are ignored
                raise ValueError(f"{episode._where()}: field 'observations': the model reads camera {key!r}, "
                                 f"which the episode lacks (it has {sorted(episode.observations)}; obs_set "
                                 f"{self.config.obs_set!r}, cameras {list(self.config.cameras)})")
            arr, feature = episode.observations[key], episode.schema.get(key)
            if feature is None or feature.kind != IMAGE or feature.channels != 3:
                declared = feature.to_dict() if feature is not None else "no declaration"
                raise ValueError(f"{episode._where()}: field 'observations[{key!r}]': expected uint8 "
                                 f"[T+1, H, W, 3] images, got {arr.dtype} {list(arr.shape)} ({declared})")

    # ---------------------------------------------------------------- EMA target
    @torch.no_grad()
    def sync_target(self) -> None:
        """θ⁻ ← θ (adapter, ``[REWARD]`` embedding and head)."""
        for p, p_t in self._online_target_pairs:
            p_t.copy_(p)
        self.target_reward_embedding.copy_(self.reward_embedding)
        self.target_head_weight.copy_(self.head.weight)
        self.target_head_bias.copy_(self.head.bias)

    def make_target(self) -> Qwen3VLTarget:
        self.sync_target()
        return Qwen3VLTarget(self)

    @torch.no_grad()
    def ema_update(self, target: SuccessModel, alpha: float) -> None:
        """θ⁻ ← α·θ + (1−α)·θ⁻ over the target adapter, ``[REWARD]`` embedding and head."""
        if not isinstance(target, Qwen3VLTarget) or target.online is not self:
            raise TypeError("Qwen3VLRewardModel.ema_update expects the target made by this model's make_target()")
        pairs = [*self._online_target_pairs, (self.reward_embedding, self.target_reward_embedding),
                 (self.head.weight, self.target_head_weight), (self.head.bias, self.target_head_bias)]
        for p, p_t in pairs:
            p_t.mul_(1.0 - alpha).add_(p.detach().to(p_t.dtype), alpha=alpha)

    # ---------------------------------------------------------------- save / load
    def trainable_state(self, adapter: str = ONLINE) -> dict[str, torch.Tensor]:
        """The weights a checkpoint holds for one adapter: LoRA, ``[REWARD]`` embedding, head."""
        from peft import get_peft_model_state_dict

        lora = get_peft_model_state_dict(self.peft, adapter_name=adapter)
        out = {f"lora.{k}": v for k, v in lora.items()}
        if adapter == ONLINE:
            out.update({"reward_embedding": self.reward_embedding, "head.weight": self.head.weight,
                        "head.bias": self.head.bias})
        else:
            out.update({"reward_embedding": self.target_reward_embedding, "head.weight": self.target_head_weight,
                        "head.bias": self.target_head_bias})
        return {k: v.detach().cpu().contiguous() for k, v in out.items()}

    @torch.no_grad()
    def load_trainable_state(self, tensors: dict[str, torch.Tensor], adapter: str = ONLINE,
                             where: str = "state") -> None:
        from peft import set_peft_model_state_dict

        lora = {k[len("lora."):]: v for k, v in tensors.items() if k.startswith("lora.")}
        expected = set(self.trainable_state(adapter))
        if set(tensors) != expected:
            missing, extra = sorted(expected - set(tensors)), sorted(set(tensors) - expected)
            raise CheckpointError(f"{where}: adapter {adapter!r} weights do not match this base model and LoRA "
                                  f"config (missing {missing[:3]}, unexpected {extra[:3]})")
        result = set_peft_model_state_dict(self.peft, lora, adapter_name=adapter)
        if getattr(result, "unexpected_keys", None):
            raise CheckpointError(f"{where}: unexpected LoRA keys {result.unexpected_keys[:3]}")
        emb, weight, bias = (self.reward_embedding, self.head.weight, self.head.bias) if adapter == ONLINE else \
            (self.target_reward_embedding, self.target_head_weight, self.target_head_bias)
        for dst, key in ((emb, "reward_embedding"), (weight, "head.weight"), (bias, "head.bias")):
            if tuple(dst.shape) != tuple(tensors[key].shape):
                raise CheckpointError(f"{where}: {key} has shape {list(tensors[key].shape)}, the model "
                                      f"needs {list(dst.shape)} (another base model?)")
            dst.copy_(tensors[key])

    def checkpoint_state(self) -> dict[str, torch.Tensor]:
        """What a resumable training checkpoint holds of this model: both adapters with their ``[REWARD]``
        embeddings and heads (the frozen base model is reloaded from its source, not copied)."""
        return {f"{adapter}.{k}": v for adapter in (ONLINE, TARGET) for k, v in self.trainable_state(adapter).items()}

    def load_checkpoint_state(self, tensors: dict[str, torch.Tensor], where: str = "checkpoint") -> None:
        for adapter in (ONLINE, TARGET):
            prefix = f"{adapter}."
            self.load_trainable_state({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)},
                                      adapter, where)

    def header(self, include_target: bool) -> dict[str, Any]:
        return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "class": type(self).__name__,
                "config": self.config.to_dict(), "protocol": self.config.protocol(),
                "base_model": {"name_or_path": self.config.base_model, "fingerprint": self.base_fingerprint},
                "reward_token": {"text": self.reward_token, "id": self.reward_token_id},
                "lora": {"r": self.config.lora_rank, "alpha": self.config.lora_alpha,
                         "dropout": self.config.lora_dropout, "targets": list(self.config.lora_targets)},
                "adapters": [ONLINE, TARGET] if include_target else [ONLINE]}

    def save_pretrained(self, directory: str | os.PathLike, include_target: bool = False) -> Path:
        """``adapter.safetensors`` (LoRA + ``[REWARD]`` + head; the header in its metadata) + ``config.json``."""
        from safetensors.torch import save

        from evta.data.store import write_atomic

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        header = self.header(include_target)
        tensors = {f"{ONLINE}.{k}": v for k, v in self.trainable_state(ONLINE).items()}
        if include_target:
            tensors.update({f"{TARGET}.{k}": v for k, v in self.trainable_state(TARGET).items()})
        write_atomic(directory / WEIGHTS_NAME, save(tensors, metadata={"evta": json.dumps(header)}))
        write_json(directory / CONFIG_NAME, header, indent=2)
        return directory

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, base_model: str | None = None,
                        expect: dict[str, Any] | None = None, device: str | torch.device | None = None,
                        local_files_only: bool | None = None, **overrides: Any) -> Qwen3VLRewardModel:
        """Load a checkpoint onto its base model (or ``base_model``, which must be the same model).

        ``expect`` (e.g. ``{"window": 5, "stride": 2, "cameras": ["corner", "gripperPOV"]}``) must match
        the recorded protocol; ``overrides`` may change runtime fields (dtype, gradient_checkpointing,
        score_batch_size, attn_implementation), never the protocol.
        """
        directory = Path(directory)
        header, tensors = read_checkpoint(directory / WEIGHTS_NAME)
        header["protocol"].setdefault("obs_set", "cameras")  # written before the set was recorded: cameras
        if expect:
            check_protocol(header["protocol"], expect, directory)
        runtime = {"dtype", "gradient_checkpointing", "score_batch_size", "attn_implementation", "lora_dropout"}
        bad = sorted(set(overrides) - runtime)
        if bad:
            raise ValueError(f"{directory}: cannot override {bad} when loading (protocol fields are fixed by the "
                             f"checkpoint; runtime fields: {sorted(runtime)})")
        values = {**header["config"], **overrides}
        if base_model is not None:
            values["base_model"] = str(base_model)
        if local_files_only is not None:
            values["local_files_only"] = local_files_only
        config = Qwen3VLRewardConfig(**values)
        if config.protocol() != header["protocol"]:
            raise CheckpointError(f"{directory}: the recorded protocol does not match the recorded config "
                                  "(edited by hand?)")
        model = cls(config, device=device)
        mismatch = _fingerprint_mismatch(model.base_fingerprint, header["base_model"]["fingerprint"])
        if mismatch:
            raise CheckpointError(f"{directory}: base model {config.base_model!r} is not the model this checkpoint "
                                  f"was trained on ({header['base_model']['name_or_path']!r}): {mismatch}")
        if model.reward_token_id != header["reward_token"]["id"]:
            raise CheckpointError(f"{directory}: {model.reward_token} got token id {model.reward_token_id}, the "
                                  f"checkpoint used {header['reward_token']['id']} (another tokenizer?)")
        part = lambda prefix: {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}  # noqa: E731
        model.load_trainable_state(part(f"{ONLINE}."), ONLINE, str(directory))
        if TARGET in header.get("adapters", []):
            model.load_trainable_state(part(f"{TARGET}."), TARGET, str(directory))
        else:
            model.sync_target()
        return model.eval()


class Qwen3VLTarget(SuccessModel):
    """The EMA target θ⁻ of a :class:`Qwen3VLRewardModel`: the same base model, its ``target`` adapter.

    Holds no parameters of its own (the target adapter lives in the online model), so it adds no memory
    beyond one LoRA adapter. Its passes run without dropout and without gradients.
    """

    def __init__(self, online: Qwen3VLRewardModel):
        super().__init__()
        self.__dict__["online"] = online  # not a submodule: parameters() must not list the online weights
        self.window, self.stride = online.window, online.stride

    @property
    def device(self) -> torch.device:
        return self.online.device

    @property
    def observation_keys(self) -> list[str]:
        return self.online.observation_keys

    def check_episode(self, episode: Episode) -> None:
        self.online.check_episode(episode)

    @contextlib.contextmanager
    def _target_mode(self) -> Iterator[None]:
        modes = {m: m.training for m in self.online.modules()}
        self.online.eval()
        try:
            with torch.no_grad(), self.online.use_adapter(TARGET):
                yield
        finally:
            for m, mode in modes.items():
                m.training = mode

    def encode_frames(self, frames: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.online.encode_frames(frames)  # the vision tower is shared and frozen

    def score_features(self, tasks: Sequence[str], features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        with self._target_mode():
            return self.online.score_features(tasks, features, mask)

    def score_windows(self, task: str, observations: dict[str, np.ndarray], indices: np.ndarray,
                      batch_size: int = 256) -> torch.Tensor:
        return super().score_windows(task, observations, indices,
                                     min(batch_size, self.online.config.score_batch_size))

    def make_target(self) -> SuccessModel:
        raise TypeError("make the target from the online model")


def read_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Read ``adapter.safetensors`` and its evta header; never unpickles."""
    return read_safetensors_checkpoint(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION,
                                       what="a Qwen3-VL reward model directory")


def is_qwen3vl_checkpoint(directory: str | os.PathLike) -> bool:
    """True when ``directory`` holds a checkpoint written by :meth:`Qwen3VLRewardModel.save_pretrained`."""
    path = Path(directory) / CONFIG_NAME
    try:
        return json.loads(path.read_text()).get("format") == CHECKPOINT_FORMAT
    except (OSError, json.JSONDecodeError):
        return False
