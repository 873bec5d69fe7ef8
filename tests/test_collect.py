"""`evta collect`: worker-count independence, resume, provenance, versions, schedules, CLI (real
MetaWorld, tiny budgets)."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (metaworld does)

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytest.importorskip("mujoco")

from evta.cli import main  # noqa: E402
from evta.data.collect import COLLECTION_VERSION, collect, episode_seed  # noqa: E402
from evta.data.store import EpisodeStore, open_store  # noqa: E402
from evta.envs.metaworld import TASK_TEXT, MetaWorldEnv  # noqa: E402
from evta.envs.policies import SCHEDULE_PATH, ExpertPolicy, rollout  # noqa: E402

TASKS = ["drawer-close-v3", "button-press-v3"]
SMALL = {"cameras": ("corner", "gripperPOV"), "size": 16, "frame_skip": 2, "max_steps": 40, "progress": False}


def assert_same_store(a, b) -> None:
    """Same records and episodes (file bytes differ only by zip timestamps)."""
    assert len(a) == len(b)
    for ra, rb in zip(a.records, b.records):
        assert {k: v for k, v in ra.items() if k != "sha256"} == {k: v for k, v in rb.items() if k != "sha256"}
    for i in range(len(a)):
        ea, eb = a[i], b[i]
        assert ea.meta == eb.meta and ea.task == eb.task and ea.success == eb.success
        assert ea.frame_skip == eb.frame_skip
        np.testing.assert_array_equal(ea.actions, eb.actions)
        for key in ea.observations:
            np.testing.assert_array_equal(ea.observations[key], eb.observations[key])


def test_episode_seed_is_stable_and_distinct():
    assert episode_seed(0, "push-v3", 0) == episode_seed(0, "push-v3", 0)
    seeds = {episode_seed(s, t, i) for s in range(2) for t in TASKS for i in range(50)}
    assert len(seeds) == 200
    assert episode_seed(0, "push-v3", 3) == 165667368  # pinned: changing the rule changes every store


@pytest.mark.metaworld
def test_one_and_two_workers_give_identical_stores(tmp_path):
    one = collect(tmp_path / "one", TASKS, policy="noisy", episodes_per_task=2, seed=7, workers=1, **SMALL)
    two = collect(tmp_path / "two", TASKS, policy="noisy", episodes_per_task=2, seed=7, workers=2, **SMALL)
    assert_same_store(one, two)
    assert [r["provenance"]["task"] for r in one.records] == [TASKS[0]] * 2 + [TASKS[1]] * 2
    assert [r["provenance"]["seed"] for r in one.records[:2]] == [episode_seed(7, TASKS[0], i) for i in range(2)]
    ep = one[0]
    assert ep.task == TASK_TEXT[TASKS[0]] and ep.meta["env_name"] == TASKS[0]
    assert ep.meta["policy"] == "noisy-expert" and ep.meta["source"] == "metaworld"
    assert ep.observations["corner"].shape[1:] == (16, 16, 3) and ep.frame_skip == 2
    assert ep.meta["frame_steps"][-1] == ep.meta["steps"] == ep.actions.shape[0]


@pytest.mark.metaworld
def test_resume_skips_done_episodes_and_matches_one_shot(tmp_path):
    kwargs = dict(policy="expert", seed=3, workers=1, **{**SMALL, "cameras": ()})  # state only: fast
    collect(tmp_path / "resumed", TASKS[:1], episodes_per_task=2, **kwargs)
    first = open_store(tmp_path / "resumed").records
    resumed = collect(tmp_path / "resumed", TASKS[:1], episodes_per_task=4, **kwargs)
    assert len(resumed) == 4 and resumed.records[:2] == first
    again = collect(tmp_path / "resumed", TASKS[:1], episodes_per_task=4, **kwargs)
    assert len(again) == 4  # nothing new
    # A different policy with the same seeds is not "done".
    collect(tmp_path / "resumed", TASKS[:1], episodes_per_task=1, **{**kwargs, "policy": "noisy"})
    assert len(open_store(tmp_path / "resumed")) == 5
    with pytest.raises(ValueError, match="observation spec"):  # resuming with other cameras would mix specs
        collect(tmp_path / "resumed", TASKS[:1], episodes_per_task=5, **{**kwargs, "cameras": ("corner",)})
    one_shot = collect(tmp_path / "one_shot", TASKS[:1], episodes_per_task=4, **kwargs)
    assert_same_store(resumed, one_shot)  # the 4 expert episodes, resumed or not


def test_fresh_layouts_are_recorded_and_a_store_never_mixes_the_two_kinds(tmp_path, capsys):
    kwargs = dict(policy="expert", seed=3, workers=1, **{**SMALL, "cameras": ()})
    mt1 = collect(tmp_path / "mt1", TASKS[:1], episodes_per_task=2, **kwargs)
    assert [r["provenance"]["layouts"] for r in mt1.records] == ["mt1", "mt1"]
    rc = main(["collect", "--tasks", TASKS[0], "--policy", "expert", "--episodes", "2", "--workers", "1",
               "--seed", "3", "--frame-skip", "2", "--cameras", "--max-steps", "40", "--layouts", "fresh",
               "--no-progress", "--out", str(tmp_path / "fresh")])
    assert rc == 0
    fresh = open_store(tmp_path / "fresh")
    assert [r["provenance"]["layouts"] for r in fresh.records] == ["fresh", "fresh"]
    assert fresh[0].meta["layouts"] == "fresh"
    # the same episode seeds, other layouts: the first observation differs in the object/goal entries
    assert not np.array_equal(fresh[0].observations["state"][0], mt1[0].observations["state"][0])
    capsys.readouterr()
    assert main(["collect", "--tasks", TASKS[0], "--policy", "expert", "--episodes", "3", "--workers", "1",
                 "--seed", "3", "--frame-skip", "2", "--cameras", "--max-steps", "40", "--no-progress",
                 "--out", str(tmp_path / "fresh")]) == 1
    err = capsys.readouterr().err
    assert "fresh" in err and "episode 0" in err and "layouts" in err and str(tmp_path / "fresh") in err
    assert len(open_store(tmp_path / "fresh")) == 2  # nothing stored is lost
    with pytest.raises(ValueError, match="layouts"):
        collect(tmp_path / "bad", TASKS[:1], episodes_per_task=1, layouts="random", **kwargs)


@pytest.mark.metaworld
def test_cli_collect_with_a_camera_config_and_its_bad_input(tmp_path, capsys):
    from evta.data.collect import CAMERA_CONFIG_NAMES
    from evta.envs.metaworld import CAMERA_CONFIGS

    assert sorted(CAMERA_CONFIG_NAMES) == sorted(CAMERA_CONFIGS)  # --help's choices are the configs
    out = tmp_path / "rlinf"
    args = ["collect", "--tasks", "drawer-close-v3", "--policy", "expert", "--episodes", "1", "--workers", "1",
            "--frame-skip", "5", "--max-steps", "10", "--camera-config", "rlinf-metaworld", "--no-progress"]
    assert main([*args, "--out", str(out)]) == 0
    store = open_store(out)
    assert store.records[0]["spec"] == {"main": {"kind": "image", "shape": [480, 480, 3]},
                                        "proprio": {"kind": "vector", "shape": [4]},
                                        "state": {"kind": "vector", "shape": [39]}}
    assert store[0].meta["camera_config"] == "rlinf-metaworld" and store[0].num_frames == 3
    capsys.readouterr()
    assert main([*args, "--size", "64", "--out", str(tmp_path / "bad")]) == 1
    assert "--camera-config rlinf-metaworld sets the camera and the image size; drop --size" in capsys.readouterr().err
    assert main([*args, "--max-steps", "490", "--out", str(tmp_path / "bad")]) == 1  # the last --max-steps wins
    assert "--max-steps 484 or less" in capsys.readouterr().err
    # a store holds one observation spec: default cameras cannot join it
    with pytest.raises(ValueError, match="one store holds one observation spec"):
        collect(out, ["drawer-close-v3"], policy="expert", episodes_per_task=1, workers=1, max_steps=10,
                size=16, progress=False)
    with pytest.raises(ValueError, match="leave cameras unset"):
        collect(out, ["drawer-close-v3"], cameras=("corner",), camera_config="rlinf-metaworld", progress=False)


@pytest.mark.metaworld
def test_cli_collect_state_only_and_bad_input(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["collect", "--tasks", "drawer-close-v3", "--policy", "expert", "--episodes", "2", "--workers", "1",
               "--seed", "0", "--frame-skip", "1", "--cameras", "--max-steps", "120", "--round", "1",
               "--no-progress", "--out", str(out)])
    assert rc == 0
    store = open_store(out)
    assert len(store) == 2 and all(r["success"] for r in store.records)
    assert store.records[0]["provenance"]["round"] == 1 and store.records[0]["spec"] == {
        "proprio": {"kind": "vector", "shape": [4]}, "state": {"kind": "vector", "shape": [39]}}
    assert store[0].meta["collection_version"] == COLLECTION_VERSION
    assert store.records[0]["provenance"]["collection_version"] == COLLECTION_VERSION  # in the index too
    assert "2 episodes (2 successes)" in capsys.readouterr().out
    assert main(["collect", "--tasks", "no-such-task-v3", "--out", str(tmp_path / "bad")]) == 1
    assert "no-such-task-v3" in capsys.readouterr().err


def test_collection_version_is_read_from_the_index_and_from_older_records_headers(tmp_path):
    from evta.data.collect import collection_version
    from evta.data.episode import Episode

    store = EpisodeStore(tmp_path / "store")
    episode = Episode(task="reach", observations={"proprio": np.zeros((3, 4), np.float32)}, success=True)
    store.append(episode, source="metaworld", seed=0, collection_version=COLLECTION_VERSION)
    store.append(episode, source="import:hdf5", seed=1)
    store = open_store(tmp_path / "store")
    assert [r["provenance"]["collection_version"] for r in store.records] == [COLLECTION_VERSION, None]
    assert store.select(collection_version=COLLECTION_VERSION) == [0]
    first = store.records[0]
    (store.root / "episodes" / first["file"]).unlink()  # the index alone answers: no episode file is read
    assert collection_version(store, first) == COLLECTION_VERSION
    assert collection_version(store, store.records[1]) is None
    # an index record written before the field was indexed: the episode file's header answers
    older = EpisodeStore(tmp_path / "older")
    older.append(episode, source="metaworld", seed=1, collection_version=1)
    record = {**older.records[0], "provenance": {"source": "metaworld", "seed": 1}}
    assert collection_version(older, record) == 1


def _old_store(path):
    """A store holding one MetaWorld episode written the way collection did before versions."""
    env = MetaWorldEnv("reach-v3", cameras=(), max_steps=20, seed=0)
    episode = rollout(env, ExpertPolicy("reach-v3"), seed=0)
    env.close()
    episode.observations.pop("proprio")
    EpisodeStore(path).append(episode, source="metaworld", policy="expert", seed=0)
    return path


@pytest.mark.metaworld
def test_appending_to_a_store_of_older_episodes_is_refused(tmp_path):
    kwargs = dict(policy="expert", episodes_per_task=1, workers=1, cameras=(), max_steps=20, progress=False)
    with pytest.raises(ValueError, match=r"old: episode 0 has no collection version.*version 2"):
        collect(_old_store(tmp_path / "old"), ["reach-v3"], **kwargs)
    assert len(open_store(tmp_path / "old")) == 1
    # A store of current episodes resumes, whatever else it holds (an imported episode has no version).
    new = collect(tmp_path / "new", ["reach-v3"], **kwargs)
    assert new[0].meta["collection_version"] == COLLECTION_VERSION
    assert len(collect(tmp_path / "new", ["reach-v3"], **{**kwargs, "episodes_per_task": 2})) == 2


@pytest.mark.metaworld
def test_the_benchmark_refuses_data_collected_before_the_change(tmp_path):
    from evta.pipelines.benchmark import Timings, collect_splits, preset_config

    cfg = preset_config("smoke", tasks=["reach-v3"], cameras=[], progress_bar=False)
    data_dir = tmp_path / "out" / "data" / "seed0"
    _old_store(data_dir / "eval_demos")
    with pytest.raises(RuntimeError, match=r"eval_demos predates.*use a new --out"):
        collect_splits(cfg, 0, data_dir, Timings(tmp_path / "timings.json"))
    assert not (data_dir / "train_rollouts").exists()  # refused before collecting any split


def _user_schedule(path, tasks):
    data = json.loads(SCHEDULE_PATH.read_text())
    data["tasks"] = {t: data["tasks"][t] for t in tasks}
    path.write_text(json.dumps(data))
    return path


@pytest.mark.metaworld
def test_a_user_schedule_is_used_and_a_task_missing_from_it_is_named(tmp_path, capsys):
    schedule = _user_schedule(tmp_path / "mine.json", ["reach-v3"])
    data = json.loads(schedule.read_text())
    data["tasks"]["reach-v3"]["max_steps"] = 30  # only this file says so
    schedule.write_text(json.dumps(data))
    store = collect(tmp_path / "s", ["reach-v3"], episodes_per_task=1, workers=1, cameras=(), progress=False,
                    schedule=schedule)
    assert store[0].meta["max_steps"] == 30
    args = ["collect", "--tasks", "push-v3", "--episodes", "1", "--workers", "1", "--cameras", "--no-progress",
            "--schedule", str(schedule), "--out", str(tmp_path / "c")]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert str(schedule) in err and "'push-v3'" in err and "evta calibrate --tasks push-v3" in err
    assert main([*args[:-2], "--schedule", str(tmp_path / "none.json"), "--out", str(tmp_path / "c")]) == 1
    assert "none.json: no noise schedule file" in capsys.readouterr().err
    # evta demo passes it through BenchmarkConfig to collection, which fails before rolling anything out.
    assert main(["demo", "--preset", "smoke", "--tasks", "push-v3", "--cameras", "--schedule", str(schedule),
                 "--no-progress", "--out", str(tmp_path / "demo")]) == 1
    assert str(schedule) in capsys.readouterr().err
    assert not (tmp_path / "demo" / "data" / "seed0" / "train_rollouts").exists()


def test_calibrate_writes_to_the_current_directory_not_the_package(tmp_path, monkeypatch):
    from evta.envs import calibrate as calibrate_module

    packaged = SCHEDULE_PATH.read_bytes()
    entry = {"max_steps": 90, "noise_std": 0.1, "random_action_prob": 0.1, "fault_prob": 0.4, "success_rate": 0.5}
    monkeypatch.setattr(calibrate_module, "calibrate_task", lambda task, **_: dict(entry))
    monkeypatch.chdir(tmp_path)
    assert main(["calibrate", "--tasks", "reach-v3"]) == 0
    written = json.loads((tmp_path / "noise_schedule.json").read_text())
    assert list(written["tasks"]) == ["reach-v3"] and written["calibration"]["frame_skip"] == 2
    # --schedule starts from another file (here the packaged one) and keeps its other tasks.
    assert main(["calibrate", "--tasks", "reach-v3", "--schedule", str(SCHEDULE_PATH), "--out", "ext.json"]) == 0
    extended = json.loads((tmp_path / "ext.json").read_text())["tasks"]
    assert set(extended) == set(json.loads(packaged)["tasks"]) and extended["reach-v3"]["fault_prob"] == 0.4
    assert SCHEDULE_PATH.read_bytes() == packaged
    assert "noise_schedule.json" in calibrate_module.DEFAULT_OUT


def _library_threads(_job) -> list[int]:
    from threadpoolctl import threadpool_info

    return [lib["num_threads"] for lib in threadpool_info()]


def test_spawned_collection_workers_run_numeric_libraries_on_one_thread():
    """numpy's BLAS is loaded before a worker's initializer runs, so the environment variables alone are late."""
    from evta.data.collect import _worker_init
    from evta.parallel import run_jobs

    config = dict(policy="noisy", max_steps=None, schedule=None, cameras=(), size=64, seed=0, frame_skip=1)
    per_worker = list(run_jobs(_library_threads, [0, 1], 2, initializer=_worker_init, initargs=(config,)))
    assert all(threads and set(threads) == {1} for threads in per_worker), per_worker
