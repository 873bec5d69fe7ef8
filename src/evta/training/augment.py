"""Soft terminal targets for failed episodes, SRPO style as released: ``evta augment``.

1. Embed every trajectory with a frozen encoder: one vector per stored frame, averaged over frames.
2. Per task, standardise the success embeddings (per dimension; constant dimensions get scale 1),
   run DBSCAN (``eps`` 0.5, ``min_samples`` 2) and take each cluster's mean, mapped back to the original
   embedding space (= the mean of the members' original embeddings). If DBSCAN finds no cluster (every
   success is noise), the single centre is the mean of all successes.
3. For each failure, ``d`` = Euclidean distance (original space) to the nearest centre, min-max
   normalised over that task's failures, and ``z = scale · sigmoid(temperature · (center − d))``
   (defaults 0.6, 10, 0.5). Successes stay 1.0.

``distance`` (an argument of :func:`augment_store` and :func:`soft_target_episodes`; ``evta augment`` keeps
``mean``) says what a failure's distance measures:

* ``mean`` (default, as released): steps 1–3 above. A trajectory's mean embedding says where the arm and
  objects spent the episode, so a failure that came close for a few steps and then fell back is as far
  as one that never came close.
* ``closest``: how close the failure came to where successes end. The centres are those of step 2 on the
  successes' **last-frame** embeddings, and a failure's ``d`` is its closest approach to them: the least,
  over its frames, of the distance of the frame's embedding to the nearest centre (same encoder, same
  keys, same normalisation and mapping). Nothing beyond the observation set is read: no task-specific
  signal and no label other than the outcome. Encoders give per-frame embeddings through
  ``frames(episode) -> [F, D]``; the ``pixels`` and ``state`` encoders embed every stored frame, ``hf:`` the
  ``max_frames`` evenly spaced frames it already embeds (the last one always among them).

Edge cases (per task):

* no successes: there is nothing to be close to; failures get the hard target 0.0.
* no failures: nothing to assign.
* one failure, or all failures equally far: min-max normalisation is undefined; the normalised
  distance is set to 0.5, the middle of its range (``z`` = 0.3 with the defaults): no evidence to rank
  the failure nearer or farther than its peers.

Every failure's target is recomputed from the data, so augmenting an already augmented store gives
the same result as augmenting the original. The source store is only read; the result is a new store
(:func:`evta.data.store.copy_with_targets`) plus a JSON report of every assignment.

Note: the paper's text describes normalising distances by mean and standard deviation; DESIGN.md
pins the released code's min-max normalisation, which is what this module does.

What is embedded is the observation set the reward model will read (``--obs-set``, default
``cameras+proprio``; :mod:`evta.data.observations`): the encoder sees only those keys of each episode, so
with the default set MetaWorld's privileged ``state`` (object and goal poses) never shapes a target.

Encoders (``--encoder``):

* ``pixels`` (default) / ``pixels:N``: per frame, each camera as an ``N×N`` (default 8) block-averaged
  grayscale thumbnail in [0, 1], concatenated with the raw state vectors of the set. No weights, deterministic,
  identical on every machine and fast on CPU; a trajectory's mean thumbnail and mean state say where
  the arm and objects spent the episode, which is what separates near-misses from far failures in
  fixed-camera scenes. A frozen random conv net was the alternative; it adds a seed- and
  version-dependent projection without adding information at this resolution.
* ``state``: the state vectors of the set only (``proprio`` with the default set).
* ``hf:<local dir or cached id>``: a transformers vision model (``AutoModel`` + ``AutoImageProcessor``,
  local files only; nothing is downloaded): per camera the pooled output (or mean-pooled last hidden
  state) of up to ``max_frames`` evenly spaced frames, averaged over frames, cameras concatenated.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from evta.config import opt, required
from evta.data.episode import Episode
from evta.data.observations import DEFAULT_OBS_SET, OBS_SETS, check_obs_set, select_observations
from evta.data.store import EpisodeStore, copy_with_targets, open_store
from evta.results import write_json

__all__ = ["TrajectoryEncoder", "PixelEncoder", "HFVisionEncoder", "ENCODERS", "register_encoder",
           "get_encoder", "soft_targets", "augment_store", "AugmentConfig"]


# ---------------------------------------------------------------------------------------------- encoders
class TrajectoryEncoder(Protocol):
    name: str

    def __call__(self, episode: Episode) -> np.ndarray:  # [D] float64
        ...


def _block_mean(image: np.ndarray, size: int) -> np.ndarray:
    """``[T, H, W]`` -> ``[T, size, size]`` by averaging near-equal blocks (nearest pixel when H < size)."""
    _, h, w = image.shape
    rows = np.linspace(0, h, size + 1).astype(np.int64)
    cols = np.linspace(0, w, size + 1).astype(np.int64)
    if h >= size and w >= size:
        summed = np.add.reduceat(np.add.reduceat(image, rows[:-1], axis=1), cols[:-1], axis=2)
        area = np.outer(np.diff(rows), np.diff(cols))
        return summed / area
    r = np.minimum((np.arange(size) + 0.5) * h / size, h - 1).astype(np.int64)
    c = np.minimum((np.arange(size) + 0.5) * w / size, w - 1).astype(np.int64)
    return image[:, r][:, :, c]


class PixelEncoder:
    """Grayscale ``size×size`` thumbnails of every camera + the state vectors, averaged over frames."""

    LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)

    def __init__(self, size: int = 8, images: bool = True, vectors: bool = True):
        if size < 1:
            raise ValueError(f"pixels encoder: thumbnail size must be >= 1, got {size}")
        self.size, self.images, self.vectors = size, images, vectors
        self.name = f"pixels:{size}" if images and vectors else ("state" if vectors else f"images:{size}")

    def frames(self, episode: Episode) -> np.ndarray:
        """Per stored frame, ``[T, D]``: its thumbnails and state vectors (the trajectory embedding is their mean)."""
        parts = []
        if self.images:
            for key in episode.image_keys:
                gray = (episode.observations[key] @ self.LUMA) / np.float32(255.0)
                parts.append(_block_mean(gray, self.size).reshape(gray.shape[0], -1).astype(np.float64))
        if self.vectors:
            for key in episode.vector_keys:
                parts.append(episode.observations[key].astype(np.float64).reshape(episode.num_frames, -1))
        if not parts:
            wanted = "camera images" if not self.vectors else ("state vectors" if not self.images else "observations")
            raise ValueError(f"episode {episode.name or episode.meta.get('episode_id')!r}: encoder {self.name!r} "
                             f"found no {wanted} to embed (keys: {sorted(episode.observations)})")
        return np.concatenate(parts, axis=1)

    def __call__(self, episode: Episode) -> np.ndarray:
        return self.frames(episode).mean(axis=0)


class HFVisionEncoder:
    """A frozen transformers vision model loaded from local files only."""

    def __init__(self, source: str, max_frames: int = 16, batch_size: int = 16, device: str = "cpu"):
        try:
            import torch
            from transformers import AutoImageProcessor, AutoModel
        except ImportError as exc:
            raise RuntimeError(f"encoder 'hf:{source}' needs transformers: pip install 'evta[vlm]' ({exc})") from exc
        try:
            self.processor = AutoImageProcessor.from_pretrained(source, local_files_only=True)
            self.model = AutoModel.from_pretrained(source, local_files_only=True,
                                                   use_safetensors=True).to(device).eval()
        except (OSError, ValueError) as exc:
            raise FileNotFoundError(
                f"encoder 'hf:{source}': cannot load a vision model and image processor from local files "
                f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}). evta never downloads "
                "weights: give a local directory written by save_pretrained, or an id already in the HF cache"
            ) from exc
        for p in self.model.parameters():
            p.requires_grad_(False)
        self._torch = torch
        self.source, self.max_frames, self.batch_size, self.device = source, max_frames, batch_size, device
        self.name = f"hf:{source}"

    def _embed_frames(self, frames: np.ndarray) -> np.ndarray:
        torch = self._torch
        out = []
        with torch.no_grad():
            for start in range(0, len(frames), self.batch_size):
                batch = [f for f in frames[start:start + self.batch_size]]
                inputs = self.processor(images=batch, return_tensors="pt")
                pixel_values = inputs["pixel_values"].to(self.device)
                result = self.model(pixel_values=pixel_values)
                pooled = getattr(result, "pooler_output", None)
                if pooled is None or pooled.ndim != 2:
                    pooled = result.last_hidden_state.mean(dim=1)
                out.append(pooled.float().cpu().numpy())
        return np.concatenate(out).astype(np.float64)

    def frames(self, episode: Episode) -> np.ndarray:
        """Per embedded frame (up to ``max_frames`` evenly spaced, the first and last among them), ``[F, D]``:
        the cameras' pooled outputs concatenated."""
        if not episode.image_keys:
            raise ValueError(f"episode {episode.name or episode.meta.get('episode_id')!r}: encoder {self.name!r} "
                             f"needs camera images; the episode has only {episode.vector_keys}")
        picks = np.unique(np.linspace(0, episode.num_frames - 1, min(self.max_frames, episode.num_frames))
                          .round().astype(np.int64))
        return np.concatenate([self._embed_frames(episode.observations[k][picks]) for k in episode.image_keys],
                              axis=1)

    def __call__(self, episode: Episode) -> np.ndarray:
        return self.frames(episode).mean(axis=0)


def _pixels(arg: str | None, **_: Any) -> TrajectoryEncoder:
    return PixelEncoder(size=int(arg) if arg else 8)


def _state(arg: str | None, **_: Any) -> TrajectoryEncoder:
    return PixelEncoder(images=False)


def _hf(arg: str | None, max_frames: int = 16, **_: Any) -> TrajectoryEncoder:
    if not arg:
        raise ValueError("encoder 'hf:' needs a model: hf:<local directory or cached model id>")
    return HFVisionEncoder(arg, max_frames=max_frames)


#: name -> factory(argument after the first ':', **options)
ENCODERS: dict[str, Callable[..., TrajectoryEncoder]] = {"pixels": _pixels, "state": _state, "hf": _hf}


def register_encoder(name: str, factory: Callable[..., TrajectoryEncoder]) -> None:
    """Make ``--encoder NAME[:ARG]`` available; ``factory(arg, **options)`` returns the encoder."""
    ENCODERS[name] = factory


def get_encoder(spec: str | TrajectoryEncoder, **options: Any) -> TrajectoryEncoder:
    """``"pixels"``, ``"pixels:16"``, ``"state"``, ``"hf:/path/to/model"``, or an encoder object."""
    if not isinstance(spec, str):
        return spec
    name, _, arg = spec.partition(":")
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder {spec!r}; available: {', '.join(sorted(ENCODERS))}")
    return ENCODERS[name](arg or None, **options)


# ---------------------------------------------------------------------------------------------- targets
def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _check_options(eps: float, min_samples: int, scale: float, temperature: float) -> None:
    if not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    if min_samples < 1:
        raise ValueError(f"min_samples must be >= 1, got {min_samples}")
    if not 0.0 <= scale <= 1.0:
        raise ValueError(f"scale must be in [0, 1] (a failure's target stays below 1), got {scale}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")


def _nearest_centre(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Per row of ``points`` ``[N, D]``, its Euclidean distance to the nearest of ``centres`` ``[C, D]``."""
    return np.sqrt(((points[:, None, :] - centres[None, :, :]) ** 2).sum(axis=-1)).min(axis=1)


def success_centres(success_embeddings: np.ndarray, eps: float = 0.5, min_samples: int = 2) -> tuple[np.ndarray, int]:
    """DBSCAN centres of standardised success embeddings, in the original space; ``(centres, clusters)``.

    ``clusters`` is the number DBSCAN found (0 means the global mean was used as the one centre).
    """
    from sklearn.cluster import DBSCAN

    mean = success_embeddings.mean(axis=0)
    std = success_embeddings.std(axis=0)
    std[std == 0] = 1.0  # a dimension all successes share carries no spread to standardise
    labels = DBSCAN(eps=eps, min_samples=min_samples).fit_predict((success_embeddings - mean) / std)
    clusters = sorted(set(labels.tolist()) - {-1})
    if not clusters:
        return mean[None, :], 0
    return np.stack([success_embeddings[labels == c].mean(axis=0) for c in clusters]), len(clusters)


DISTANCES = ("mean", "closest")
"""What a failure's distance to the successes measures (the module docstring's ``--distance``)."""


def soft_targets(embeddings: np.ndarray, tasks: Sequence[str], successes: Sequence[bool], eps: float = 0.5,
                 min_samples: int = 2, scale: float = 0.6, temperature: float = 10.0, center: float = 0.5,
                 frames: Sequence[np.ndarray | None] | None = None,
                 ) -> tuple[np.ndarray, list[dict[str, Any]], dict[str, dict[str, Any]]]:
    """Targets for ``N`` trajectories from their embeddings ``[N, D]``.

    ``frames`` (the ``closest`` distance): per episode, its frames' embeddings ``[F_i, D]`` (needed for the
    failures; None is fine for a success). Then ``embeddings`` holds what the success centres are made of
    (``closest``: each episode's last frame) and a failure's distance is the least over its frames of the
    distance to the nearest centre; without ``frames`` it is the distance of its own ``embeddings`` row.

    Returns ``(targets [N], per-episode details, per-task summary)``; details hold ``distance``,
    ``normalised_distance`` (None for successes and for failures of a task without successes),
    ``target`` and ``clusters``.
    """
    _check_options(eps, min_samples, scale, temperature)
    embeddings = np.asarray(embeddings, dtype=np.float64)
    success = np.asarray([bool(s) for s in successes], dtype=bool)
    task_list = list(tasks)
    if embeddings.ndim != 2 or not len(embeddings) == len(success) == len(task_list):
        raise ValueError(f"soft_targets: embeddings {embeddings.shape}, {len(success)} outcomes and "
                         f"{len(task_list)} tasks do not line up")
    if not np.isfinite(embeddings).all():
        raise ValueError("soft_targets: an embedding contains NaN or inf")
    if frames is not None:
        if len(frames) != len(success):
            raise ValueError(f"soft_targets: {len(frames)} frame embeddings for {len(success)} episodes")
        for i, f in enumerate(frames):
            if success[i] and f is None:
                continue
            f = np.asarray(f, dtype=np.float64) if f is not None else None
            if f is None or f.ndim != 2 or not len(f) or f.shape[1] != embeddings.shape[1]:
                raise ValueError(f"soft_targets: episode {i} (a failure) needs frame embeddings [F >= 1, "
                                 f"{embeddings.shape[1]}], got {None if f is None else f.shape}")
            if not np.isfinite(f).all():
                raise ValueError(f"soft_targets: episode {i}: a frame embedding contains NaN or inf")
    targets = success.astype(np.float64)
    details: list[dict[str, Any]] = [{"distance": None, "normalised_distance": None, "target": float(t),
                                      "clusters": None} for t in targets]
    summary: dict[str, dict[str, Any]] = {}
    task_array = np.asarray(task_list, dtype=object)
    for task in dict.fromkeys(task_list):
        s_idx = np.flatnonzero((task_array == task) & success)
        f_idx = np.flatnonzero((task_array == task) & ~success)
        info: dict[str, Any] = {"n_success": len(s_idx), "n_failure": len(f_idx), "clusters": None, "note": ""}
        summary[task] = info
        if not len(f_idx):
            info["note"] = "no failures: nothing to assign"
            continue
        if not len(s_idx):
            info["note"] = "no successes: failures keep the hard target 0.0"
            for i in f_idx:
                details[i]["target"] = 0.0
            continue
        centres, clusters = success_centres(embeddings[s_idx], eps, min_samples)
        info["clusters"] = clusters
        if clusters == 0:
            info["note"] = "DBSCAN found no cluster: the mean of all successes is the centre"
        if frames is None:
            distance = _nearest_centre(embeddings[f_idx], centres)
        else:  # closest approach: the least over a failure's frames of the distance to the nearest centre
            distance = np.array([_nearest_centre(np.asarray(frames[i], np.float64), centres).min() for i in f_idx])
        low, high = distance.min(), distance.max()
        if high > low:
            normalised = (distance - low) / (high - low)
        else:
            normalised = np.full(len(distance), 0.5)
            info["note"] = (info["note"] + "; " if info["note"] else "") + (
                "one failure" if len(distance) == 1 else "all failures equally far") + \
                ": normalised distance set to 0.5"
        z = scale * _sigmoid(temperature * (center - normalised))
        for j, i in enumerate(f_idx):
            targets[i] = z[j]
            details[i].update(distance=float(distance[j]), normalised_distance=float(normalised[j]),
                              target=float(z[j]), clusters=clusters)
        info["target_mean"] = float(z.mean())
        info["target_range"] = [float(z.min()), float(z.max())]
    return targets, details, summary


def _task_key(episode: Episode) -> str:
    return str(episode.meta.get("env_name") or episode.task)


def embed_episodes(episodes: Any, encoder: TrajectoryEncoder, obs_set: str, where: Any = None,
                   distance: str = "mean") -> tuple[np.ndarray, list[str], list[bool], list[str],
                                                    list[np.ndarray | None] | None]:
    """One embedding per episode (of ``obs_set``'s keys), streamed: ``(embeddings [N, D], task keys, outcomes,
    names, frames)``. ``distance="mean"``: the trajectory embeddings, ``frames`` None; ``"closest"``: each
    episode's last-frame embedding, and ``frames`` the failures' per-frame embeddings (None for successes).
    ``where(i)`` names episode ``i`` in errors (its file in a store)."""
    if distance not in DISTANCES:
        raise ValueError(f"soft-target distance: one of {DISTANCES}, got {distance!r}")
    if distance == "closest" and not callable(getattr(encoder, "frames", None)):
        raise ValueError(f"encoder {getattr(encoder, 'name', encoder)!r} gives no per-frame embeddings (a "
                         "frames(episode) method): the closest distance needs them")
    embeddings, tasks, successes, names, frames = [], [], [], [], []
    for i, episode in enumerate(episodes):
        place = where(i) if where is not None else None
        selected = select_observations(episode, obs_set, place)
        if distance == "closest":
            per_frame = np.asarray(encoder.frames(selected), dtype=np.float64)
            if per_frame.ndim != 2 or not len(per_frame):
                raise ValueError(f"{place or episode._where()}: encoder {encoder.name!r} gave frame embeddings of "
                                 f"shape {per_frame.shape}, not [frames, D]")
            vector = per_frame[-1]
            frames.append(None if episode.success else per_frame)
        else:
            vector = np.asarray(encoder(selected), dtype=np.float64).reshape(-1)
        place = place or episode._where()
        if embeddings and vector.shape != embeddings[0].shape:
            raise ValueError(f"{place}: embedding has {vector.size} values but the first episode's has "
                             f"{embeddings[0].size}: all episodes need the same observation keys and shapes")
        embeddings.append(vector)
        tasks.append(_task_key(episode))
        successes.append(bool(episode.success))
        names.append(episode.name)
    return np.stack(embeddings), tasks, successes, names, (frames if distance == "closest" else None)


def soft_target_episodes(episodes: Sequence[Episode], encoder: str | TrajectoryEncoder = "pixels",
                         obs_set: str = DEFAULT_OBS_SET, distance: str = "mean",
                         **options: Any) -> tuple[list[Episode], dict[str, Any]]:
    """In-memory :func:`augment_store`: copies of ``episodes`` whose failures carry soft targets, and the
    per-task summary. ``distance``: ``mean`` or ``closest`` (module docstring). ``options``: ``eps``,
    ``min_samples``, ``scale``, ``temperature``, ``center``."""
    check_obs_set(obs_set)
    if not episodes:
        raise ValueError("soft_target_episodes: no episodes given")
    embeddings, tasks, successes, _, frames = embed_episodes(episodes, get_encoder(encoder), obs_set,
                                                             distance=distance)
    targets, _, summary = soft_targets(embeddings, tasks, successes, frames=frames, **options)
    out = [ep if ep.success else dataclasses.replace(ep, target=float(t)) for ep, t in zip(episodes, targets)]
    return out, summary


def augment_store(src: str | os.PathLike | EpisodeStore, dst: str | os.PathLike,
                  encoder: str | TrajectoryEncoder = "pixels", eps: float = 0.5, min_samples: int = 2,
                  scale: float = 0.6, temperature: float = 10.0, center: float = 0.5,
                  report_path: str | os.PathLike | None = None, max_frames: int = 16,
                  obs_set: str = DEFAULT_OBS_SET, distance: str = "mean") -> dict[str, Any]:
    """Write a NEW store at ``dst`` with soft targets for failures; ``src`` is only read.

    Each trajectory is embedded from the keys of ``obs_set`` only (the store keeps every key).

    The report (returned, and written to ``report_path`` or ``dst/augment-report.json``) holds the
    options, a per-task summary and one entry per episode: ``id`` (index in the store), ``name``, ``task``,
    ``success``, ``distance``, ``normalised_distance``, ``target`` and ``clusters``.
    """
    _check_options(eps, min_samples, scale, temperature)
    check_obs_set(obs_set)
    source = src if isinstance(src, EpisodeStore) else open_store(src)
    dst = Path(dst)
    if dst.resolve() == source.root.resolve():
        raise ValueError(f"{dst}: the output store must differ from the source store (the source is never "
                         "modified)")
    if (dst / "evta-store.json").exists():
        raise ValueError(f"{dst}: a store already exists there; augment writes a new store, give a new --out")
    if not len(source):
        raise ValueError(f"{source.root}: the source store holds no episodes")
    enc = get_encoder(encoder, max_frames=max_frames)
    embeddings, tasks, successes, names, frames = embed_episodes(  # streamed: one episode in memory at a time
        (source[i] for i in range(len(source))), enc, obs_set,
        where=lambda i: f"{source.root / 'episodes' / source.record(i)['file']} (episode {i})", distance=distance)
    targets, details, summary = soft_targets(embeddings, tasks, successes, eps=eps,
                                             min_samples=min_samples, scale=scale, temperature=temperature,
                                             center=center, frames=frames)
    new_targets = {i: float(targets[i]) for i in range(len(targets)) if not successes[i]}
    copy_with_targets(source, dst, new_targets)
    report = {
        "source": str(source.root), "output": str(dst),
        "options": {"encoder": enc.name, "obs_set": obs_set, "distance": distance, "eps": eps, "min_samples": min_samples, "scale": scale,
                    "temperature": temperature, "center": center},
        "tasks": summary,
        "assignments": [{"id": i, "name": names[i], "task": tasks[i], "success": bool(successes[i]), **details[i]}
                        for i in range(len(targets))],
    }
    out_path = Path(report_path) if report_path else dst / "augment-report.json"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    write_json(out_path, report)
    report["report_path"] = str(out_path)
    return report


# ---------------------------------------------------------------------------------------------- CLI
@dataclasses.dataclass
class AugmentConfig:
    """Every option of ``evta augment``."""

    store: str = required("source episode store (only read)")
    out: str = required("new episode store to write, with soft failure targets")
    report: str | None = opt(None, "JSON report path (default: OUT/augment-report.json)")
    encoder: str = opt("pixels", "trajectory encoder: pixels[:N] (N=8 when left out), state, hf:<local model dir "
                                 "or cached id>")
    obs_set: str = opt(DEFAULT_OBS_SET, "observations embedded: those the reward model will read",
                       choices=list(OBS_SETS))
    eps: float = opt(0.5, "DBSCAN eps on standardised embeddings")
    min_samples: int = opt(2, "DBSCAN min_samples")
    scale: float = opt(0.6, "z = scale*sigmoid(temperature*(center-d))")
    temperature: float = opt(10.0, "sigmoid temperature")
    center: float = opt(0.5, "normalised distance mapped to scale/2")
    max_frames: int = opt(16, "frames per episode for hf: encoders")

