"""Property-based tests (hypothesis): the episode validator and the window protocol.

* any valid random episode is accepted, keeps its spec, and survives the store's byte round trip;
* any single corruption of a valid episode is rejected with an ``EpisodeError`` naming the corrupted field;
* ``window_indices`` / ``next_window_indices`` / ``compact``: shapes, padding only on the left, the last
  index is the anchor, frames step by the stride, and ``compact`` round-trips.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from evta.data.episode import Episode, EpisodeError  # noqa: E402
from evta.data.store import episode_from_bytes, episode_to_bytes  # noqa: E402
from evta.data.windows import (  # noqa: E402
    PAD,
    compact,
    eval_anchors,
    next_window_indices,
    reversed_anchors,
    window_indices,
)

FAST = settings(max_examples=60, deadline=None)


# ---------------------------------------------------------------------------------------------- episodes
@st.composite
def valid_episodes(draw) -> dict:
    """Keyword arguments of a valid Episode (1-3 observation keys, images and/or vectors)."""
    frames = draw(st.integers(1, 8))
    n_images, n_vectors = draw(st.tuples(st.integers(0, 2), st.integers(0, 2)).filter(lambda t: sum(t) > 0))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    obs = {}
    for i in range(n_images):
        h, w = draw(st.integers(1, 6)), draw(st.integers(1, 6))
        obs[f"cam{i}"] = rng.integers(0, 256, (frames, h, w, 3), dtype=np.uint8)
    for i in range(n_vectors):
        d = draw(st.integers(1, 5))
        obs[f"vec{i}"] = (rng.standard_normal((frames, d)) * draw(st.sampled_from([1e-3, 1.0, 1e6]))).astype(np.float32)
    success = draw(st.booleans())
    target = 1.0 if success else draw(st.one_of(st.none(), st.floats(0.0, 1.0, exclude_max=True)))
    actions = None
    if draw(st.booleans()):
        actions = rng.standard_normal((frames - 1, draw(st.integers(1, 3)))).astype(np.float32)
    task = draw(st.text(min_size=1, max_size=20).filter(lambda s: s.strip()))
    return dict(task=task, observations=obs, success=success, target=target, actions=actions,
                name=draw(st.one_of(st.none(), st.just("walk-3"))))


@FAST
@given(valid_episodes())
def test_valid_episodes_are_accepted_and_round_trip(fields):
    ep = Episode(**fields)
    assert ep.num_frames == next(iter(fields["observations"].values())).shape[0]
    assert ep.target == (1.0 if ep.success else (fields["target"] or 0.0))
    assert set(ep.image_keys) | set(ep.vector_keys) == set(fields["observations"])
    back = episode_from_bytes(episode_to_bytes(ep), "round trip")
    assert back.spec() == ep.spec() and back.task == ep.task and back.target == ep.target
    assert all(np.array_equal(back.observations[k], v) for k, v in ep.observations.items())
    rev = ep.reversed()
    assert all(np.array_equal(rev.observations[k][::-1], v) for k, v in ep.observations.items())


def _first_key(fields, kind):
    keys = [k for k in fields["observations"] if k.startswith(kind)]
    return keys[0] if keys else None


def corrupt(fields: dict, how: str, data) -> tuple[dict, str] | None:
    """Apply one corruption; return the broken fields and the field name the error must name (None: n/a)."""
    f = dict(fields, observations=dict(fields["observations"]))
    obs = f["observations"]
    vec, cam = _first_key(f, "vec"), _first_key(f, "cam")
    if how == "nan" and vec:
        arr = obs[vec].copy()
        arr[data.draw(st.integers(0, arr.shape[0] - 1)), data.draw(st.integers(0, arr.shape[1] - 1))] = \
            data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        obs[vec] = arr
        return f, f"observations[{vec!r}]"
    if how == "vector dtype" and vec:
        with np.errstate(over="ignore", invalid="ignore"):  # float16 overflows to inf: still the wrong dtype
            obs[vec] = obs[vec].astype(data.draw(st.sampled_from([np.float64, np.float16, np.int32])))
        return f, f"observations[{vec!r}]"
    if how == "image dtype" and cam:
        obs[cam] = obs[cam].astype(data.draw(st.sampled_from([np.float32, np.int16, np.uint16])))
        return f, f"observations[{cam!r}]"
    if how == "channels" and cam:
        obs[cam] = np.zeros(obs[cam].shape[:3] + (data.draw(st.sampled_from([1, 2, 4])),), np.uint8)
        return f, f"observations[{cam!r}]"
    if how == "ragged":
        keys = list(obs)
        extra = data.draw(st.integers(1, 3))
        frames = obs[keys[0]].shape[0] + extra
        obs["zz_ragged"] = np.zeros((frames, 2), np.float32)  # added last, so the error names it
        return f, "observations['zz_ragged']"
    if how == "rank":
        obs["bad_rank"] = np.zeros((obs[next(iter(obs))].shape[0],) + (1,) * data.draw(st.sampled_from([0, 2, 4])),
                                   np.float32)
        return f, "observations['bad_rank']"
    if how == "task":
        f["task"] = data.draw(st.sampled_from(["", "  ", "\t\n", None, 3]))
        return f, "task"
    if how == "success":
        f["success"] = data.draw(st.sampled_from([None, "yes", 1, 0.0]))
        return f, "success"
    if how == "target range":
        f["success"] = False
        f["target"] = data.draw(st.one_of(st.floats(max_value=-1e-9), st.floats(min_value=1.0 + 1e-9),
                                          st.just(float("nan"))))
        return f, "target"
    if how == "soft success":
        f["success"], f["target"] = True, data.draw(st.floats(0.0, 1.0, exclude_max=True))
        return f, "target"
    if how == "actions":
        frames = obs[next(iter(obs))].shape[0]
        f["actions"] = np.zeros((frames - 1 + data.draw(st.sampled_from([-1, 1, 2])), 2), np.float32) \
            if frames > 1 else np.zeros((3, 2), np.float32)
        return f, "actions"
    if how == "frame_skip":
        f["frame_skip"] = data.draw(st.sampled_from([0, -2, 1.5, "2"]))
        return f, "frame_skip"
    return None


CORRUPTIONS = ["nan", "vector dtype", "image dtype", "channels", "ragged", "rank", "task", "success",
               "target range", "soft success", "actions", "frame_skip"]


@settings(max_examples=150, deadline=None)
@given(valid_episodes(), st.sampled_from(CORRUPTIONS), st.data())
def test_any_single_corruption_is_rejected_naming_the_field(fields, how, data):
    broken = corrupt(fields, how, data)
    hypothesis.assume(broken is not None)
    broken_fields, field = broken
    with pytest.raises(EpisodeError) as info:
        Episode(**broken_fields)
    message = str(info.value)
    assert f"field {field!r}" in message, (how, message)
    if fields["name"]:
        assert "'walk-3'" in message


@FAST
@given(valid_episodes())
def test_a_valid_episode_mutated_after_construction_fails_validate(fields):
    """validate() is the one place: calling it again on a mutated episode catches the mutation."""
    ep = Episode(**fields)
    ep2 = dataclasses.replace(ep)  # re-validates
    ep2.observations = {k: v.astype(np.float64) if v.ndim == 2 else v.astype(np.float32)
                        for k, v in ep2.observations.items()}
    with pytest.raises(EpisodeError, match=re.escape("observations['")):
        ep2.validate()


# ---------------------------------------------------------------------------------------------- windows
anchors_st = st.lists(st.integers(0, 60), min_size=1, max_size=20)


@FAST
@given(anchors_st, st.integers(1, 8), st.integers(1, 4))
def test_window_indices(anchors, window, stride):
    idx = window_indices(np.array(anchors), window, stride)
    assert idx.shape == (len(anchors), window) and idx.dtype == np.int64
    assert np.array_equal(idx[:, -1], anchors)  # the last index is the anchor
    for row, a in zip(idx, anchors):
        valid = row != PAD
        # padding only on the left: once a real frame appears, every later one is real
        assert np.all(np.diff(valid.astype(int)) >= 0)
        assert valid.sum() == min(window, a // stride + 1)
        real = row[valid]
        assert np.all(np.diff(real) == stride) and real.min() >= 0
        assert np.all(row[~valid] == PAD)


@FAST
@given(anchors_st, st.integers(1, 8), st.integers(1, 4), st.integers(0, 30))
def test_next_window_indices(anchors, window, stride, extra):
    last = max(anchors) + extra
    anchors = np.array(anchors)
    nxt = next_window_indices(anchors, last, window, stride)
    assert nxt.shape == (len(anchors), window + 1)
    assert np.array_equal(nxt[:, :window], window_indices(anchors, window, stride))  # x_t⁺ = x_t + one frame
    assert np.array_equal(nxt[:, -1], np.minimum(anchors + stride, last))
    assert nxt.max() <= last
    shifted = next_window_indices(anchors, last, window, stride, shifted=True)
    assert shifted.shape == (len(anchors), window)
    assert np.array_equal(shifted, window_indices(np.minimum(anchors + stride, last), window, stride))


@FAST
@given(st.lists(anchors_st, min_size=1, max_size=4), st.integers(1, 8), st.integers(1, 4))
def test_compact_round_trips(anchor_sets, window, stride):
    idx = np.concatenate([window_indices(np.array(a), window, stride) for a in anchor_sets])
    unique, local = compact(idx)
    assert local.shape == idx.shape
    assert np.all(np.diff(unique) > 0)  # each frame once, sorted
    assert set(unique.tolist()) == set(idx[idx != PAD].tolist())
    assert np.array_equal(local == PAD, idx == PAD)
    assert np.array_equal(unique[local[local != PAD]], idx[idx != PAD])  # gather reproduces the windows
    assert local.max(initial=-1) < len(unique)


@FAST
@given(st.integers(1, 80), st.integers(1, 10))
def test_eval_and_reversed_anchors(num_frames, every):
    fwd = eval_anchors(num_frames, every)
    assert np.all(fwd % every == 0) and np.all((fwd >= every) & (fwd < num_frames - 1))
    rev = reversed_anchors(num_frames, every)
    assert np.array_equal(rev, (num_frames - 1) - fwd[::-1])
    assert np.all((rev >= 0) & (rev <= num_frames - 1))
