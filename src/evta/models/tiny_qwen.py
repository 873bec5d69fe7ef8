"""A tiny, randomly initialised Qwen3-VL built locally (no download), saved like a real checkpoint.

Tests and CPU benchmarks need the real Qwen3-VL code path (vision tower, M-RoPE, deepstack, the
processor's placeholder expansion) without multi-GB weights. This module builds:

* a byte-level BPE tokenizer trained with ``tokenizers`` on a small local corpus, wrapped as a
  ``Qwen2Tokenizer`` with Qwen's chat/vision special tokens;
* a ``Qwen2VLImageProcessorPil`` built with explicit arguments (patch 16, merge 2, like Qwen3-VL);
* a ``Qwen3VLForConditionalGeneration`` from a small config;

and writes all three with ``save_pretrained`` so that :func:`evta.models.qwen3vl.load_base_vlm` loads
the directory "by path" exactly as it loads ``Qwen/Qwen3-VL-4B-Instruct``.

:class:`ImageOnlyQwen3VLProcessor` is the processor used for every Qwen3-VL (tiny or real): the stock
``Qwen3VLProcessor`` insists on a video processor, and that one imports torchvision.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

QWEN_SPECIAL_TOKENS = ("<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>",
                       "<|video_pad|>")

# Text the tiny tokenizer is trained on: the prompts evta sends, so they tokenize into few pieces.
_CORPUS = (
    "You are a reward model for robotic manipulation. Given the task instruction and the ordered history of "
    "observations, predict the probability of successful task completion. Return a scalar reward in [0,1], "
    "where 1 indicates a high probability of success and 0 indicates a high probability of failure. The "
    "multimodal inputs are provided in the following order: task prompt, history observation images, reward "
    "token.",
    "system user assistant Task: Observations: Frame Initial frame Is the task complete? Answer True or False.",
    "The task is complete. True False 0 1 2 3 4 5 6 7 8 9 10 20 30 40 50 60 70 80 90 100 % : \n",
    "push the puck to the goal pick and place reach open the drawer close the door press the button",
    "Estimate the task completion percentage for each frame. The frames are shuffled.",
)

# The part of Qwen3-VL's chat format that reward prompts use: ``<|im_start|>{role}\n…<|im_end|>\n`` per
# message, a list content's text parts joined as they are and each image as one vision placeholder, and
# the generation prompt ``<|im_start|>assistant\n``. (Written for the tiny tokenizer; the real checkpoint
# ships its own, fuller template.)
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|im_start|>' + message['role'] + '\n' }}"
    "{% if message['content'] is string %}{{ message['content'] }}"
    "{% else %}{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}{{ '<|vision_start|><|image_pad|><|vision_end|>' }}"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}"
    "{{ '<|im_end|>\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)

# Sizes of the tiny model: a forward+backward on a few 64x64 images takes well under a second on CPU.
TINY_TEXT = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
                 num_key_value_heads=2, head_dim=8)
TINY_VISION = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=4, num_position_embeddings=64,
                   deepstack_visual_indexes=[0, 1])


def _processor_class():
    from transformers.models.qwen3_vl.processing_qwen3_vl import Qwen3VLProcessor
    from transformers.processing_utils import ProcessorMixin

    class ImageOnlyQwen3VLProcessor(Qwen3VLProcessor):
        """``Qwen3VLProcessor`` without its video processor (which needs torchvision)."""

        def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
            self.image_token, self.video_token = "<|image_pad|>", "<|video_pad|>"
            self.image_token_id = tokenizer.convert_tokens_to_ids(self.image_token)
            self.video_token_id = tokenizer.convert_tokens_to_ids(self.video_token)
            ProcessorMixin.__init__(self, image_processor, tokenizer, chat_template=chat_template)
            self.vision_start_token, self.vision_end_token = "<|vision_start|>", "<|vision_end|>"
            self.vision_start_token_id = tokenizer.convert_tokens_to_ids(self.vision_start_token)
            self.vision_end_token_id = tokenizer.convert_tokens_to_ids(self.vision_end_token)

    return ImageOnlyQwen3VLProcessor


_PROCESSOR_CLASS = None


def image_only_processor(image_processor: Any, tokenizer: Any) -> Any:
    """A Qwen3-VL processor (text + images) from a tokenizer and an image processor."""
    global _PROCESSOR_CLASS
    if _PROCESSOR_CLASS is None:
        _PROCESSOR_CLASS = _processor_class()
    return _PROCESSOR_CLASS(image_processor=image_processor, tokenizer=tokenizer)


def build_tokenizer(vocab_size: int = 512, extra_corpus: tuple[str, ...] = ()) -> Any:
    """A byte-level BPE ``Qwen2Tokenizer`` trained on a small local corpus, with Qwen's special tokens."""
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers
    from transformers import Qwen2Tokenizer

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                  special_tokens=["<|endoftext|>"], show_progress=False)
    bpe.train_from_iterator(list(_CORPUS + tuple(extra_corpus)) * 4, trainer)
    model = json.loads(bpe.to_str())["model"]
    merges = [tuple(m) if isinstance(m, list) else tuple(m.split(" ")) for m in model["merges"]]
    tokenizer = Qwen2Tokenizer(vocab=model["vocab"], merges=merges, eos_token="<|im_end|>",
                               pad_token="<|endoftext|>", unk_token="<|endoftext|>")
    tokenizer.add_special_tokens({"additional_special_tokens": list(QWEN_SPECIAL_TOKENS)})
    tokenizer.eos_token = "<|im_end|>"
    tokenizer.chat_template = CHAT_TEMPLATE
    return tokenizer


def build_image_processor(image_size: int = 64, pixel_range: tuple[int, int] | None = None) -> Any:
    """Qwen3-VL's image preprocessing (patch 16, temporal patch 2, merge 2, mean/std 0.5) at a small size.

    By default every image is brought to ``image_size²`` pixels; ``pixel_range = (min, max)`` keeps each
    image near its own size within that range instead, as the real processor's defaults do."""
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    low, high = pixel_range or (image_size * image_size, image_size * image_size)
    return Qwen2VLImageProcessorPil(patch_size=16, temporal_patch_size=2, merge_size=2, min_pixels=low,
                                    max_pixels=high, image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5])


def build_config(tokenizer: Any, text: dict[str, Any] | None = None, vision: dict[str, Any] | None = None) -> Any:
    """A ``Qwen3VLConfig`` whose special-token ids match ``tokenizer``; ``text``/``vision`` override sizes."""
    from transformers import Qwen3VLConfig

    text = {**TINY_TEXT, **(text or {})}
    vision = {**TINY_VISION, **(vision or {})}
    head_dim = text["head_dim"]
    # M-RoPE splits head_dim/2 rotary frequencies into (temporal, height, width) sections.
    half = head_dim // 2
    section = [half - 2 * (half // 4), half // 4, half // 4]
    # A padded vocabulary like Qwen's (151936 rows for ~151k tokens), so added tokens need no resize.
    vocab = ((len(tokenizer) + 16 + 63) // 64) * 64
    rope = text.pop("rope_parameters", None) or {"rope_type": "default", "rope_theta": 10000.0,
                                                  "mrope_section": section, "mrope_interleaved": True}
    ids = tokenizer.convert_tokens_to_ids
    return Qwen3VLConfig(
        text_config=dict(vocab_size=vocab, rope_parameters=rope, max_position_embeddings=4096, **text),
        vision_config=dict(patch_size=16, spatial_merge_size=2, temporal_patch_size=2,
                           out_hidden_size=text["hidden_size"], **vision),
        image_token_id=ids("<|image_pad|>"), video_token_id=ids("<|video_pad|>"),
        vision_start_token_id=ids("<|vision_start|>"), vision_end_token_id=ids("<|vision_end|>"),
        tie_word_embeddings=False)


def build_tiny_qwen3vl(directory: str | os.PathLike | None = None, *, seed: int = 0, image_size: int = 64,
                       text: dict[str, Any] | None = None, vision: dict[str, Any] | None = None,
                       pixel_range: tuple[int, int] | None = None) -> Any:
    """Build (model, processor); with ``directory``, save both there and return the directory path.

    The saved directory holds ``config.json`` + ``model.safetensors``, the tokenizer files and
    ``preprocessor_config.json``: the layout of a hub checkpoint, loadable with ``local_files_only``.
    """
    import torch
    from transformers import GenerationConfig, Qwen3VLForConditionalGeneration

    tokenizer = build_tokenizer()
    image_processor = build_image_processor(image_size, pixel_range)
    config = build_config(tokenizer, text, vision)
    torch.manual_seed(seed)
    model = Qwen3VLForConditionalGeneration(config).eval()
    model.generation_config = GenerationConfig(eos_token_id=tokenizer.convert_tokens_to_ids("<|im_end|>"),
                                               pad_token_id=tokenizer.pad_token_id, do_sample=False)
    if directory is None:
        return model, image_only_processor(image_processor, tokenizer)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out)
    tokenizer.save_pretrained(out)
    image_processor.save_pretrained(out)
    return out
