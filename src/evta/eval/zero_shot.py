"""Zero-shot VLM reward baselines of the paper's comparison: GVL and TOPReward, over a local Qwen3-VL.

Both expose ``predict(episode, anchors=None) -> np.ndarray`` (values in [0, 1] at the anchors, or at
every stored frame) and ``predict_eval(episode, every)`` like a :class:`~evta.models.base.SuccessModel`,
so the evaluation harness scores them with the same metrics.

* **GVL** (Ma et al. 2024): the episode's first frame is shown as the 0 % anchor, then the query frames
  in a random order; the VLM writes one integer completion percentage per frame. The answer is parsed
  (tolerant of missing, extra or malformed lines), put back into time order, missing values are
  interpolated, and divided by 100.
* **TOPReward**: for each anchor ``t`` the prefix ``o_0 … o_t`` (subsampled to ``max_frames``) and the
  statement "The task is complete." are shown, and the next-token log-probability of ``True`` is read
  off. ``normalize="prob"`` maps it to ``exp(log p(True))``; ``"binary"`` to
  ``p(True) / (p(True) + p(False))``; ``"minmax"`` min-max scales the log-probabilities over the
  episode's anchors. (Which one TOPReward's authors use for their MSE was not checked here; ``prob`` is
  the default because it is a probability without reference to other anchors.)

The prompts use Qwen's chat markup; generation is greedy, so results are deterministic.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from evta.data.episode import Episode
from evta.data.windows import eval_anchors

_FRAME_LINE = re.compile(r"frame\s*#?\s*(\d+)\s*(?:[:=\-–>]|is|\))?\s*(-?\d+(?:\.\d+)?)\s*%?", re.IGNORECASE)
_NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


def parse_percentages(text: str, n: int) -> np.ndarray:
    """``n`` completion percentages from a VLM answer (NaN where a frame's value is missing).

    Accepts ``Frame 3: 40%``, ``frame 3 - 40``, ``Frame #3 is 40 %``; without any frame labels, the first
    ``n`` numbers in order. Labels outside ``1..n`` are ignored; a repeated label keeps its first value;
    values are clipped to [0, 100].
    """
    values = np.full(n, np.nan)
    labelled = False
    for match in _FRAME_LINE.finditer(text):
        labelled = True
        k = int(match.group(1)) - 1
        if 0 <= k < n and np.isnan(values[k]):
            values[k] = float(match.group(2))
    if not labelled:
        numbers = [float(x) for x in _NUMBER.findall(text)][:n]
        values[:len(numbers)] = numbers
    return np.clip(values, 0.0, 100.0)


def fill_missing(values: np.ndarray, default: float = 0.0) -> np.ndarray:
    """Linear interpolation over NaNs (constant beyond the ends); all-NaN becomes ``default``."""
    values = np.asarray(values, dtype=np.float64)
    known = ~np.isnan(values)
    if not known.any():
        return np.full_like(values, default)
    x = np.arange(len(values))
    return np.interp(x, x[known], values[known])


def subsample(indices: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` of ``indices``, evenly spaced, always keeping the first and the last."""
    indices = np.asarray(indices)
    if len(indices) <= limit:
        return indices
    return indices[np.unique(np.linspace(0, len(indices) - 1, limit).round().astype(int))]


class _VLMBaseline:
    def __init__(self, model: Any, processor: Any, camera: str, image_size: tuple[int, int] = (256, 256),
                 max_frames: int = 16):
        self.model = model.eval()
        self.processor = processor
        self.tokenizer = processor.tokenizer
        self.camera = camera
        self.image_size = tuple(image_size)
        self.max_frames = max_frames

    @classmethod
    def from_pretrained(cls, name_or_path: str, camera: str, local_files_only: bool = False,
                        device: str | None = None, dtype: str = "auto", **kwargs: Any):
        from evta.models.qwen3vl import load_base_vlm, resolve_dtype

        model, processor = load_base_vlm(name_or_path, local_files_only=local_files_only,
                                         dtype=resolve_dtype(dtype, device))
        if device is not None:
            model = model.to(device)
        return cls(model, processor, camera, **kwargs)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _inputs(self, text: str, images: Sequence[np.ndarray]) -> dict[str, torch.Tensor]:
        from evta.models.qwen3vl import resize_images

        pixels = self.image_size[0] * self.image_size[1]
        inputs = self.processor(text=[text], images=resize_images(images, self.image_size), return_tensors="pt",
                                size={"shortest_edge": pixels, "longest_edge": pixels})
        return {k: v.to(self.device) for k, v in inputs.items()}

    def _frames(self, episode: Episode) -> np.ndarray:
        if self.camera not in episode.observations:
            raise ValueError(f"{episode._where()}: field 'observations': the baseline reads camera "
                             f"{self.camera!r}, which the episode lacks (it has {sorted(episode.observations)})")
        return episode.observations[self.camera]

    def predict_eval(self, episode: Episode, every: int = 5) -> np.ndarray:
        return self.predict(episode, eval_anchors(episode.num_frames, every))

    def predict(self, episode: Episode, anchors: np.ndarray | None = None) -> np.ndarray:
        raise NotImplementedError


IMAGE = "<|vision_start|><|image_pad|><|vision_end|>"


class GVLBaseline(_VLMBaseline):
    """Generative Value Learning: in-context completion percentages for shuffled frames."""

    name = "gvl"

    def __init__(self, model: Any, processor: Any, camera: str, image_size: tuple[int, int] = (256, 256),
                 max_frames: int = 16, seed: int = 0, max_new_tokens: int | None = None):
        super().__init__(model, processor, camera, image_size, max_frames)
        self.seed = seed
        self.max_new_tokens = max_new_tokens

    def prompt(self, task: str, n: int) -> str:
        frames = "".join(f"\nFrame {i + 1}: {IMAGE}" for i in range(n))
        return ("<|im_start|>system\nYou are an expert roboticist who estimates task progress from images."
                "<|im_end|>\n<|im_start|>user\n"
                f"Task: {task}\nThe initial frame of the episode, at 0% task completion: {IMAGE}\n"
                f"Below are {n} frames of the same episode, shuffled. Estimate the task completion percentage "
                f"(an integer from 0 to 100) of each frame. Answer with one line per frame, as 'Frame i: p%'."
                f"{frames}<|im_end|>\n<|im_start|>assistant\n")

    @torch.no_grad()
    def generate(self, task: str, images: Sequence[np.ndarray], initial: np.ndarray) -> str:
        inputs = self._inputs(self.prompt(task, len(images)), [initial, *images])
        new = self.max_new_tokens or 8 * len(images) + 16
        out = self.model.generate(**inputs, max_new_tokens=new, do_sample=False)
        return self.tokenizer.decode(out[0, inputs["input_ids"].shape[1]:], skip_special_tokens=True)

    def predict(self, episode: Episode, anchors: np.ndarray | None = None) -> np.ndarray:
        frames = self._frames(episode)
        anchors = np.arange(episode.num_frames) if anchors is None else np.asarray(anchors, dtype=np.int64)
        if len(anchors) == 0:
            return np.zeros(0)
        query = subsample(anchors, self.max_frames)
        order = np.random.default_rng([self.seed, len(query), int(query.sum())]).permutation(len(query))
        text = self.generate(episode.task, [frames[query[j]] for j in order], frames[0])
        self.last_answer = text
        shown = parse_percentages(text, len(query))  # in presentation order
        in_time = np.full(len(query), np.nan)
        in_time[order] = shown  # presentation position i showed frame query[order[i]]
        values = fill_missing(in_time) / 100.0
        return np.interp(anchors, query, values) if len(query) < len(anchors) else values


class TOPRewardBaseline(_VLMBaseline):
    """Token-probability reward: log p("True") that the task is complete, given a prefix of frames."""

    name = "topreward"

    def __init__(self, model: Any, processor: Any, camera: str, image_size: tuple[int, int] = (256, 256),
                 max_frames: int = 8, normalize: str = "prob"):
        super().__init__(model, processor, camera, image_size, max_frames)
        if normalize not in ("prob", "binary", "minmax"):
            raise ValueError(f"TOPRewardBaseline.normalize: unknown {normalize!r} (prob, binary, minmax)")
        self.normalize = normalize
        self.true_id = self._first_token("True")
        self.false_id = self._first_token("False")

    def _first_token(self, word: str) -> int:
        ids = self.tokenizer(word, add_special_tokens=False)["input_ids"]
        if not ids:
            raise ValueError(f"TOPRewardBaseline: the tokenizer has no token for {word!r}")
        return int(ids[0])

    def prompt(self, task: str, n: int) -> str:
        return ("<|im_start|>user\n" + IMAGE * n +
                f"\nThe robot's task: {task}\nStatement: The task is complete.\nIs the statement True or False? "
                "Answer True or False.<|im_end|>\n<|im_start|>assistant\n")

    @torch.no_grad()
    def log_probs(self, task: str, images: Sequence[np.ndarray]) -> tuple[float, float]:
        """``(log p(True), log p(False))`` of the first answer token."""
        inputs = self._inputs(self.prompt(task, len(images)), images)
        logits = self.model(**inputs, use_cache=False, logits_to_keep=1).logits[0, -1].float()
        logp = torch.log_softmax(logits, dim=-1)
        return float(logp[self.true_id]), float(logp[self.false_id])

    def predict(self, episode: Episode, anchors: np.ndarray | None = None) -> np.ndarray:
        frames = self._frames(episode)
        anchors = np.arange(episode.num_frames) if anchors is None else np.asarray(anchors, dtype=np.int64)
        pairs = []
        for t in anchors:
            prefix = subsample(np.arange(int(t) + 1), self.max_frames)
            pairs.append(self.log_probs(episode.task, [frames[j] for j in prefix]))
        lp = np.array(pairs, dtype=np.float64).reshape(-1, 2)
        if self.normalize == "prob":
            return np.exp(lp[:, 0])
        if self.normalize == "binary":
            return 1.0 / (1.0 + np.exp(lp[:, 1] - lp[:, 0]))
        span = lp[:, 0].max() - lp[:, 0].min() if len(lp) else 0.0
        return (lp[:, 0] - lp[:, 0].min()) / span if span > 0 else np.zeros(len(lp))


BASELINES = {"gvl": GVLBaseline, "topreward": TOPRewardBaseline}
