"""The paper's HDF5 rollout layout (read, write, round trip) and LIBERO/robomimic demos, on files written here."""

from __future__ import annotations

import json

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from evta import Episode  # noqa: E402
from evta.data.io import FormatError  # noqa: E402
from evta.data.io.hdf5 import read_paper_hdf5, read_robomimic, write_paper_hdf5  # noqa: E402

rng = np.random.default_rng(0)


def paper_file(path, n_traj=3, length=6, float_images=False):
    """The paper's released layout, byte for byte as its loader reads it."""
    with h5py.File(path, "w") as f:
        for i in range(n_traj):
            g = f.create_group(f"traj_{i}")
            main = rng.integers(0, 256, (length + i, 16, 16, 3), dtype=np.uint8)
            g.create_dataset("obs_main_images", data=main / 255.0 if float_images else main)
            g.create_dataset("obs_wrist_images", data=rng.integers(0, 256, (length + i, 8, 8, 3), dtype=np.uint8))
            success = i % 2 == 0
            rewards = np.zeros(length + i, np.float32)
            rewards[-1] = 1.0 if success else 0.3
            g.create_dataset("rewards", data=rewards)
            dones = np.zeros(length + i, bool)
            dones[-1] = True
            g.create_dataset("dones", data=dones)
            g.create_dataset("actions", data=rng.normal(size=(length + i, 7)).astype(np.float32))
            g.attrs["success"] = success
            g.attrs["task_index"] = 0
            g.attrs["task_prompt"] = "put the bowl on the plate"


def test_read_paper_layout(tmp_path):
    path = tmp_path / "put_the_bowl_on_the_plate_data.hdf5"
    paper_file(path)
    episodes = list(read_paper_hdf5(path))
    assert [e.success for e in episodes] == [True, False, True]
    assert [e.target for e in episodes] == [1.0, pytest.approx(0.3), 1.0]
    with h5py.File(path) as f:
        for i, e in enumerate(episodes):
            np.testing.assert_array_equal(e.observations["main"], f[f"traj_{i}/obs_main_images"][()])
            np.testing.assert_array_equal(e.observations["wrist"], f[f"traj_{i}/obs_wrist_images"][()])
            np.testing.assert_array_equal(e.actions, f[f"traj_{i}/actions"][:-1])
            assert e.task == "put the bowl on the plate" and e.meta["traj_key"] == f"traj_{i}"


def test_float_images_and_directory(tmp_path):
    paper_file(tmp_path / "a_data.hdf5", float_images=True)
    (tmp_path / "sub").mkdir()
    paper_file(tmp_path / "sub" / "b_data.hdf5", n_traj=1)
    episodes = list(read_paper_hdf5(tmp_path, camera_map={"main": "corner"}))
    assert len(episodes) == 4
    assert episodes[0].observations["corner"].dtype == np.uint8 and "main" not in episodes[0].observations


def make_episodes():
    out = []
    for i in range(3):
        n = 5 + i
        success = i != 1
        out.append(Episode(
            task=["push", "reach"][i % 2],
            observations={"corner": rng.integers(0, 256, (n, 12, 12, 3), dtype=np.uint8),
                          "gripperPOV": rng.integers(0, 256, (n, 12, 12, 3), dtype=np.uint8),
                          "state": rng.normal(size=(n, 5)).astype(np.float32)},
            success=success, target=1.0 if success else 0.25,
            actions=rng.normal(size=(n - 1, 4)).astype(np.float32), meta={"seed": i}, name=f"run/{i}"))
    return out


def test_write_then_read_round_trip(tmp_path):
    episodes = make_episodes()
    path = tmp_path / "out.hdf5"
    assert write_paper_hdf5(episodes, path) == 3
    with h5py.File(path) as f:  # the paper's names for the two cameras
        g = f["traj_0"]
        assert {"obs_main_images", "obs_wrist_images", "obs_state", "rewards", "dones", "actions"} <= set(g)
        assert g["rewards"][-1] == 1.0 and g["dones"][-1] and not g["dones"][0]
        assert g["actions"].shape == (5, 4) and not g["actions"][-1].any()
        assert g.attrs["task_prompt"] == "push" and bool(g.attrs["success"])
        assert f["traj_1"].attrs["task_index"] == 1
    back = list(read_paper_hdf5(path))
    for a, b in zip(episodes, back):
        assert a.observations.keys() == b.observations.keys()
        for k in a.observations:
            np.testing.assert_array_equal(a.observations[k], b.observations[k])
        np.testing.assert_array_equal(a.actions, b.actions)
        assert (a.task, a.success, a.target, a.name, a.meta["seed"]) == (b.task, b.success, b.target, b.name,
                                                                            b.meta["seed"])
    # and the file read back writes the same file again
    again = tmp_path / "again.hdf5"
    write_paper_hdf5(back, again)
    with h5py.File(path) as f, h5py.File(again) as g:
        for name in f:
            for ds in f[name]:
                np.testing.assert_array_equal(f[name][ds][()], g[name][ds][()])


def test_paper_file_round_trip(tmp_path):
    src = tmp_path / "src.hdf5"
    paper_file(src)
    dst = tmp_path / "dst.hdf5"
    write_paper_hdf5(read_paper_hdf5(src), dst)
    with h5py.File(src) as f, h5py.File(dst) as g:
        for name in f:
            for ds in ("obs_main_images", "obs_wrist_images", "rewards", "dones"):
                np.testing.assert_array_equal(f[name][ds][()], g[name][ds][()])
            np.testing.assert_array_equal(f[name]["actions"][:-1], g[name]["actions"][:-1])


def test_malformed_paper_files_name_file_traj_field(tmp_path):
    path = tmp_path / "bad.hdf5"
    paper_file(path, n_traj=2)
    with h5py.File(path, "a") as f:
        del f["traj_1/obs_wrist_images"]
        f["traj_1"].create_dataset("obs_wrist_images", data=np.zeros((3, 8, 8, 3), np.uint8))
    it = read_paper_hdf5(path)
    next(it)
    with pytest.raises(FormatError, match=r"bad\.hdf5 traj_1: .*observations\['wrist'\]"):
        next(it)
    with h5py.File(path, "a") as f:
        f["traj_0/rewards"][-1] = 0.5
    with pytest.raises(FormatError, match=r"bad\.hdf5 traj_0: field 'rewards'"):
        next(read_paper_hdf5(path))
    with h5py.File(tmp_path / "empty.hdf5", "w") as f:
        f.create_group("something")
    with pytest.raises(FormatError, match="no traj_<i> groups"):
        next(read_paper_hdf5(tmp_path / "empty.hdf5"))


def libero_file(path, n_demo=2, length=8, success_at=None):
    """LIBERO's demo layout: data/demo_<i>/obs/{agentview_rgb, eye_in_hand_rgb, ...}, JSON attrs on data."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Tabletop_Manipulation",
                                             "env_kwargs": {}})
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation",
                                                 "domain_name": "robosuite",
                                                 "language_instruction": "put the bowl on the plate"})
        data.attrs["total"] = n_demo * length
        for i in range(n_demo):
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = length
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=rng.integers(0, 256, (length, 16, 16, 3), dtype=np.uint8))
            obs.create_dataset("eye_in_hand_rgb", data=rng.integers(0, 256, (length, 16, 16, 3), dtype=np.uint8))
            obs.create_dataset("ee_pos", data=rng.normal(size=(length, 3)))
            obs.create_dataset("gripper_states", data=rng.normal(size=(length, 2)))
            g.create_dataset("actions", data=rng.normal(size=(length, 7)))
            rewards = np.zeros(length)
            dones = np.zeros(length)
            rewards[success_at if success_at is not None else -1] = 1
            dones[-1] = 1
            g.create_dataset("rewards", data=rewards)
            g.create_dataset("dones", data=dones)
            g.create_dataset("states", data=rng.normal(size=(length, 40)))


def test_read_libero_demos_flipped(tmp_path):
    path = tmp_path / "put_the_bowl_on_the_plate_demo.hdf5"
    libero_file(path)
    episodes = list(read_robomimic(path))
    assert len(episodes) == 2 and all(e.success for e in episodes)
    e = episodes[0]
    assert e.task == "put the bowl on the plate"
    assert set(e.observations) == {"main", "wrist", "ee_pos", "gripper_states"}
    with h5py.File(path) as f:
        raw = f["data/demo_0/obs/agentview_rgb"][()]
        np.testing.assert_array_equal(e.observations["main"], raw[:, ::-1, ::-1])
        np.testing.assert_array_equal(e.actions, f["data/demo_0/actions"][:-1].astype(np.float32))
    unflipped = next(read_robomimic(path, flip=False, camera_map={"agentview_rgb": "corner"}))
    np.testing.assert_array_equal(unflipped.observations["corner"], raw)


def test_libero_truncates_at_first_success(tmp_path):
    path = tmp_path / "demo.hdf5"
    libero_file(path, n_demo=1, length=10, success_at=5)
    [e] = list(read_robomimic(path))
    assert e.num_frames == 7 and e.actions.shape == (6, 7)  # reward at step 5 is earned by observation 6
    [full] = list(read_robomimic(path, truncate_at_success=False))
    assert full.num_frames == 10


def test_robomimic_next_obs_closes_episode(tmp_path):
    path = tmp_path / "lift.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "Lift", "type": 1, "env_kwargs": {}})
        g = data.create_group("demo_0")
        imgs = rng.integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)
        nxt = rng.integers(0, 256, (5, 8, 8, 3), dtype=np.uint8)
        g.create_group("obs").create_dataset("agentview_image", data=imgs)
        g.create_group("next_obs").create_dataset("agentview_image", data=nxt)
        g.create_dataset("actions", data=rng.normal(size=(5, 7)))
    [e] = list(read_robomimic(path, task="lift the cube"))
    assert e.num_frames == 6 and e.actions.shape == (5, 7) and e.task == "lift the cube"
    np.testing.assert_array_equal(e.observations["main"][-1], nxt[-1])  # robomimic is not flipped
    with h5py.File(path, "a") as f:
        del f["data/demo_0/actions"]
    with pytest.raises(FormatError, match=r"lift\.hdf5 data/demo_0: field 'actions' missing"):
        next(read_robomimic(path))


def test_cli_import_export_round_trip(tmp_path):
    from evta.cli import main
    from evta.data.store import open_store

    src = tmp_path / "rollouts.hdf5"
    paper_file(src)
    store = tmp_path / "store"
    assert main(["import", "--format", "hdf5", str(src), "--out", str(store)]) == 0
    libero_file(tmp_path / "demo.hdf5")
    assert main(["import", "--format", "robomimic", str(tmp_path / "demo.hdf5"), "--out", str(store),
                 "--keys", "main", "wrist", "--round", "1"]) == 0
    s = open_store(store)
    assert len(s) == 5 and s.select(round=1) == [3, 4]
    out = tmp_path / "export.hdf5"
    assert main(["export", "--store", str(store), "--out", str(out), "--round", "1"]) == 0
    back = list(read_paper_hdf5(out))
    assert len(back) == 2 and all(e.success for e in back)
    np.testing.assert_array_equal(back[0].observations["main"], s[3].observations["main"])
    assert main(["export", "--store", str(tmp_path / "nostore"), "--out", str(out)]) == 1
    # importing the same files again adds nothing; a source that fails leaves no store
    assert main(["import", "--format", "hdf5", str(src), "--out", str(store)]) == 0
    assert main(["import", "--format", "robomimic", str(tmp_path / "demo.hdf5"), "--out", str(store),
                 "--keys", "main", "wrist"]) == 0
    assert len(open_store(store)) == 5
    (tmp_path / "empty.hdf5").write_bytes(b"")
    assert main(["import", "--format", "hdf5", str(tmp_path / "empty.hdf5"), "--out", str(tmp_path / "s2")]) == 1
    assert not (tmp_path / "s2").exists()


def test_export_refuses_what_the_authors_loader_misreads(tmp_path):
    """One camera -> KeyError obs_wrist_images there, state only -> obs_main_images, frame_skip 2 -> windows
    twice as long in time: refused with the reason, nothing written (an old file stays), unless overridden."""
    from evta.data.io.hdf5 import IncompatibleExport

    good = make_episodes()
    n = 5
    one_camera = Episode(task="push", observations={"corner": rng.integers(0, 256, (n, 12, 12, 3), dtype=np.uint8)},
                         success=True, name="one-cam")
    state_only = Episode(task="push", observations={"state": rng.normal(size=(n, 3)).astype(np.float32)},
                         success=False, target=0.0)
    skipped = Episode(task="push", observations=dict(good[0].observations), success=True, frame_skip=2)
    path = tmp_path / "out.hdf5"
    path.write_bytes(b"an older export")
    cases = [(one_camera, r"no camera is written as obs_wrist_images .*\['corner'\] are written as "
                          r"\['obs_main_images'\]"),
             (state_only, r"no camera is written as obs_main_images or obs_wrist_images"),
             (skipped, r"frame_skip 2: one frame every 2 env steps.*2x the time")]
    for episode, reason in cases:
        with pytest.raises(IncompatibleExport, match=r"episode 2 .*the paper authors' loader would misread out\.hdf5: "
                                                     + reason + r".*allow_incompatible=True"):
            write_paper_hdf5([*good[:2], episode], path)
        assert path.read_bytes() == b"an older export"
        assert [p.name for p in tmp_path.iterdir()] == ["out.hdf5"]  # no temp file left either
    # the override writes them for evta's reader, which restores its own keys and frame_skip
    write_paper_hdf5([one_camera], path, allow_incompatible=True)
    with h5py.File(path) as f:
        assert set(f["traj_0"]) == {"obs_main_images", "rewards", "dones"}
    assert list(read_paper_hdf5(path))[0].observations.keys() == {"corner"}
    assert write_paper_hdf5([*good, skipped], path, allow_incompatible=True) == 4
    back = list(read_paper_hdf5(path))
    assert back[3].frame_skip == 2 and [e.frame_skip for e in back[:3]] == [1, 1, 1]
    with pytest.raises(IncompatibleExport, match="obs_wrist_images"):
        write_paper_hdf5(good, path, key_map={"corner": "main"})  # gripperPOV is not named wrist


def test_override_keeps_one_action_row_per_frame(tmp_path):
    """A frame-skip-2 episode keeps an action per env step (8 for 5 frames, 7 when the env ended it off the
    grid): the override writes one row per frame beside dones (5,), each the 2 env steps to the next frame."""
    n = 5
    images = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
    episodes = [Episode(task="push", observations={"corner": images, "gripperPOV": images[:, ::-1].copy()},
                        success=i == 0, frame_skip=2, name=f"ep{i}",
                        actions=np.arange(steps * 4, dtype=np.float32).reshape(steps, 4) / 7)
                for i, steps in enumerate((8, 7))]
    path = tmp_path / "skip.hdf5"
    assert write_paper_hdf5(episodes, path, allow_incompatible=True) == 2
    with h5py.File(path) as f:
        for i, episode in enumerate(episodes):
            group = f[f"traj_{i}"]
            assert group["dones"].shape == (n,) and group["rewards"].shape == (n,)
            assert group["actions"].shape == (n, 8) and group["obs_main_images"].shape[0] == n
            assert group["actions"].attrs["env_steps_per_row"] == 2
            assert group["actions"].attrs["env_steps"] == len(episode.actions)
            np.testing.assert_array_equal(group["actions"][0], episode.actions[:2].reshape(-1))
            np.testing.assert_array_equal(group["actions"][n - 1], np.zeros(8))
        np.testing.assert_array_equal(f["traj_1"]["actions"][3], np.concatenate([episodes[1].actions[6], [0] * 4]))
    back = list(read_paper_hdf5(path))
    for episode, original in zip(back, episodes):
        assert episode.frame_skip == 2
        np.testing.assert_array_equal(episode.actions, original.actions)
    odd = Episode(task="push", observations={"corner": images, "gripperPOV": images}, success=True, frame_skip=2,
                  actions=np.zeros((3, 4), np.float32), name="odd")
    path.write_bytes(b"an older export")
    with pytest.raises(ValueError, match=r"episode 0 \('odd'\): field 'actions': 3 actions for 5 frames stored "
                                         r"every 2 env steps"):
        write_paper_hdf5([odd], path, allow_incompatible=True)
    assert path.read_bytes() == b"an older export"


def test_cli_export_refusal_and_override(tmp_path, capsys):
    from evta.cli import main
    from evta.data.store import EpisodeStore

    store = tmp_path / "store"
    EpisodeStore(store).append(Episode(task="push", success=True, observations={
        "corner": rng.integers(0, 256, (4, 8, 8, 3), dtype=np.uint8)}))
    out = tmp_path / "export.hdf5"
    assert main(["export", "--store", str(store), "--out", str(out)]) == 1
    assert "obs_wrist_images" in capsys.readouterr().err and not out.exists()
    assert main(["export", "--store", str(store), "--out", str(out), "--allow-incompatible"]) == 0
    assert len(list(read_paper_hdf5(out))) == 1
