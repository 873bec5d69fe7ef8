"""LeRobot v2.1 / v3.0 readers on small datasets written here in the exact on-disk layouts."""

from __future__ import annotations

import hashlib
import io
import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

from evta.data.io import FormatError  # noqa: E402
from evta.data.io.lerobot import LeRobotReader, read_lerobot  # noqa: E402

FPS = 10
H = W = 32
CAM = "observation.images.top"


def frames_for(episode: int, n: int) -> np.ndarray:
    """Flat-colour frames, distinct per episode and step, so a wrong frame is unmistakable after lossy coding."""
    out = np.zeros((n, H, W, 3), np.uint8)
    for t in range(n):
        out[t] = (40 + 12 * t) % 256, (30 + 70 * episode) % 256, 200 - 9 * t
    return out


def encode_mp4(path: Path, frames: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv444p"
        stream.options = {"crf": "0", "g": "4"}  # keyframe every 4 frames: seeking into a file is exercised
        for i, image in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = i, Fraction(1, FPS)
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


EPISODES = [  # (task index, length, first successful frame of next.success or None, metadata success)
    (0, 12, 8, True),
    (1, 9, None, False),
    (0, 7, 6, True),
]
TASKS = ["push the puck", "open the drawer"]


def features(image_dtype: str) -> dict:
    return {
        CAM: {"dtype": image_dtype, "shape": [H, W, 3], "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": [4], "names": None},
        "action": {"dtype": "float32", "shape": [2], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "next.success": {"dtype": "bool", "shape": [1], "names": None},
    }


def frame_columns(ep: int, start_index: int, image_dtype: str, success_col: bool = True) -> dict:
    task, n, first, _ = EPISODES[ep]
    state = np.arange(n * 4, dtype=np.float32).reshape(n, 4) + 100 * ep
    action = np.arange(n * 2, dtype=np.float32).reshape(n, 2) - 50 * ep
    cols = {
        "observation.state": pa.array(list(state), type=pa.list_(pa.float32())),
        "action": pa.array(list(action), type=pa.list_(pa.float32())),
        "timestamp": pa.array(np.arange(n, dtype=np.float32) / FPS),
        "frame_index": pa.array(np.arange(n, dtype=np.int64)),
        "episode_index": pa.array(np.full(n, ep, np.int64)),
        "index": pa.array(np.arange(start_index, start_index + n, dtype=np.int64)),
        "task_index": pa.array(np.full(n, task, np.int64)),
        "next.done": pa.array(np.arange(n) == n - 1),
    }
    if success_col:
        cols["next.success"] = pa.array([first is not None and t >= first for t in range(n)])
    if image_dtype == "image":
        images = frames_for(ep, n)
        cols[CAM] = pa.array([{"bytes": png(im), "path": None} for im in images],
                             type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
    return cols


def make_v21(root: Path, image_dtype: str = "video", success_col: bool = True) -> Path:
    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": "v2.1", "robot_type": "sim", "total_episodes": len(EPISODES),
            "total_frames": sum(e[1] for e in EPISODES), "total_tasks": len(TASKS), "total_videos": 0,
            "total_chunks": 1, "chunks_size": 1000, "fps": FPS, "splits": {"train": f"0:{len(EPISODES)}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": features(image_dtype)}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (root / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS)))
    (root / "meta" / "episodes.jsonl").write_text("".join(
        json.dumps({"episode_index": i, "tasks": [TASKS[e[0]]], "length": e[1]}) + "\n"
        for i, e in enumerate(EPISODES)))
    start = 0
    for ep, (_, n, _, _) in enumerate(EPISODES):
        path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(frame_columns(ep, start, image_dtype, success_col)), path)
        if image_dtype == "video":
            encode_mp4(root / f"videos/chunk-000/{CAM}/episode_{ep:06d}.mp4", frames_for(ep, n))
        start += n
    return root


def make_v30(root: Path) -> Path:
    """Episodes 0-1 share data/video file-000; episode 2 is in file-001 (several episodes per file)."""
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": "v3.0", "robot_type": "sim", "total_episodes": len(EPISODES),
            "total_frames": sum(e[1] for e in EPISODES), "total_tasks": len(TASKS), "chunks_size": 1000,
            "data_files_size_in_mb": 100, "video_files_size_in_mb": 500, "fps": FPS,
            "splits": {"train": f"0:{len(EPISODES)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features("video")}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    # tasks.parquet as pandas writes it: the task strings are the (unnamed) index.
    pandas_meta = {"index_columns": ["__index_level_0__"], "column_indexes": [], "columns": []}
    tasks = pa.table({"task_index": pa.array(range(len(TASKS)), pa.int64()),
                      "__index_level_0__": pa.array(TASKS)}).replace_schema_metadata(
        {b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(tasks, root / "meta" / "tasks.parquet")
    files = {0: 0, 1: 0, 2: 1}
    rows, data, video, start = [], {0: [], 1: []}, {0: [], 1: []}, 0
    for ep, (task, n, _, success) in enumerate(EPISODES):
        f = files[ep]
        from_ts = sum(len(v) for v in video[f]) / FPS
        rows.append({"episode_index": ep, "tasks": [TASKS[task]], "length": n,
                     "data/chunk_index": 0, "data/file_index": f,
                     "dataset_from_index": start, "dataset_to_index": start + n,
                     f"videos/{CAM}/chunk_index": 0, f"videos/{CAM}/file_index": f,
                     f"videos/{CAM}/from_timestamp": from_ts, f"videos/{CAM}/to_timestamp": from_ts + n / FPS,
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                     "stats/action/mean": [0.0, 0.0], "success": success})
        data[f].append(pa.table(frame_columns(ep, start, "video", success_col=False)))
        video[f].append(frames_for(ep, n))
        start += n
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    for f in (0, 1):
        path = root / f"data/chunk-000/file-{f:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(data[f]), path)
        encode_mp4(root / f"videos/{CAM}/chunk-000/file-{f:03d}.mp4", np.concatenate(video[f]))
    return root


def assert_frames_match(decoded: np.ndarray, ep: int) -> None:
    """Each decoded frame is closest to its own source frame (lossy codec: compare within a tolerance)."""
    source = frames_for(ep, len(decoded))
    err = np.abs(decoded.astype(np.int16) - source.astype(np.int16)).mean(axis=(1, 2, 3))
    assert err.max() < 3.0, err


def check_episodes(episodes, success_from_column: bool) -> None:
    assert [e.task for e in episodes] == [TASKS[0], TASKS[1], TASKS[0]]
    assert [e.success for e in episodes] == [True, False, True]
    for ep, episode in enumerate(episodes):
        _, n, first, _ = EPISODES[ep]
        # next.success at frame k describes the observation after k's action: the episode ends at k+1.
        expect = min(first + 1, n - 1) + 1 if (success_from_column and first is not None) else n
        assert episode.num_frames == expect
        assert set(episode.observations) == {"top", "state"}
        np.testing.assert_array_equal(
            episode.observations["state"], (np.arange(n * 4, dtype=np.float32).reshape(n, 4) + 100 * ep)[:expect])
        np.testing.assert_array_equal(
            episode.actions, (np.arange(n * 2, dtype=np.float32).reshape(n, 2) - 50 * ep)[:expect - 1])
        assert episode.meta["episode_index"] == ep
        assert_frames_match(episode.observations["top"], ep)


def test_v21_video_success_column(tmp_path):
    root = make_v21(tmp_path / "ds")
    episodes = list(read_lerobot(root))
    check_episodes(episodes, success_from_column=True)


def test_v21_images_in_parquet_exact(tmp_path):
    root = make_v21(tmp_path / "ds", image_dtype="image")
    episodes = list(read_lerobot(root, camera_map={"top": "corner"}, truncate_at_success=False))
    for ep, episode in enumerate(episodes):
        np.testing.assert_array_equal(episode.observations["corner"], frames_for(ep, EPISODES[ep][1]))


def test_v30_video_several_episodes_per_file(tmp_path):
    root = make_v30(tmp_path / "ds")
    reader = LeRobotReader(root, success_field="success")
    assert len(reader) == 3
    episodes = list(reader)
    check_episodes(episodes, success_from_column=False)
    assert episodes[2].observations["top"].shape == (7, H, W, 3)


def test_v30_episode_subset_and_keys(tmp_path):
    root = make_v30(tmp_path / "ds")
    [episode] = list(read_lerobot(root, success_field="success", episodes=[1], keys=["state"]))
    assert set(episode.observations) == {"state"} and not episode.success


def test_missing_success_label_names_file_episode_field(tmp_path):
    root = make_v21(tmp_path / "ds", success_col=False)
    with pytest.raises(FormatError) as exc:
        next(read_lerobot(root, success_field="is_good"))
    msg = str(exc.value)
    assert "episode_000000.parquet" in msg and "episode 0" in msg and "is_good" in msg
    # demonstrations: assume success
    assert all(e.success for e in read_lerobot(root, assume_success=True))


def test_v30_missing_metadata_success_names_field(tmp_path):
    root = make_v30(tmp_path / "ds")
    with pytest.raises(FormatError, match=r"file-000\.parquet episode 0.*'outcome'"):
        next(read_lerobot(root, success_field="outcome"))


def test_malformed_files_name_file_episode_field(tmp_path):
    root = make_v21(tmp_path / "ds")
    lines = (root / "meta/episodes.jsonl").read_text().splitlines()
    row = json.loads(lines[1])
    row["length"] = 99
    lines[1] = json.dumps(row)
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    it = read_lerobot(root)
    next(it)
    with pytest.raises(FormatError, match=r"episodes\.jsonl: episode 1: field 'length'"):
        next(it)

    root2 = make_v30(tmp_path / "ds2")
    (root2 / f"videos/{CAM}/chunk-000/file-001.mp4").unlink()
    it = read_lerobot(root2, success_field="success")
    next(it), next(it)
    with pytest.raises(FormatError, match=r"file-001\.parquet episode 2: field 'observation\.images\.top'.*missing"):
        next(it)

    info = json.loads((root2 / "meta/info.json").read_text())
    del info["data_path"]
    (root2 / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(FormatError, match=r"info\.json: field 'data_path' missing"):
        LeRobotReader(root2)


def test_cli_import_lerobot(tmp_path, capsys):
    from evta.cli import main
    from evta.data.store import open_store

    root = make_v30(tmp_path / "ds")
    out = tmp_path / "store"
    assert main(["import", "--format", "lerobot", str(root), "--out", str(out),
                 "--success-field", "success", "--camera-map", "top=corner"]) == 0
    store = open_store(out)
    assert len(store) == 3 and [r["success"] for r in store.records] == [True, False, True]
    assert store.records[0]["provenance"]["source"] == "import:lerobot"
    assert "corner" in store[0].observations
    assert main(["import", "--format", "lerobot", str(root), "--out", str(tmp_path / "s2"),
                 "--success-field", "nope"]) == 1
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "s2").exists()  # a failed import leaves no (empty) store behind


def test_cli_import_lerobot_twice_adds_each_episode_once(tmp_path, capsys):
    from evta.cli import main
    from evta.data.store import open_store

    root = make_v30(tmp_path / "ds")
    out = tmp_path / "store"
    args = ["import", "--format", "lerobot", str(root), "--out", str(out), "--success-field", "success"]
    assert main([*args, "--limit", "2"]) == 0  # as if the first import had stopped halfway
    assert len(open_store(out)) == 2
    assert main(args) == 0
    assert main(args) == 0
    store = open_store(out)
    assert len(store) == 3 and [e.meta["episode_index"] for e in store] == [0, 1, 2]
    origins = [r["provenance"]["origin"] for r in store.records]
    assert origins == [f"lerobot:{root.resolve()}#episode_{i}" for i in range(3)]
    last_run = capsys.readouterr().out.splitlines()[-2:]
    assert "imported 0 episodes" in last_run[0] and "skipped 3 episodes already in" in last_run[1]
    # each episode records the dataset's identity: its resolved root and the sha256 of its info.json
    digest = hashlib.sha256((root / "meta" / "info.json").read_bytes()).hexdigest()
    assert all(e.meta["dataset"] == str(root.resolve()) and e.meta["dataset_info_sha256"] == digest
               for e in store)


def test_cli_reimport_of_a_changed_dataset_says_so(tmp_path, capsys):
    from evta.cli import main
    from evta.data.store import open_store

    root = make_v30(tmp_path / "ds")
    out = tmp_path / "store"
    args = ["import", "--format", "lerobot", str(root), "--out", str(out), "--success-field", "success"]
    assert main(args) == 0
    info = json.loads((root / "meta/info.json").read_text())
    info["robot_type"] = "another robot"
    (root / "meta/info.json").write_text(json.dumps(info))
    capsys.readouterr()
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "imported 0 episodes" in printed and "changed since its episodes were first imported" in printed
    assert len(open_store(out)) == 3


def test_cli_failed_import_leaves_nothing_behind(tmp_path, capsys):
    from evta.cli import main
    from evta.data.store import open_store

    root = make_v30(tmp_path / "ds")
    (root / f"videos/{CAM}/chunk-000/file-001.mp4").unlink()  # episode 2 cannot be read
    new = tmp_path / "new" / "store"
    args = ["import", "--format", "lerobot", str(root), "--success-field", "success", "--out"]
    assert main([*args, str(new)]) == 1
    assert "file-001.mp4" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()  # neither the store nor the directory made for it
    # into an existing store: episodes 0 and 1 were read before episode 2 failed; none of them is added
    out = tmp_path / "store"
    assert main([*args, str(out), "--limit", "1"]) == 0
    assert main([*args, str(out)]) == 1
    assert len(open_store(out)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "store"]  # no staging store left


def rewrite_column(path: Path, name: str, values: list, type_=None) -> None:
    table = pq.read_table(path)
    column = table.schema.get_field_index(name)
    pq.write_table(table.set_column(column, name, pa.array(values, type_ or table.schema.field(name).type)), path)


def test_episode_with_several_tasks_is_refused(tmp_path):
    root = make_v30(tmp_path / "ds")
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    episode = table.column("episode_index").to_pylist()
    task = table.column("task_index").to_pylist()
    half = [i for i, e in enumerate(episode) if e == 1][:4]
    rewrite_column(path, "task_index", [0 if i in half else t for i, t in enumerate(task)])
    it = read_lerobot(root, success_field="success")
    next(it)
    with pytest.raises(FormatError, match=r"file-000\.parquet episode 1: field 'task_index': the frames carry 2 "
                                          r"different tasks \(0: 'push the puck', 1: 'open the drawer'\)"):
        next(it)


def test_v21_episode_listing_several_tasks_without_task_index_is_refused(tmp_path):
    root = make_v21(tmp_path / "ds")
    path = root / "data/chunk-000/episode_000000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop(["task_index"]), path)
    lines = (root / "meta/episodes.jsonl").read_text().splitlines()
    row = json.loads(lines[0])
    row["tasks"] = TASKS
    lines[0] = json.dumps(row)
    (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"episodes\.jsonl: episode 0: field 'tasks' lists 2 different tasks"):
        next(read_lerobot(root))


def test_bad_input_names_file_episode_and_field(tmp_path):
    root = make_v30(tmp_path / "ds")
    rewrite_column(root / "data/chunk-000/file-000.parquet", "task_index", [0] * 12 + [None] * 9, pa.int64())
    it = read_lerobot(root, success_field="success")
    next(it)
    with pytest.raises(FormatError, match=r"file-000\.parquet episode 1: field 'task_index' has 9 null rows"):
        next(it)

    root = make_v30(tmp_path / "ds2")
    (root / "meta/tasks.parquet").write_bytes(b"not parquet")
    with pytest.raises(FormatError, match=r"tasks\.parquet: task table is not a readable parquet file"):
        next(read_lerobot(root, success_field="success"))

    root = make_v30(tmp_path / "ds3")
    info = json.loads((root / "meta/info.json").read_text())
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"  # a v2.1 template
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(FormatError, match=r"info\.json: field 'data_path': template .* cannot be filled"):
        next(read_lerobot(root, success_field="success"))
    info["fps"] = "ten"
    (root / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(FormatError, match=r"info\.json: field 'fps': expected a positive number"):
        next(read_lerobot(root, success_field="success"))

    root = make_v30(tmp_path / "ds4")
    rewrite_column(root / "meta/episodes/chunk-000/file-000.parquet", "length", [12, 9, 5])
    it = read_lerobot(root, success_field="success")
    next(it), next(it)
    with pytest.raises(FormatError, match=r"episodes/chunk-000/file-000\.parquet: episode 2: field 'length' says 5"):
        next(it)
