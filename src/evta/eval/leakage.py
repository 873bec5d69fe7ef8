"""Does an episode's stored timing give its outcome away? Timing-only features and a classifier on them.

Collection stores every k-th env step (k = ``frame_skip``) and the terminal one. Before the run-on
(docs/DATA.md, "Episodes that store every k-th frame") an episode ended at its first success, so a success between two
stored steps ended with a short last gap while a failure (at a cap that is a multiple of k) never did.
MetaWorld's 39-d state repeats the previous step's positions in ``state[18:36]`` (the previous step's
``state[0:18]``), so the last frame showed that gap: a label in the timing. These helpers measure it:
:func:`timing_features` reads only the timing of one episode, :func:`cross_validated_auc` asks how well a
classifier tells the outcome from them (0.5: not at all), and :func:`stored_the_old_way` rebuilds what
the old collection stored from an episode that stores every step, as a positive control.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from evta.data.episode import Episode

PREVIOUS_BLOCK = slice(18, 36)  # MetaWorld: the previous step's state[0:18]
CURRENT_BLOCK = slice(0, 18)
TIMING_FEATURES = ("last_gap", "stored_frames_mod_k", "steps_mod_k", "previous_block_matches")


def previous_block_matches(states: np.ndarray) -> bool:
    """Whether the last stored state's previous-step block equals the previous stored frame's current
    block, i.e. whether the last two stored frames are one env step apart (as read off MetaWorld's state).

    ``states`` is ``[N, 39]`` (N >= 2 stored frames of one episode)."""
    states = np.asarray(states)
    if states.ndim != 2 or states.shape[0] < 2 or states.shape[1] < PREVIOUS_BLOCK.stop:
        raise ValueError(f"previous_block_matches: needs at least 2 stored frames of MetaWorld's 39-d state, "
                         f"got an array of shape {states.shape}")
    return bool(np.array_equal(states[-1][PREVIOUS_BLOCK], states[-2][CURRENT_BLOCK]))


def timing_features(frame_steps: Sequence[int], states: np.ndarray, frame_skip: int) -> list[float]:
    """The timing-only features of one episode, in the order of :data:`TIMING_FEATURES`: the last gap
    between stored steps, the number of stored frames mod k, the steps run mod k, and
    :func:`previous_block_matches` (1.0 or 0.0).

    ``frame_steps`` is the env step of every stored frame (``meta["frame_steps"]``), ``states`` the stored
    states, ``frame_skip`` the k the episode was stored with."""
    if len(frame_steps) < 2 or len(frame_steps) != len(states):
        raise ValueError(f"timing_features: needs >= 2 stored frames with one state each, got "
                         f"{len(frame_steps)} frame steps and {len(states)} states")
    steps = int(frame_steps[-1])
    return [float(frame_steps[-1] - frame_steps[-2]), float(len(frame_steps) % frame_skip),
            float(steps % frame_skip), float(previous_block_matches(states))]


def cross_validated_auc(features: np.ndarray, outcomes: np.ndarray, folds: int = 5, seed: int = 0) -> float:
    """ROC AUC of a logistic regression on ``features`` ``[N, F]`` for the boolean ``outcomes`` ``[N]``,
    each episode scored by a model fit on the other folds (stratified ``folds``-fold, shuffled with
    ``seed``). 0.5 means the features say nothing of the outcome, 1.0 that they give it away.

    Each outcome needs at least ``folds`` episodes (a ValueError otherwise)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import roc_auc_score
    from sklearn.model_selection import StratifiedKFold, cross_val_predict

    features, outcomes = np.asarray(features, dtype=np.float64), np.asarray(outcomes, dtype=bool)
    if features.ndim != 2 or len(features) != len(outcomes):
        raise ValueError(f"cross_validated_auc: features must be [N, F] with N = len(outcomes) = "
                         f"{len(outcomes)}, got shape {features.shape}")
    successes = int(outcomes.sum())
    if min(successes, len(outcomes) - successes) < folds:
        raise ValueError(f"cross_validated_auc: {folds}-fold cross-validation needs >= {folds} episodes of each "
                         f"outcome, got {successes} successes and {len(outcomes) - successes} failures")
    splits = StratifiedKFold(n_splits=folds, shuffle=True, random_state=seed)
    scores = cross_val_predict(LogisticRegression(), features, outcomes, cv=splits, method="predict_proba")[:, 1]
    return float(roc_auc_score(outcomes, scores))


def stored_the_old_way(full: Episode, frame_skip: int) -> tuple[list[int], np.ndarray]:
    """What collection stored before the run-on: steps 0, k, 2k, ... and the terminal step, with their
    states, from an episode ``full`` that stores every step (``frame_skip=1``) and ends at its first
    success (or its cap)."""
    if full.frame_skip != 1:
        raise ValueError(f"stored_the_old_way({full.name}): needs an episode that stores every step "
                         f"(frame_skip=1), got frame_skip={full.frame_skip}")
    last = full.num_frames - 1
    steps = sorted(set(range(0, last + 1, frame_skip)) | {last})
    return steps, full.observations["state"][steps]
