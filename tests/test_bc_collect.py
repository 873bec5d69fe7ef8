"""Behaviour-cloned policies as a data source: the BC schedule, its calibration rule, and `evta collect --policy
bc` on the real simulator (the workers act with the parent's weights; a store does not depend on --workers)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("metaworld")

from evta.cli import main as evta  # noqa: E402
from evta.data.store import EpisodeStore  # noqa: E402
from evta.envs import bc  # noqa: E402

pytestmark = pytest.mark.metaworld
TASK = "drawer-close-v3"


def schedule(path, **entry):
    fields = dict(num_demos=2, sigma=0.1, bc_epochs=20, demo_seed=0, demo_layout_seed=1000, max_steps=40)
    fields.update(entry)
    path.write_text(json.dumps({"format": bc.BC_SCHEDULE_FORMAT, "tasks": {TASK: fields}}))
    bc._read.cache_clear()
    return path


def test_schedule_errors_name_the_file_task_and_field(tmp_path):
    bad = tmp_path / "s.json"
    bad.write_text(json.dumps({"format": bc.BC_SCHEDULE_FORMAT, "tasks": {TASK: {"num_demos": 2}}}))
    with pytest.raises(ValueError, match=rf"s\.json: task '{TASK}': missing field 'sigma'"):
        bc.bc_entry(TASK, bad)
    with pytest.raises(ValueError, match=r"field 'format' must be 'evta-bc-schedule'"):
        bc._read.cache_clear()
        bad.write_text(json.dumps({"tasks": {}}))
        bc.bc_entry(TASK, bad)
    with pytest.raises(ValueError, match=r"'num_demos' \(>= 1\) and 'sigma' \(> 0\) out of range: 2, 0"):
        bc.bc_entry(TASK, schedule(tmp_path / "z.json", sigma=0))
    with pytest.raises(ValueError, match=r"no entry for task 'push-v3'.*evta calibrate-bc --tasks push-v3"):
        bc.bc_entry("push-v3", schedule(tmp_path / "ok.json"))


def test_collect_bc_rollouts_are_the_policys_own_and_do_not_depend_on_workers(tmp_path):
    sched = schedule(tmp_path / "bc.json")
    stores = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        assert evta(["collect", "--tasks", TASK, "--policy", "bc", "--bc-schedule", str(sched), "--episodes", "3",
                     "--workers", str(workers), "--frame-skip", "2", "--size", "16", "--out", str(out),
                     "--no-progress"]) == 0
        stores[workers] = EpisodeStore(out)
    one, two = stores[1], stores[2]
    assert len(one) == len(two) == 3
    for i in range(3):
        a, b = one[i], two[i]
        np.testing.assert_array_equal(a.actions, b.actions)
        for key in a.observations:
            np.testing.assert_array_equal(a.observations[key], b.observations[key])
    record = one.records[0]
    assert record["provenance"]["policy"] == "bc-policy"
    ep = one[0]
    assert {k: ep.meta[k] for k in ("bc_num_demos", "bc_sigma", "bc_epochs", "bc_demo_seed", "bc_demo_layout_seed")} \
        == {"bc_num_demos": 2, "bc_sigma": 0.1, "bc_epochs": 20, "bc_demo_seed": 0, "bc_demo_layout_seed": 1000}
    assert ep.meta["max_steps"] == 40 and ep.meta["layout_seed"] == 0
    # The stored actions are the cloned policy's: the same policy, rebuilt from the schedule, replays them on a
    # state-only env of the same layout seed (physics does not depend on rendering).
    from evta.envs.metaworld import make_env
    from evta.envs.policies import rollout

    policy = bc.make_bc_policy(TASK, sched)
    env = make_env(TASK, cameras=(), max_steps=40, seed=0)
    try:
        replay = rollout(env, policy, seed=ep.meta["seed"], frame_skip=2)
    finally:
        env.close()
    np.testing.assert_array_equal(replay.actions, ep.actions)
    # the noise is the policy's own: σ = 0.1 around the mean, not the expert's
    mean = policy._act.net.sample(replay.observations["state"][:1], deterministic=True)[0]
    assert np.abs(np.clip(mean, -1, 1) - ep.actions[0]).max() < 0.5


def test_the_demo_count_and_sigma_change_the_policy(tmp_path):
    entry = bc.BCEntry(num_demos=1, sigma=0.1, bc_epochs=20, max_steps=40)
    base = bc.train_policy(TASK, entry)
    more = bc.train_policy(TASK, bc.BCEntry(num_demos=3, sigma=0.1, bc_epochs=20, max_steps=40))
    wider = bc.train_policy(TASK, bc.BCEntry(num_demos=1, sigma=0.3, bc_epochs=20, max_steps=40))
    state = np.zeros((1, 39), np.float32)
    assert not np.allclose(base.sample(state, True), more.sample(state, True))  # other demos, other clone
    np.testing.assert_allclose(base.sample(state, True), wider.sample(state, True))  # same mean
    assert float(wider.log_std.detach().exp()[0]) == pytest.approx(0.3)
    assert float(base.log_std.detach().exp()[0]) == pytest.approx(0.1)


def test_calibration_takes_the_first_count_in_the_band_and_records_a_fresh_measurement(monkeypatch, tmp_path):
    """The selection rule on a measured success curve (the measurement stubbed: the real one is slow)."""
    curve = {1: 0.05, 2: 0.2, 3: 0.5, 5: 0.6}
    fresh = {(3, 0.1): 0.3, (5, 0.1): 0.8, (5, 0.2): 0.7, (5, 0.4): 0.2, (5, 0.2828): 0.5}
    calls = []

    def measured(task, policy, seeds, layout_seed, max_steps, layouts="mt1"):
        key = (policy.entry.num_demos, policy.entry.sigma)
        calls.append((*key, seeds.start, layout_seed, layouts))
        return fresh[key] if seeds.start >= 10 else curve[key[0]]

    monkeypatch.setattr(bc, "stochastic_success", measured)
    monkeypatch.setattr(bc, "train_policy", lambda task, entry: _Net())
    monkeypatch.setattr(bc, "BCPolicy", _FakePolicy)
    entry = bc.calibrate_task(TASK, candidates=(1, 2, 3, 5, 8), episodes=10, max_steps=40, log=lambda *_: None)
    # 3 is the first in [0.35, 0.65]; on fresh seeds it is below the band (0.30), so the next count, 5, is
    # measured on new seeds: above the band (0.80), so its exploration doubles (0.2: 0.70, 0.4: 0.20, too far)
    # and is bisected between the two: sigma 0.2828 gives 0.50, kept
    assert [c[:3] for c in calls] == [(1, 0.1, 0), (2, 0.1, 0), (3, 0.1, 0), (3, 0.1, 10), (5, 0.1, 20),
                                      (5, 0.2, 30), (5, 0.4, 40), (5, 0.2828, 50)]
    assert {c[3:] for c in calls} == {(2000, "mt1")}
    assert (entry["num_demos"], entry["sigma"], entry["success_rate"], entry["in_band"]) == (5, 0.2828, 0.5, True)
    assert entry["tried"] == [{"num_demos": n, "sigma": 0.1, "success_rate": curve[n]} for n in (1, 2, 3)]
    path = bc.write_schedule({TASK: entry}, tmp_path / "out.json")
    assert (bc.bc_entry(TASK, path).num_demos, bc.bc_entry(TASK, path).sigma) == (5, 0.2828)


def test_calibration_on_fresh_layouts_measures_every_rollout_on_its_own_layout(monkeypatch):
    """--calibration-layouts fresh: the calibration env draws a new layout from each episode seed, and the
    schedule entry records which layouts its rate is of."""
    from evta.envs import metaworld

    built = []
    real = metaworld.make_env

    def make_env(*args, **kwargs):
        built.append(kwargs.get("layouts"))
        return real(*args, **kwargs)

    monkeypatch.setattr(metaworld, "make_env", make_env)
    entry = bc.calibrate_task(TASK, candidates=(1,), episodes=2, bc_epochs=5, max_steps=20, attempts=1,
                              calibration_layouts="fresh", log=lambda *_: None)
    # two measurements (the scan, the fresh seeds); the other envs record the demos, on MT1's layouts
    assert built.count("fresh") == 2 and set(built) <= {"fresh", None} and entry["calibration_layouts"] == "fresh"
    env = real(TASK, cameras=(), max_steps=20, layouts="fresh")
    starts = {tuple(np.round(env.reset(seed=s)[0]["state"][4:7], 4)) for s in range(4)}
    env.close()
    assert len(starts) == 4  # each episode seed its own object position


class _Net:
    pass


class _FakePolicy:
    def __init__(self, task, net, entry):
        self.entry = entry


def test_the_benchmark_trains_and_judges_on_the_bc_policys_rollouts_and_the_experts_demos(tmp_path):
    from evta.pipelines.benchmark import SPLITS, BenchmarkConfig, Timings, collect_splits, split_seed

    cfg = BenchmarkConfig(tasks=[TASK], episodes=2, demos=1, eval_rollouts=2, methods=["td"], size=16, workers=1,
                          rollouts="bc", bc_schedule=str(schedule(tmp_path / "bc.json")), progress_bar=False)
    paths = collect_splits(cfg, 0, tmp_path / "data", Timings(tmp_path / "timings.json"))
    assert set(paths) == {"train_rollouts", "eval_demos", "eval_rollouts"}
    policies = {split: {r["provenance"]["policy"] for r in EpisodeStore(path).records} for split, path in paths.items()}
    assert policies == {"train_rollouts": {"bc-policy"}, "eval_demos": {"expert"}, "eval_rollouts": {"bc-policy"}}
    layouts = {split: {EpisodeStore(path)[i].meta["layout_seed"] for i in range(len(EpisodeStore(path)))}
               for split, path in paths.items()}
    assert layouts == {split: {split_seed(0, split)} for split in paths}  # each split on its own MT1 layouts
    assert len({split_seed(0, s) for s in SPLITS} | {1000, 2000}) == len(SPLITS) + 2  # none is the demos' or
    # the calibration's construction seed


def test_model_selection_never_reads_the_evaluation_stores(tmp_path):
    """Training with early stopping, for every method of the benchmark, runs with the evaluation stores moved
    out of reach: selection can only have used the validation split of the method's own training data."""
    import shutil

    from evta.pipelines.benchmark import (
        METHODS,
        BenchmarkConfig,
        Timings,
        augment_split,
        collect_splits,
        train_method,
    )

    cfg = BenchmarkConfig(tasks=[TASK], episodes=8, demos=1, eval_rollouts=1, methods=list(METHODS), size=16,
                          workers=1, epochs=1, d_model=32, text_encoder="hash", progress_bar=False, threads=1,
                          val_fraction=0.4)
    timings = Timings(tmp_path / "timings.json")
    paths = collect_splits(cfg, 0, tmp_path / "data", timings)
    augment_split(paths["train_rollouts"], tmp_path / "data" / "train_rollouts_soft", cfg.obs_set)
    paths["train_rollouts_soft"] = tmp_path / "data" / "train_rollouts_soft"
    hidden = tmp_path / "hidden"
    hidden.mkdir()
    for split in ("eval_demos", "eval_rollouts"):
        shutil.move(str(paths[split]), str(hidden / split))
    for method in METHODS:
        model = train_method(cfg, method, 0, paths, tmp_path / "runs", timings)
        log = model.training_log
        assert log["val_episodes"] > 0 and log["best_epoch"] == 0, method  # selected, on its own split
    assert not paths["eval_demos"].exists() and not paths["eval_rollouts"].exists()


def test_a_second_demonstrator_gets_its_own_voc_and_vroc_columns(tmp_path):
    """--cross-demos: the successes of the policy the training rollouts did not come from (the BC policy beside
    noisy-expert data), scored as demonstrations and reported beside the scripted experts' VOC / VROC."""
    import torch

    from evta.eval.evaluate import evaluate
    from evta.models.reward_model import ModelConfig, RewardModel
    from evta.pipelines.benchmark import (
        CROSS_SPLIT,
        BenchmarkConfig,
        Timings,
        collect_splits,
        evaluate_method,
        report_markdown,
    )

    cfg = BenchmarkConfig(tasks=[TASK], episodes=1, demos=2, eval_rollouts=2, methods=["td"], size=16, workers=1,
                          cross_demos=4, bc_schedule=str(schedule(tmp_path / "bc.json", num_demos=4, max_steps=120,
                                                                  bc_epochs=200)),
                          progress_bar=False)
    assert cfg.cross_policy == "bc"
    timings = Timings(tmp_path / "timings.json")
    paths = collect_splits(cfg, 0, tmp_path / "data", timings)
    cross = EpisodeStore(paths[CROSS_SPLIT])
    assert {r["provenance"]["policy"] for r in cross.records} == {"bc-policy"} and len(cross) == 4
    torch.manual_seed(0)
    spec = {k: v for k, v in cross.records[0]["spec"].items() if k != "state"}
    model = RewardModel(ModelConfig(obs_spec=spec, window=5, stride=2, text_encoder="hash", d_model=32,
                                    n_layers=1, n_heads=2, conv_channels=(8, 16))).eval()
    (tmp_path / "runs" / "td").mkdir(parents=True)
    results = evaluate_method(cfg, "td", 0, model, paths, tmp_path / "runs", timings)
    alone = evaluate(model, cross, [], every=cfg.every)
    successes = sum(r["success"] for r in cross.records)
    assert results["tasks"][TASK]["n_cross_demos"] == successes == alone["tasks"][TASK]["n_demos"]
    assert successes >= 2  # (4 demos clone a policy that closes the drawer most of the time)
    assert results["average"]["voc_cross"] == pytest.approx(alone["average"]["voc"])
    assert results["average"]["vroc_cross"] == pytest.approx(alone["average"]["vroc"])
    main = evaluate(model, EpisodeStore(paths["eval_demos"]), EpisodeStore(paths["eval_rollouts"]), every=cfg.every)
    assert results["average"]["voc"] == pytest.approx(main["average"]["voc"])  # the experts' columns unchanged
    info = {"config": cfg.to_dict(), "difficulty": {TASK: "easy"}, "timings": {}, "balance": {}, "selection": {}}
    text = report_markdown({"evta": results}, info, compact=True)
    assert "VOC, other demonstrator ↑" in text
    plain = {"evta": {**results, "average": {k: v for k, v in results["average"].items() if "cross" not in k}}}
    assert "other demonstrator" not in report_markdown(plain, info, compact=True)


def test_the_packaged_schedule_covers_the_demo_tasks_in_the_band():
    """What `evta calibrate-bc --tasks demo --calibration-layouts fresh --episodes 80` measured: every task of the
    `demo` (and `policy`) preset has an entry whose fresh-seed success lies in 35-65 %, each calibration
    rollout on its own layout (the rate of the task's layout distribution, not of one construction seed's 50)."""
    from evta.envs.tasks import resolve_tasks

    data = json.loads(bc.BC_SCHEDULE_PATH.read_text())["tasks"]
    for task in resolve_tasks(["demo"]):
        entry = bc.bc_entry(task)
        raw = data[task]
        assert 0.35 <= raw["success_rate"] <= 0.65 and raw["in_band"] and raw["episodes"] == 80, task
        assert (entry.demo_layout_seed, raw["calibration_layouts"]) == (1000, "fresh"), task
