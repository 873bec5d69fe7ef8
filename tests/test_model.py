"""The small backbone: per-frame cache equals window-by-window scoring; save/load; protocol checks."""

import numpy as np
import pytest
import torch

from evta import Episode
from evta.data.windows import index_stride, window_indices
from evta.models.base import CheckpointError
from evta.models.reward_model import ModelConfig, RewardModel


def _episode(frames=23, size=32, seed=0, frame_skip=1):
    """MetaWorld-like: two cameras, the full state and its first four values as ``proprio``."""
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(frames, 39)).astype(np.float32)
    return Episode(task="push the puck to the goal", frame_skip=frame_skip, success=bool(seed % 2),
                   observations={"corner": rng.integers(0, 255, (frames, size, size, 3), dtype=np.uint8),
                                 "gripperPOV": rng.integers(0, 255, (frames, size, size, 3), dtype=np.uint8),
                                 "state": state, "proprio": state[:, :4].copy()})


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return RewardModel.for_episodes([_episode()], text_encoder="hash", d_model=32, n_layers=1).eval()


def _window_by_window(model, ep):
    idx = window_indices(np.arange(ep.num_frames), model.window, index_stride(model.stride, ep.frame_skip))
    out = []
    with torch.no_grad():
        for row in idx:
            frames = {k: torch.from_numpy(np.where(row[:, None, None, None] >= 0, ep.observations[k][np.maximum(row, 0)], 0)
                                          if ep.observations[k].ndim == 4 else
                                          np.where(row[:, None] >= 0, ep.observations[k][np.maximum(row, 0)], 0))
                      for k in model.observation_keys}
            feats = model.encode_frames(frames)[None]
            out.append(float(model.score_features([ep.task], feats, torch.from_numpy(row >= 0)[None])))
    return np.array(out)


def test_cached_prediction_equals_window_by_window(model):
    ep = _episode()
    p = model.predict(ep)
    assert p.shape == (ep.num_frames,)
    assert np.all((p > 0) & (p < 1))
    np.testing.assert_allclose(p, _window_by_window(model, ep), atol=1e-5)


def test_padding_is_masked_not_a_black_frame(model):
    ep = _episode()
    black = Episode(task=ep.task, success=ep.success, observations={
        k: np.concatenate([np.zeros((8,) + v.shape[1:], v.dtype), v]) for k, v in ep.observations.items()})
    # frame 0 of ep with 4 padded slots vs frame 8 of black (4 real all-zero frames before it) differ
    assert abs(model.predict(ep)[0] - model.predict(black)[8]) > 1e-4


def test_save_load_round_trip_and_protocol(model, tmp_path):
    ep = _episode(seed=1)
    model.save_pretrained(tmp_path / "m")
    loaded = RewardModel.from_pretrained(tmp_path / "m", expect={"window": 5, "stride": 2})
    np.testing.assert_array_equal(model.predict(ep), loaded.predict(ep))
    with pytest.raises(CheckpointError, match="protocol mismatch on 'stride'"):
        RewardModel.from_pretrained(tmp_path / "m", expect={"stride": 4})


def test_frame_skip_uses_stored_stride(model):
    ep = _episode(frame_skip=2)
    idx = window_indices(np.arange(ep.num_frames), 5, 1)
    p = model.predict(ep)
    with torch.no_grad():
        direct = model.score_windows(ep.task, ep.observations, idx).numpy()
    np.testing.assert_allclose(p, direct, atol=1e-6)


def test_episode_that_does_not_match_the_model_is_refused(model):
    ep = _episode(size=16)
    with pytest.raises(ValueError, match=r"observations\['corner'\].*trained on \[32, 32, 3\]"):
        model.predict(ep)
    state_only = Episode(task="t", success=False, observations={"state": np.zeros((3, 39), np.float32)})
    with pytest.raises(ValueError, match="'corner'"):
        model.predict(state_only)


def test_config_validation():
    with pytest.raises(ValueError, match="obs_spec"):
        ModelConfig(obs_spec={})
    with pytest.raises(ValueError, match="text_encoder"):
        ModelConfig(obs_spec={"s": {"kind": "vector", "shape": [2]}}, text_encoder="bert")
