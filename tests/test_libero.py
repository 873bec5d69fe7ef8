"""LIBERO adapter: the paper's horizons, image flip, observation mapping, and the clear error without LIBERO."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from evta.envs import libero


def test_paper_horizons_and_aliases():
    assert [libero.horizon(s) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] == \
        [240, 240, 320, 480]
    assert libero.horizon("LIBERO-Long") == 480 and libero.horizon("goal") == 320
    assert libero.suite_name("libero_long") == "libero_10"
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero_90'"):
        libero.horizon("libero_90")


def test_flip_rotates_180_degrees():
    image = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    flipped = libero.flip_image(image)
    assert flipped[0, 0].tolist() == image[-1, -1].tolist() and flipped[-1, 0].tolist() == image[0, -1].tolist()
    np.testing.assert_array_equal(libero.flip_image(flipped), image)
    batch = np.stack([image, image + 1])
    np.testing.assert_array_equal(libero.flip_image(batch)[1], flipped + 1)


def test_quat2axisangle():
    np.testing.assert_allclose(libero.quat2axisangle([0, 0, 0, 1]), 0)
    s = np.sin(np.pi / 4)
    np.testing.assert_allclose(libero.quat2axisangle([0, 0, s, np.cos(np.pi / 4)]), [0, 0, np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(libero.quat2axisangle([1, 0, 0, 0]), [np.pi, 0, 0], atol=1e-6)


def raw_obs(rng):
    """An observation dict as LIBERO's OffScreenRenderEnv returns it."""
    return {"agentview_image": rng.integers(0, 256, (128, 128, 3), dtype=np.uint8),
            "robot0_eye_in_hand_image": rng.integers(0, 256, (128, 128, 3), dtype=np.uint8),
            "robot0_eef_pos": np.array([0.1, -0.2, 1.0]), "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            "robot0_gripper_qpos": np.array([0.04, -0.04]), "robot0_joint_pos": np.zeros(7)}


def test_map_observation():
    raw = raw_obs(np.random.default_rng(0))
    obs = libero.map_observation(raw)
    assert set(obs) == {"main", "wrist", "state", "proprio"}
    np.testing.assert_array_equal(obs["main"], raw["agentview_image"][::-1, ::-1])
    np.testing.assert_array_equal(obs["wrist"], raw["robot0_eye_in_hand_image"][::-1, ::-1])
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (8,)
    np.testing.assert_allclose(obs["state"], [0.1, -0.2, 1.0, 0, 0, 0, 0.04, -0.04], atol=1e-6)
    np.testing.assert_array_equal(obs["proprio"], obs["state"])  # all of it is the robot's own state
    assert obs["proprio"].dtype == np.float32 and not np.shares_memory(obs["proprio"], obs["state"])
    np.testing.assert_array_equal(libero.map_observation(raw, flip=False)["main"], raw["agentview_image"])
    stacked = libero.stack_observations([obs, obs])
    assert stacked["main"].shape == (2, 128, 128, 3) and stacked["state"].shape == (2, 8)
    assert stacked["proprio"].shape == (2, 8)
    del raw["robot0_eef_quat"]
    with pytest.raises(KeyError, match="robot0_eef_quat"):
        libero.map_observation(raw)


class FakeLiberoEnv:
    """What :func:`libero.rollout` uses of a LiberoEnv, over raw observations as LIBERO returns them."""

    suite, task_id, seed, task = "libero_goal", 3, 0, "put the bowl on the plate"

    def __init__(self, steps=4):
        self.rng, self.steps, self.t = np.random.default_rng(1), steps, 0

    def reset(self, init_index=0):
        self.t = 0
        return libero.map_observation(raw_obs(self.rng))

    def step(self, action):
        self.t += 1
        return libero.map_observation(raw_obs(self.rng)), self.t == self.steps, self.t == self.steps


def test_rollout_episodes_are_read_by_every_observation_set():
    from evta.data.observations import select_keys

    episode = libero.rollout(FakeLiberoEnv(), lambda obs, task: np.zeros(7))
    assert episode.success and episode.num_frames == 5
    spec = episode.spec()
    assert spec["proprio"] == {"kind": "vector", "shape": [8]}
    assert select_keys(spec) == ["main", "proprio", "wrist"]  # the default, cameras+proprio
    assert select_keys(spec, "cameras") == ["main", "wrist"]
    assert select_keys(spec, "privileged") == ["main", "proprio", "state", "wrist"]


def test_config_written_so_import_never_prompts(tmp_path, monkeypatch):
    monkeypatch.delenv("LIBERO_CONFIG_PATH", raising=False)
    pkg = tmp_path / "site" / "libero" / "libero"
    path = libero.ensure_libero_config(tmp_path / "cfg", package_dir=pkg)
    text = path.read_text()
    for key in ("benchmark_root", "bddl_files", "init_states", "datasets", "assets"):
        assert f"{key}: " in text
    assert f"assets: {pkg / 'assets'}" in text
    import os

    assert os.environ["LIBERO_CONFIG_PATH"] == str(tmp_path / "cfg")
    path.write_text("assets: /custom\n")
    libero.ensure_libero_config(tmp_path / "cfg", package_dir=pkg)  # an existing config is kept
    assert path.read_text() == "assets: /custom\n"


def test_clear_error_without_libero(tmp_path, monkeypatch):
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "empty"))
    monkeypatch.setattr(libero.importlib.util, "find_spec", lambda name, *a: None)
    with pytest.raises(libero.LiberoUnavailable, match="pip install libero"):
        libero.make_env("libero_spatial", 0)
    # a config present but the package broken or absent: still a clear error, never a prompt
    (tmp_path / "cfg").mkdir()
    (tmp_path / "cfg" / "config.yaml").write_text("assets: /nowhere\n")
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "cfg"))
    monkeypatch.setitem(sys.modules, "libero", None)
    with pytest.raises(libero.LiberoUnavailable, match="cannot be imported"):
        libero.make_env("goal", 3)
    with pytest.raises(ValueError, match="unknown LIBERO suite"):
        libero.make_env("nope", 0)
