"""`evta collect`: worker-count independence, resume, provenance, CLI (real MetaWorld, tiny budgets)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (metaworld does)

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytest.importorskip("mujoco")

from evta.cli import main  # noqa: E402
from evta.collect import collect, episode_seed  # noqa: E402
from evta.envs.metaworld import TASK_TEXT  # noqa: E402
from evta.store import open_store  # noqa: E402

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
        "state": {"kind": "vector", "shape": [39]}}
    assert "2 episodes (2 successes)" in capsys.readouterr().out
    assert main(["collect", "--tasks", "no-such-task-v3", "--out", str(tmp_path / "bad")]) == 1
    assert "no-such-task-v3" in capsys.readouterr().err
