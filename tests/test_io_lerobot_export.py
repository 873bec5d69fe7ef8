"""LeRobot v3.0 export: store -> LeRobot -> store round trips, and the written dataset checked against what
lerobot's own code (huggingface/lerobot, src/lerobot/datasets/) requires of it. Each check names the lerobot
file it follows."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pc = pytest.importorskip("pyarrow.compute")
av = pytest.importorskip("av")

from evta.data.episode import Episode  # noqa: E402
from evta.data.io import FormatError  # noqa: E402
from evta.data.io.lerobot import read_lerobot  # noqa: E402
from evta.data.io.lerobot_export import ExportError, write_lerobot  # noqa: E402
from evta.data.store import EpisodeStore, open_store  # noqa: E402

H = W = 32
FPS = 10
# Codec tolerance of the default export (H.264, crf 18, yuv444p, keyframe every 2 frames) on these frames, in
# 0-255 pixel units: measured mean |error| 1.7, worst per-frame mean 2.4, worst single pixel 73 (at the moving
# square's sharp colour edges). The bounds leave room for other encoder builds.
MEAN_ERROR_BOUND = 3.0
PIXEL_ERROR_BOUND = 96
# yuv420p (half colour resolution): measured worst per-frame mean 5.4, worst pixel 165 on these 32x32 frames.
MEAN_ERROR_BOUND_420 = 7.0

# lerobot/datasets/utils.py DatasetInfo: the fields of meta/info.json (from_dict warns about any other).
INFO_FIELDS = {"codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks",
               "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path",
               "robot_type", "splits"}
# lerobot/utils/constants.py (utils.py in older releases) DEFAULT_FEATURES: present in every dataset.
DEFAULT_FEATURES = {"timestamp": ("float32", [1]), "frame_index": ("int64", [1]), "episode_index": ("int64", [1]),
                    "index": ("int64", [1]), "task_index": ("int64", [1])}
# lerobot/datasets/compute_stats.py get_feature_stats (DEFAULT_QUANTILES 0.01 ... 0.99).
STAT_KEYS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def frames_for(episode: int, n: int, size: int = H) -> np.ndarray:
    """A colour gradient with a square moving across it, distinct per episode: smooth areas and sharp edges."""
    y, x = np.mgrid[0:size, 0:size]
    out = np.empty((n, size, size, 3), np.uint8)
    for t in range(n):
        image = np.stack([x * (240 // size), y * (240 // size), (x + y) * (120 // size) + 30 * episode], -1)
        s = (3 * t + 5 * episode) % (size - 8)
        image[s:s + 8, s:s + 8] = (250 - 40 * episode % 200, 40 + 20 * t % 200, 90)
        out[t] = np.clip(image, 0, 255)
    return out


# (task, frames, success, target, frame_skip)
SPECS = [
    ("push the puck", 12, True, 1.0, 1),
    ("open the drawer", 9, False, 0.0, 1),
    ("push the puck", 7, False, 0.37, 2),   # a soft target after augmentation; stored every 2nd step
    ("open the drawer", 1, True, 1.0, 1),   # a single frame, no action
]


def make_episode(i: int, task: str, n: int, success: bool, target: float, frame_skip: int,
                 size: int = H) -> Episode:
    rng = np.random.default_rng(i)
    return Episode(task=task, success=success, target=target, frame_skip=frame_skip,
                   observations={"corner": frames_for(i, n, size), "gripperPOV": frames_for(i + 7, n, size)[:, ::-1],
                                 "state": rng.normal(size=(n, 4)).astype(np.float32),
                                 "ee": rng.normal(size=(n, 3)).astype(np.float32)},
                   actions=rng.uniform(-1, 1, size=(n - 1, 2)).astype(np.float32),
                   meta={"policy": "noisy-expert", "seed": 100 + i}, name=f"task{i % 2}/seed{100 + i}")


def make_store(path: Path, specs=SPECS) -> EpisodeStore:
    store = EpisodeStore(path)
    for i, spec in enumerate(specs):
        store.append(make_episode(i, *spec), source="test", policy="noisy-expert", round=1, seed=100 + i)
    return store


def export(tmp_path: Path, **options) -> tuple[EpisodeStore, Path]:
    store = make_store(tmp_path / "store")
    root = tmp_path / "lerobot"
    write_lerobot(iter(store), root, **options)
    return store, root


def load(root: Path, name: str) -> dict:
    return json.loads((root / "meta" / name).read_text())


def episode_rows(root: Path) -> list[dict]:
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    return [row for f in files for row in pq.read_table(f).to_pylist()]


def data_table(root: Path):
    return pa.concat_tables([pq.read_table(f) for f in sorted((root / "data").glob("chunk-*/file-*.parquet"))])


def frame_errors(decoded: np.ndarray, source: np.ndarray) -> tuple[float, int]:
    diff = np.abs(decoded.astype(np.int16) - source.astype(np.int16))
    return float(diff.mean(axis=(1, 2, 3)).max()), int(diff.max())


# ---------------------------------------------------------------------------------------------- round trip
@pytest.mark.parametrize("version", ["3.0", "2.1"])
def test_round_trip_store_lerobot_store(tmp_path, capsys, version):
    from evta.cli import main

    store = make_store(tmp_path / "store")
    root = tmp_path / "lerobot"
    assert main(["export", "--format", "lerobot", "--store", str(store.root), "--out", str(root),
                 "--lerobot-version", version]) == 0
    assert f"4 episodes (29 frames, 2 tasks) from {store.root} to {root} as a LeRobot v{version} dataset" in \
        capsys.readouterr().out
    assert json.loads((root / "meta" / "info.json").read_text())["codebase_version"] == f"v{version}"
    back = tmp_path / "back"
    assert main(["import", "--format", "lerobot", str(root), "--out", str(back)]) == 0
    imported = open_store(back)
    assert len(imported) == len(store)
    for original, episode in zip(store, imported):
        assert episode.task == original.task
        assert episode.success == original.success
        assert episode.target == original.target
        assert episode.frame_skip == original.frame_skip
        assert episode.num_frames == original.num_frames
        assert episode.name == original.name
        assert set(episode.observations) == set(original.observations)
        for key in ("state", "ee"):
            np.testing.assert_array_equal(episode.observations[key], original.observations[key])
        if original.num_frames > 1:
            np.testing.assert_array_equal(episode.actions, original.actions)
        for key in ("corner", "gripperPOV"):
            mean_err, max_err = frame_errors(episode.observations[key], original.observations[key])
            assert mean_err < MEAN_ERROR_BOUND and max_err < PIXEL_ERROR_BOUND, (key, mean_err, max_err)
        # evta's own metadata comes back, with the import's provenance on top
        assert episode.meta["policy"] == "noisy-expert" and episode.meta["seed"] == original.meta["seed"]
        assert episode.meta["source"] == "import:lerobot" and episode.meta["dataset"] == str(root.resolve())
    assert [r["success"] for r in imported.records] == [s[2] for s in SPECS]


def test_v21_layout_for_2x_readers(tmp_path):
    """lerobot 2.1 (lerobot/common/datasets/utils.py): one data file and one video per episode at the info.json
    templates, meta/episodes.jsonl, episodes_stats.jsonl and tasks.jsonl one JSON object a line."""
    store, root = export(tmp_path, version="2.1")
    info = load(root, "info.json")
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert info["video_path"] == "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["total_videos"],
            info["total_chunks"]) == (4, 29, 2, 8, 1)
    lines = (root / "meta" / "episodes.jsonl").read_text().splitlines()
    rows = [json.loads(line) for line in lines]
    assert [(r["episode_index"], r["tasks"], r["length"]) for r in rows] == \
        [(i, [task], n) for i, (task, n, *_) in enumerate(SPECS)]
    assert [r["evta/target"] for r in rows] == [s[3] for s in SPECS]
    tasks = [json.loads(line) for line in (root / "meta" / "tasks.jsonl").read_text().splitlines()]
    assert tasks == [{"task_index": 0, "task": "push the puck"}, {"task_index": 1, "task": "open the drawer"}]
    stats = [json.loads(line) for line in (root / "meta" / "episodes_stats.jsonl").read_text().splitlines()]
    assert [s["episode_index"] for s in stats] == [0, 1, 2, 3]
    assert set(stats[0]["stats"]["observation.state"]) == {"min", "max", "mean", "std", "count"}
    for i, (_, n, *_) in enumerate(SPECS):
        data = pq.read_table(root / f"data/chunk-000/episode_{i:06d}.parquet")
        assert data.column("episode_index").to_pylist() == [i] * n
        assert data.column("frame_index").to_pylist() == list(range(n))
        for key in ("corner", "gripperPOV"):
            video = root / f"videos/chunk-000/observation.images.{key}/episode_{i:06d}.mp4"
            with av.open(str(video)) as container:   # each episode's video starts at 0 s
                times = [float(f.pts * f.time_base) for f in container.decode(video=0)]
            np.testing.assert_allclose(times, np.arange(n) / FPS, atol=1e-6)
    assert not (root / "meta" / "episodes").exists() and not (root / "meta" / "tasks.parquet").exists()


@pytest.mark.parametrize("version", ["3.0", "2.1"])
def test_images_in_parquet_are_exact_and_open_in_a_reader_that_decodes_parquet_images(tmp_path, version):
    """images="parquet": LeRobot's "image" dtype, lossless PNG cells in the data files, no videos. The v2.1
    layout is read here as a 2.x reader that decodes images from parquet reads it (the paper authors' VOC /
    VROC evaluation): episodes from meta/episodes.jsonl (episode_index, tasks[0]), one
    data/chunk-*/episode_*.parquet each, an image column of {bytes, path} cells."""
    import io

    from PIL import Image

    store, root = export(tmp_path, version=version, images="parquet",
                         key_map={"corner": "image", "gripperPOV": "wrist_image"})
    info = load(root, "info.json")
    assert info["video_path"] is None and not (root / "videos").exists()
    assert info["features"]["observation.images.image"]["dtype"] == "image"
    for original, episode in zip(store, read_lerobot(root, camera_map={"image": "corner",
                                                                      "wrist_image": "gripperPOV"})):
        for key in ("corner", "gripperPOV"):
            np.testing.assert_array_equal(episode.observations[key], original.observations[key])
    if version != "2.1":
        return
    files = {int(f.stem.split("_")[-1]): f for f in root.glob("data/chunk-*/episode_*.parquet")}
    rows = [json.loads(line) for line in (root / "meta" / "episodes.jsonl").read_text().splitlines()]
    assert [r["episode_index"] for r in rows] == sorted(files)
    for row, original in zip(rows, store):
        assert row["tasks"][0] == original.task
        table = pq.read_table(files[row["episode_index"]])
        cells = table.column("observation.images.image").to_pylist()
        frames = np.stack([np.asarray(Image.open(io.BytesIO(c["bytes"])).convert("RGB")) for c in cells])
        np.testing.assert_array_equal(frames, original.observations["corner"])


def test_frames_are_not_shifted(tmp_path):
    """Every decoded frame is nearest to its own source frame: a one-frame shift would be caught."""
    store, root = export(tmp_path)
    for original, episode in zip(store, read_lerobot(root)):
        src = original.observations["corner"].astype(np.int16)
        got = episode.observations["corner"].astype(np.int16)
        dist = np.abs(got[:, None] - src[None]).mean(axis=(2, 3, 4))  # [decoded, source]
        assert (dist.argmin(axis=1) == np.arange(len(src))).all()


def test_success_columns_for_other_tools(tmp_path):
    """next.success / next.done: the per-frame columns LeRobot datasets use (lerobot/envs/utils.py and the
    recorded sim datasets); reading the outcome from them gives the same labels and keeps every frame."""
    store, root = export(tmp_path)
    table = data_table(root)
    for e, original in enumerate(store):
        mask = np.asarray(table.column("episode_index").to_numpy()) == e
        done = table.column("next.done").to_numpy(zero_copy_only=False)[mask]
        success = table.column("next.success").to_numpy(zero_copy_only=False)[mask]
        assert done.tolist() == [False] * (original.num_frames - 1) + [True]
        assert success.tolist() == [False] * (original.num_frames - 1) + [original.success]
    via_column = list(read_lerobot(root, success_field="next.success"))
    assert [e.success for e in via_column] == [s[2] for s in SPECS]
    assert [e.num_frames for e in via_column] == [s[1] for s in SPECS]


def frame_skip_store(path: Path, frame_skip: int = 2) -> EpisodeStore:
    """Two episodes of 5 frames stored every ``frame_skip`` env steps with an action per env step: the first
    runs the full 4 gaps (8 actions), the second ends off the grid (7 actions: its last gap is one step)."""
    store = EpisodeStore(path)
    for i, steps in enumerate((4 * frame_skip, 4 * frame_skip - 1)):
        ep = make_episode(i, "push the puck", 5, i == 0, float(i == 0), frame_skip)
        actions = (np.arange(steps * 2, dtype=np.float32).reshape(steps, 2) + 100 * i) / 10
        store.append(Episode(task=ep.task, observations=ep.observations, success=ep.success, frame_skip=frame_skip,
                             actions=actions, name=ep.name))
    return store


def test_frame_skip_actions_are_exported_as_chunks(tmp_path, capsys):
    """Episodes stored every 2nd env step keep an action per env step: each frame's action row holds the 2 env
    steps' actions to the next frame, zero-padded, and the import gets every action back exactly."""
    from evta.cli import main

    store = frame_skip_store(tmp_path / "store")
    root = tmp_path / "lerobot"
    assert main(["export", "--format", "lerobot", "--store", str(store.root), "--out", str(root)]) == 0
    assert "left out" not in capsys.readouterr().out
    feature = load(root, "info.json")["features"]["action"]
    assert feature["shape"] == [4] and feature["names"] == ["step0.action_0", "step0.action_1", "step1.action_0",
                                                           "step1.action_1"]
    assert feature["evta"] == {"env_steps_per_frame": 2, "env_action_dim": 2}
    table = data_table(root)
    rows = np.asarray(table.column("action").to_pylist(), np.float32)
    np.testing.assert_array_equal(rows[0], np.concatenate([store[0].actions[0], store[0].actions[1]]))
    np.testing.assert_array_equal(rows[4], np.zeros(4))                     # the last frame leads nowhere
    np.testing.assert_array_equal(rows[8], np.concatenate([store[1].actions[6], [0, 0]]))  # the short gap
    assert [r["evta/action_steps"] for r in episode_rows(root)] == [8, 7]
    episodes = list(read_lerobot(root))
    assert [e.frame_skip for e in episodes] == [2, 2]
    for episode, original in zip(episodes, store):
        np.testing.assert_array_equal(episode.actions, original.actions)


def test_one_action_per_frame_beside_frame_skip_is_refused_clearly(tmp_path):
    store = frame_skip_store(tmp_path / "store")
    odd = make_episode(5, "push the puck", 5, False, 0.0, 2)   # frame_skip 2 but one action per stored frame
    with pytest.raises(ExportError, match=r"episode 2 \('task1/seed105'\): field 'actions': \[4, 2\], but the "
                                          r"dataset's 'action' feature holds 2 env step\(s\)"):
        write_lerobot([*store, odd], tmp_path / "lerobot")
    assert not (tmp_path / "lerobot").exists()


def test_round_trip_yuv420p(tmp_path):
    store, root = export(tmp_path, pix_fmt="yuv420p")
    info = load(root, "info.json")
    assert info["features"]["observation.images.corner"]["info"]["video.pix_fmt"] == "yuv420p"
    for original, episode in zip(store, read_lerobot(root)):
        mean_err, _ = frame_errors(episode.observations["corner"], original.observations["corner"])
        assert mean_err < MEAN_ERROR_BOUND_420, mean_err


@pytest.mark.skipif("libsvtav1" not in av.codecs_available, reason="this PyAV build has no SVT-AV1 encoder")
def test_round_trip_av1(tmp_path):
    specs = [("push the puck", 6, True, 1.0, 1), ("open the drawer", 5, False, 0.0, 1)]
    store = EpisodeStore(tmp_path / "store")
    for i, spec in enumerate(specs):
        store.append(make_episode(i, *spec, size=64))
    root = tmp_path / "lerobot"
    summary = write_lerobot(iter(store), root, vcodec="av1")
    assert summary.encoder in ("libsvtav1", "libaom-av1")
    assert load(root, "info.json")["features"]["observation.images.corner"]["info"]["video.codec"] == "av1"
    for original, episode in zip(store, read_lerobot(root)):
        mean_err, max_err = frame_errors(episode.observations["corner"], original.observations["corner"])
        assert mean_err < 2 * MEAN_ERROR_BOUND, mean_err  # measured worst per-frame mean 3.5 (64x64, crf 18)
    assert video_lookup_error(root) <= 1e-4  # AV1 reorders frames internally; presentation times stay exact


# ---------------------------------------------------------------------------------------------- metadata
def test_info_json_follows_lerobot(tmp_path):
    _, root = export(tmp_path, robot_type="sawyer")
    info = load(root, "info.json")
    # lerobot/datasets/utils.py DatasetInfo: exactly its fields; fps a positive int; chunk/file settings > 0.
    assert set(info) == INFO_FIELDS
    assert info["codebase_version"] == "v3.0" and info["robot_type"] == "sawyer"
    assert isinstance(info["fps"], int) and info["fps"] == FPS
    assert info["chunks_size"] > 0 and info["data_files_size_in_mb"] > 0 and info["video_files_size_in_mb"] > 0
    # lerobot/datasets/utils.py DEFAULT_DATA_PATH / DEFAULT_VIDEO_PATH.
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    # lerobot/datasets/dataset_metadata.py save_episode: totals and the train split.
    assert info["total_episodes"] == len(SPECS) and info["total_frames"] == sum(s[1] for s in SPECS)
    assert info["total_tasks"] == 2 and info["splits"] == {"train": f"0:{len(SPECS)}"}
    features = info["features"]
    for name, (dtype, shape) in DEFAULT_FEATURES.items():
        assert (features[name]["dtype"], features[name]["shape"]) == (dtype, shape)
    # lerobot/utils/feature_utils.py _validate_feature_names: no '/' in a feature name.
    assert not any("/" in name for name in features)
    for cam in ("corner", "gripperPOV"):
        ft = features[f"observation.images.{cam}"]
        # lerobot/datasets/utils.py dataset_to_policy_features: visual features are (h, w, c) with these names.
        assert ft["dtype"] == "video" and ft["shape"] == [H, W, 3]
        assert ft["names"] == ["height", "width", "channels"]
        # lerobot/datasets/video_utils.py get_video_info: the video.* keys, matching the file itself.
        path = root / info["video_path"].format(video_key=f"observation.images.{cam}", chunk_index=0, file_index=0)
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            probed = {"video.height": stream.height, "video.width": stream.width,
                      "video.codec": stream.codec.canonical_name, "video.pix_fmt": stream.pix_fmt,
                      "video.fps": int(stream.base_rate), "video.channels": 3}
        assert {k: ft["info"][k] for k in probed} == probed
        assert ft["info"]["video.is_depth_map"] is False and ft["info"]["has_audio"] is False
    # lerobot/datasets/utils.py get_hf_features_from_features: numeric features are 1-D with a dtype.
    assert features["observation.state"] == {"dtype": "float32", "shape": [4],
                                             "names": [f"state_{i}" for i in range(4)]}
    assert features["observation.ee"]["shape"] == [3] and features["action"]["shape"] == [2]
    assert features["next.success"]["dtype"] == "bool" and features["next.done"]["dtype"] == "bool"


def test_data_files_match_declared_features(tmp_path):
    """lerobot/datasets/utils.py get_hf_features_from_features: shape (1,) -> a scalar Value column,
    (D,) -> a length-D sequence; video features are not data columns (dataset_writer.py _save_episode_data)."""
    _, root = export(tmp_path)
    features = load(root, "info.json")["features"]
    for path in sorted((root / "data").glob("chunk-*/file-*.parquet")):
        schema = pq.read_schema(path)
        assert set(schema.names) == {n for n, f in features.items() if f["dtype"] != "video"}
        for name in schema.names:
            ft, t = features[name], schema.field(name).type
            if ft["shape"] == [1]:
                assert not pa.types.is_list(t) and not pa.types.is_fixed_size_list(t)
                assert str(t) == {"bool": "bool", "float32": "float", "float64": "double", "int64": "int64"}[ft["dtype"]]
            else:
                assert pa.types.is_fixed_size_list(t) and t.list_size == ft["shape"][0]
                assert str(t.value_type) == "float"


def test_paths_resolve_and_indices_are_consistent(tmp_path):
    store, root = export(tmp_path)
    info = load(root, "info.json")
    rows = episode_rows(root)
    # lerobot/datasets/dataset_reader.py get_item: meta.episodes[ep_idx] is positional, so rows are 0..N-1.
    assert [r["episode_index"] for r in rows] == list(range(len(SPECS)))
    table = data_table(root)
    index = table.column("index").to_numpy()
    episode_index = table.column("episode_index").to_numpy()
    # dataset_reader.py _build_index_mapping: `index` is the global frame number, unique and contiguous.
    np.testing.assert_array_equal(index, np.arange(info["total_frames"]))
    tasks = pq.read_table(root / "meta" / "tasks.parquet")
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("task").to_pylist()))
    for row, original in zip(rows, store):
        e = row["episode_index"]
        # dataset_metadata.py get_data_file_path / get_video_file_path: the templates resolve to files.
        data_path = root / info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                    file_index=row["data/file_index"])
        assert data_path.exists()
        part = pq.read_table(data_path)
        frames = part.filter(pc.equal(part.column("episode_index"), e))
        assert frames.num_rows == row["length"] == original.num_frames
        # dataset_reader.py _get_query_indices: the episode's frames are index [from, to).
        assert row["dataset_to_index"] - row["dataset_from_index"] == row["length"]
        np.testing.assert_array_equal(frames.column("index").to_numpy(),
                                      np.arange(row["dataset_from_index"], row["dataset_to_index"]))
        np.testing.assert_array_equal(index[episode_index == e], frames.column("index").to_numpy())
        # dataset_writer.py add_frame: frame_index counts from 0, timestamp = frame_index / fps.
        np.testing.assert_array_equal(frames.column("frame_index").to_numpy(), np.arange(row["length"]))
        np.testing.assert_array_equal(frames.column("timestamp").to_numpy(),
                                      (np.arange(row["length"]) / FPS).astype(np.float32))
        # dataset_reader.py get_item: tasks.iloc[task_index].name is the task; the episode row lists it.
        assert {task_of[t] for t in frames.column("task_index").to_pylist()} == {original.task}
        assert row["tasks"] == [original.task]
        for cam in ("corner", "gripperPOV"):
            key = f"observation.images.{cam}"
            video = root / info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                     file_index=row[f"videos/{key}/file_index"])
            assert video.exists()
            assert row[f"videos/{key}/to_timestamp"] - row[f"videos/{key}/from_timestamp"] == \
                pytest.approx(row["length"] / FPS)
        # dataset_metadata.py _save_episode_metadata: the row names the episodes file it is in.
        meta_file = root / "meta/episodes/chunk-{:03d}/file-{:03d}.parquet".format(
            row["meta/episodes/chunk_index"], row["meta/episodes/file_index"])
        assert e in pq.read_table(meta_file).column("episode_index").to_pylist()
        assert row["evta/success"] == original.success and row["evta/target"] == original.target
        assert row["evta/frame_skip"] == original.frame_skip


def video_lookup_error(root: Path, key: str = "observation.images.corner") -> float:
    """Largest distance (s) between a frame's lookup time (from_timestamp + timestamp) and the nearest frame
    time in its video file, over all episodes."""
    info = load(root, "info.json")
    table = data_table(root)
    worst = 0.0
    for row in episode_rows(root):
        mask = table.column("episode_index").to_numpy() == row["episode_index"]
        ts = table.column("timestamp").to_numpy()[mask].astype(np.float64)
        path = root / info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                file_index=row[f"videos/{key}/file_index"])
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            times = np.array([float(f.pts * stream.time_base) for f in container.decode(stream)])
        queries = row[f"videos/{key}/from_timestamp"] + ts
        worst = max(worst, float(np.abs(times[None, :] - queries[:, None]).min(axis=1).max()))
    return worst


def test_video_timestamps_within_lerobot_tolerance(tmp_path):
    """lerobot/datasets/video_utils.py decode_video_frames_pyav: a frame is looked up at from_timestamp +
    timestamp and must lie within tolerance_s (lerobot_dataset.py default 1e-4 s) of a decoded frame."""
    _, root = export(tmp_path)
    assert video_lookup_error(root) <= 1e-4
    assert video_lookup_error(root, "observation.images.gripperPOV") <= 1e-4


def test_stats_follow_lerobot(tmp_path):
    store, root = export(tmp_path)
    stats = load(root, "stats.json")
    features = load(root, "info.json")["features"]
    assert set(stats) == set(features)
    for name, ft in features.items():
        assert set(stats[name]) == STAT_KEYS, name
        # compute_stats.py _validate_stat_value: count is (1,); image stats are (3, 1, 1) per channel.
        assert np.asarray(stats[name]["count"]).shape == (1,)
        shape = (3, 1, 1) if ft["dtype"] == "video" else tuple(ft["shape"])
        for key in STAT_KEYS - {"count"}:
            assert np.asarray(stats[name][key]).shape == shape, (name, key)
        if ft["dtype"] == "video":  # compute_episode_stats: pixels scaled to [0, 1]
            assert np.min(stats[name]["min"]) >= 0.0 and np.max(stats[name]["max"]) <= 1.0
    # aggregate_stats: exact count-weighted mean and std over all frames.
    state = np.concatenate([e.observations["state"] for e in store]).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(axis=0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(axis=0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(stats["observation.state"]["min"], state.min(axis=0), rtol=1e-6)
    assert stats["observation.state"]["count"] == [len(state)]
    # dataset_metadata.py save_episode: each episode row carries flatten_dict({"stats": ...}) columns.
    row = episode_rows(root)[0]
    for name in features:
        for key in STAT_KEYS:
            assert f"stats/{name}/{key}" in row
    np.testing.assert_allclose(row["stats/observation.state/mean"],
                               store[0].observations["state"].astype(np.float64).mean(axis=0), rtol=1e-6)
    assert np.asarray(row["stats/observation.images.corner/mean"]).shape == (3, 1, 1)


def test_quantiles_aggregate_by_lerobot_061_rule():
    # lerobot 0.6.1 compute_stats.py aggregate_feature_stats: each quantile is the count-weighted mean of the
    # episodes' quantiles (not the min / max across episodes, and not the quantile of all frames).
    # Uneven episodes of 2, 5 and 1 frames, one dimension; np.quantile interpolates linearly:
    #   [0, 10]          -> q01 0.1,  q50 5,  q99 9.9
    #   [1, 2, 3, 4, 100] -> q01 1.04, q50 3,  q99 96.16
    #   [7]              -> 7 for every quantile
    from evta.data.io.lerobot_export import aggregate_stats, feature_stats

    episodes = [np.array([[0.0], [10.0]]), np.array([[1.0], [2.0], [3.0], [4.0], [100.0]]), np.array([[7.0]])]
    stats = aggregate_stats([feature_stats(e) for e in episodes])
    np.testing.assert_allclose(stats["q01"], [(2 * 0.1 + 5 * 1.04 + 7) / 8], rtol=1e-12)
    np.testing.assert_allclose(stats["q50"], [(2 * 5 + 5 * 3 + 7) / 8], rtol=1e-12)
    np.testing.assert_allclose(stats["q99"], [(2 * 9.9 + 5 * 96.16 + 7) / 8], rtol=1e-12)
    all_frames = np.concatenate(episodes)
    assert stats["q50"][0] == 4.0 and np.median(all_frames) == 3.5   # the rule, not the all-frames median
    np.testing.assert_allclose(stats["mean"], all_frames.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(stats["std"], all_frames.std(axis=0), rtol=1e-12)
    assert stats["min"] == [0.0] and stats["max"] == [100.0] and stats["count"] == [8]


def test_tasks_parquet_as_pandas_writes_it(tmp_path):
    """lerobot/datasets/io_utils.py write_tasks / load_tasks: a pandas frame with column task_index and the
    task strings as its index named 'task' (dataset_metadata.py save_episode_tasks)."""
    _, root = export(tmp_path)
    table = pq.read_table(root / "meta" / "tasks.parquet")
    pandas_meta = json.loads(table.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]
    assert {c["name"] for c in pandas_meta["columns"]} == {"task_index", "task"}
    assert table.column("task_index").to_pylist() == [0, 1]
    assert table.column("task").to_pylist() == ["push the puck", "open the drawer"]


def test_several_files_and_chunks(tmp_path):
    """dataset_writer.py: files roll over at data/video_files_size_in_mb; utils.py update_chunk_file_indices:
    chunks_size files per chunk directory, then the next chunk; a new video file starts at timestamp 0."""
    store, root = export(tmp_path, chunks_size=2, data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6)
    info = load(root, "info.json")
    rows = episode_rows(root)
    placed = [(r["data/chunk_index"], r["data/file_index"]) for r in rows]
    assert placed == [(0, 0), (0, 1), (1, 0), (1, 1)]
    key = "observation.images.corner"
    assert [(r[f"videos/{key}/chunk_index"], r[f"videos/{key}/file_index"]) for r in rows] == placed
    assert all(r[f"videos/{key}/from_timestamp"] == 0.0 for r in rows)
    for r in rows:
        assert (root / info["data_path"].format(chunk_index=r["data/chunk_index"],
                                                file_index=r["data/file_index"])).exists()
    episodes = list(read_lerobot(root))
    assert [e.num_frames for e in episodes] == [s[1] for s in SPECS]
    for original, episode in zip(store, episodes):
        np.testing.assert_array_equal(episode.observations["state"], original.observations["state"])


# ---------------------------------------------------------------------------------------------- refusals
def test_mixed_observations_refused_and_nothing_left(tmp_path):
    first = make_episode(0, *SPECS[0])
    second = make_episode(1, *SPECS[1])
    del second.observations["ee"]
    root = tmp_path / "lerobot"
    with pytest.raises(ExportError, match=r"episode 1 \('task1/seed101'\): field \"observations\['ee'\]\""):
        write_lerobot([first, second], root)
    assert not root.exists() and list(tmp_path.iterdir()) == []
    third = make_episode(2, *SPECS[0])
    third.observations["state"] = np.zeros((12, 5), np.float32)
    with pytest.raises(ExportError, match=r"episode 1 .*field 'observations\['state'\]'.*\[5\].*\[4\]"):
        write_lerobot([first, third], root)
    assert list(tmp_path.iterdir()) == []


def test_existing_dataset_refused_unless_overwrite(tmp_path, capsys):
    from evta.cli import main

    store = make_store(tmp_path / "store", SPECS[:2])
    root = tmp_path / "lerobot"
    args = ["export", "--format", "lerobot", "--store", str(store.root), "--out", str(root)]
    assert main(args) == 0
    assert main(args) == 1 and "already exists" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--task", "push the puck"]) == 0
    assert load(root, "info.json")["total_episodes"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lerobot", "store"]  # no temporary left
    assert main([*args, "--overwrite", "--no-compression"]) == 1
    assert "--no-compression: not an option of --format lerobot" in capsys.readouterr().err


def lerobot_delete_last_episode(root: Path) -> None:
    """What lerobot 0.6.1's ``lerobot-edit-dataset --operation.type delete_episodes`` writes, on disk
    (lerobot/datasets/dataset_tools.py delete_episodes): ``info.json`` rebuilt from ``DatasetInfo`` fields
    only (``LeRobotDatasetMetadata.create`` deep-copies the features dict as it is), ``meta/episodes``
    rewritten with lerobot's columns only (episode_index, tasks, length, data/*, dataset_*_index, videos/*,
    stats/*, meta/episodes/*: every ``evta/*`` column dropped), data files filtered with every column kept.
    The last episode is the one deleted, so the kept episodes' video segments stay where they were."""
    info = load(root, "info.json")
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    keep = table.num_rows - 1
    columns = [c for c in table.column_names if not c.startswith("evta/")]
    pq.write_table(table.select(columns).slice(0, keep), path)
    data_path = root / "data/chunk-000/file-000.parquet"
    data = pq.read_table(data_path)
    pq.write_table(data.filter(pc.less(data.column("episode_index"), keep)), data_path)
    rebuilt = {k: v for k, v in info.items() if k in INFO_FIELDS}
    rebuilt.update(total_episodes=keep, splits={"train": f"0:{keep}"},
                   total_frames=sum(table.column("length").to_pylist()[:keep]))
    (root / "meta" / "info.json").write_text(json.dumps(rebuilt, indent=4))


def test_frame_skip_and_soft_targets_survive_lerobot_delete_episodes(tmp_path):
    # Every episode stored every 2nd env step; one soft target (0.37) among them.
    specs = [(task, n, success, target, 2) for task, n, success, target, _ in SPECS]
    store = make_store(tmp_path / "store", specs)
    root = tmp_path / "lerobot"
    write_lerobot(iter(store), root)
    lerobot_delete_last_episode(root)
    assert "evta/frame_skip" not in episode_rows(root)[0]
    with pytest.warns(UserWarning, match=r"lerobot: written by evta, but meta/episodes lacks \['evta/success', "
                                         r"'evta/target', 'evta/frame_skip'.*frame_skip 2 restored"):
        episodes = list(read_lerobot(root))
    assert len(episodes) == len(SPECS) - 1
    assert [e.frame_skip for e in episodes] == [2] * len(episodes)
    assert [e.target for e in episodes] == [1.0, 0.0, 0.37]
    assert [e.success for e in episodes] == [spec[2] for spec in SPECS[:-1]]
    for episode, original in zip(episodes, store):
        np.testing.assert_array_equal(episode.actions, original.actions)


def test_mixed_frame_skips_lost_to_lerobot_tools_are_refused(tmp_path):
    _, root = export(tmp_path)    # SPECS mix frame_skip 1 and 2
    assert load(root, "info.json")["features"]["next.success"]["evta"]["frame_skip"] is None
    lerobot_delete_last_episode(root)
    with pytest.raises(FormatError, match=r"file-000\.parquet: episode 0: field 'evta/frame_skip' is missing, and "
                                          r".*info\.json .*says evta wrote this dataset with episodes of "
                                          r"different frame skips"):
        list(read_lerobot(root))


def test_import_reads_back_evta_fields_and_rejects_bad_ones(tmp_path):
    _, root = export(tmp_path)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    frame_skip = table.column("evta/frame_skip").to_pylist()
    frame_skip[2] = 0
    column = table.schema.get_field_index("evta/frame_skip")
    pq.write_table(table.set_column(column, "evta/frame_skip", pa.array(frame_skip, pa.int64())), path)
    episodes = read_lerobot(root)
    next(episodes), next(episodes)
    with pytest.raises(FormatError, match=r"file-000\.parquet: episode 2: field 'evta/frame_skip': must be >= 1"):
        next(episodes)


def test_image_stats_equal_sorting_every_pixel():
    """compute_stats.py get_feature_stats on images: per-channel min/max/mean/std/quantiles of pixels / 255."""
    from evta.data.io.lerobot_export import QUANTILES, image_stats

    rng = np.random.default_rng(0)
    frames = np.minimum(rng.exponential(40.0, size=(6, 5, 7, 3)), 255).astype(np.uint8)
    stats = image_stats(frames)
    flat = frames.reshape(-1, 3).astype(np.float64) / 255.0
    for key, reduce in (("min", np.min), ("max", np.max), ("mean", np.mean), ("std", np.std)):
        np.testing.assert_allclose(stats[key][:, 0, 0], reduce(flat, axis=0), rtol=1e-12, atol=1e-12)
    for q in QUANTILES:
        np.testing.assert_allclose(stats[f"q{round(q * 100):02d}"][:, 0, 0], np.quantile(flat, q, axis=0),
                                   rtol=1e-12, atol=1e-12)
    assert stats["count"].tolist() == [6]


# ---------------------------------------------------------------------------------------------- scripts
SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
LEROBOT_PYTHON = Path(os.environ.get("LEROBOT_PYTHON", "/tmp/lerobot-venv/bin/python"))


def test_video_round_trip_script_measures_the_export(tmp_path):
    store = make_store(tmp_path / "store")
    out = tmp_path / "round_trip.json"
    done = subprocess.run([sys.executable, str(SCRIPTS / "video_round_trip.py"), "--store", str(store.root),
                           "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    results = {r["encoding"]: r for r in json.loads(out.read_text())["results"]}
    default = results["H.264 yuv444p crf 18 (default)"]
    assert default["frames"] == 2 * sum(s[1] for s in SPECS)
    assert 0 < default["mean_error"] < MEAN_ERROR_BOUND and default["worst_pixel_error"] < PIXEL_ERROR_BOUND
    assert results["H.264 yuv444p crf 0"]["worst_pixel_error"] <= 2 < default["worst_pixel_error"]
    assert "H.264 yuv444p crf 18 (default)" in done.stdout


@pytest.mark.skipif(not LEROBOT_PYTHON.exists(), reason="lerobot 0.6.1 is not installed in a separate environment "
                                                        "(see scripts/lerobot_stats_check.py; LEROBOT_PYTHON)")
def test_stats_equal_lerobot_061_aggregate_stats(tmp_path):
    out = tmp_path / "stats.json"
    done = subprocess.run([sys.executable, str(SCRIPTS / "lerobot_stats_check.py"), "--lerobot-python",
                           str(LEROBOT_PYTHON), "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(out.read_text())
    assert result["lerobot_version"] == "0.6.1" and result["within_tolerance"]
    assert {r["stat"] for r in result["aggregate"]} >= {"q01", "q50", "q99"}
    assert max(r["max_abs_diff"] for r in result["aggregate"]) <= 1e-6
