"""The shared benchmark helpers: refusing to time on a busy machine, and the time-to-quality table's arithmetic."""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
for folder in ("paper", "ablations", "leakage"):
    sys.path.insert(0, str(ROOT / "experiments" / folder))

import _common  # noqa: E402
import time_to_quality  # noqa: E402


def test_busy_machine_is_refused_unless_told(monkeypatch, capsys):
    monkeypatch.setattr(_common.os, "getloadavg", lambda: (3.2, 2.0, 1.0))
    with pytest.raises(SystemExit, match="load average is 3.2"):
        _common.require_idle(argparse.Namespace(busy_ok=False), "bench_x")
    assert _common.require_idle(argparse.Namespace(busy_ok=True), "bench_x") == 3.2
    assert "load average 3.2" in capsys.readouterr().out
    monkeypatch.setattr(_common.os, "getloadavg", lambda: (0.1, 0.2, 0.3))
    assert _common.require_idle(argparse.Namespace(busy_ok=False), "bench_x") == 0.1


def test_busy_cores_is_a_fraction_of_the_machine():
    busy = _common.busy_cores(0.2)
    assert busy is None or 0.0 <= busy <= (_common.os.cpu_count() or 1) + 1e-6


def _fake_run(tmp_path: Path) -> Path:
    run = tmp_path / "baseline"
    run.mkdir()
    (run / "timings.json").write_text(json.dumps({
        "seed0/collect/train_rollouts": 100.0, "seed0/collect/eval_demos": 20.0, "seed0/augment": 5.0,
        "seed0/train/td": 300.0, "seed0/train/td_soft": 250.0, "seed0/train/mc": 120.0,
        "seed0/train/progress": 200.0, "seed0/eval/td": 10.0, "seed0/eval/mc": 12.0,
        "seed1/train/td": 999.0}))
    avg = {"voc": 0.8, "vroc": 0.9, "mse": 0.05, "tau_a": 0.95}
    (run / "results.json").write_text(json.dumps({time_to_quality.results_key("td"): {"average": avg},
                                                  time_to_quality.results_key("mc"): {"average": {**avg, "voc": 0.7}}}))
    (run / "benchmark.json").write_text(json.dumps({
        "config": {"methods": ["td", "td_soft", "mc", "progress"], "jobs": 2},
        "selection": {"0": {"td": {"best_val_score": 0.1, "best_epoch": 7, "history": [{}] * 12}}}}))
    return run


def test_time_to_quality_reads_a_run_stage_by_stage(tmp_path):
    from evta.pipelines.benchmark import METHODS

    row = time_to_quality.read_run(_fake_run(tmp_path), seed=0)
    stages = row["stages"]
    assert stages["collect_s"] == 120.0 and stages["augment_s"] == 5.0 and stages["eval_s"] == 22.0
    assert stages["train_sum_s"] == 300.0 + 250.0 + 120.0 + 200.0  # seed 1's entry is not seed 0's
    td = row["methods"]["td"]
    assert td["voc"] == 0.8 and td["best_epoch"] == 7 and td["epochs_run"] == 12 and td["train_s"] == 300.0
    assert row["methods"]["mc"]["voc"] == 0.7
    assert row["methods"]["progress"]["voc"] is None  # not in results.json: reported as missing, not invented
    assert time_to_quality.results_key("td") == METHODS["td"][0]


def test_spread_check_marks_only_metrics_worse_by_more_than_the_spread(tmp_path):
    base = {"variant": "baseline", "methods": {"td": {"voc": 0.80, "vroc": 0.90, "mse": 0.050, "tau_a": 0.95}}}
    other = {"variant": "x", "methods": {"td": {"voc": 0.70, "vroc": 0.89, "mse": 0.052, "tau_a": 0.99}}}
    spread = tmp_path / "results.json"
    spread.write_text(json.dumps({time_to_quality.results_key("td"): {
        "std": {"average": {"voc": 0.05, "vroc": 0.05, "mse": 0.01, "tau_a": 0.02}}}}))
    time_to_quality.within_spread([base, other], spread)
    assert other["methods"]["td"]["holds_within_spread"] == {"voc": False, "vroc": True, "mse": True, "tau_a": True}


def test_main_job_time_counts_lent_collection_once(tmp_path, monkeypatch):
    import subprocess

    src = _fake_run(tmp_path)  # the run that lends its data
    (src / "data" / "seed0").mkdir(parents=True)
    out = tmp_path / "ttq"
    (out / "baseline").mkdir(parents=True)
    for name in ("results.json", "benchmark.json"):
        (out / "baseline" / name).write_text((src / name).read_text())
    # the variant's own process trained and evaluated for 700 s; its timings are the trained methods'
    (out / "baseline" / "timings.json").write_text(json.dumps({"seed0/train/td": 650.0, "seed0/eval/td": 10.0,
                                                               "seed0/eval/mc": 12.0}))
    monkeypatch.setattr(subprocess, "call", lambda *a, **k: 0)
    args = argparse.Namespace(seed=0, preset="demo", demo_args=[])
    ticks = iter([100.0, 800.0])
    monkeypatch.setattr(time_to_quality.time, "perf_counter", lambda: next(ticks))
    row = time_to_quality.run_variant("baseline", out, args, data_from=src)
    stages = row["stages"]
    assert row["data_lent"] and row["wall_s"] == 700.0
    assert stages["collect_s"] == 120.0 and stages["augment_s"] == 5.0  # the lender's times
    assert stages["train_wall_s"] == 700.0 - 22.0
    assert stages["main_job_s"] == 700.0 + 120.0 + 5.0
    assert (out / "baseline" / "data" / "seed0").is_symlink()


def test_rl_table_pairs_cells_and_counts_mixed_groups():
    import rl_table
    from evta import Episode

    def ep(seed, success):
        return Episode(task="t", observations={"state": np.zeros((3, 2), np.float32)}, success=success,
                       meta={"seed": seed})

    gate = [ep(1, True), ep(1, False), ep(2, False), ep(2, False), ep(3, True), ep(3, True), ep(4, True), ep(4, False)]
    mixed = rl_table.mixed_fraction(gate)
    assert mixed["groups"] == 4 and mixed["mixed_fraction"] == 0.5 and mixed["stochastic_success"] == 0.5
    cells = []
    for task in ("a", "b"):
        for seed in range(3):
            for reward, gain in (("evta", 0.2), ("sparse", 0.05), ("mc", 0.2)):
                cells.append({"task": task, "seed": seed, "reward": reward, "bc_success": 0.3,
                              "final_success": 0.3 + gain + 0.01 * seed, "obs_set": "privileged"})
    paired = rl_table.comparisons(cells, ["sparse", "mc", "evta"])
    assert set(paired) == {"sparse", "mc", "bc"}
    assert paired["sparse"]["mean"] == pytest.approx(0.15) and paired["sparse"]["wins"] == 6
    assert paired["sparse"]["p"] == pytest.approx(2 / 64)  # 6 pairs, all positive: exact sign-flip p
    assert paired["mc"]["mean"] == pytest.approx(0.0) and paired["mc"]["ties"] == 6
    assert paired["bc"]["mean"] == pytest.approx(0.21)
    assert paired["sparse"]["p_holm"] >= paired["sparse"]["p"]
    assert [rl_table.fmt_p(p) for p in (0.1875, 2 / 2 ** 18)] == ["0.1875", "7.6e-06"]  # never printed as 0


def test_validation_figures_at_equal_steps_come_from_the_last_epoch_before():
    import validation_metrics

    history = [{"epoch": 0, "step": 40, "val_score": 0.3, "val_terminal_mse": 0.2, "val_tau_a": 0.5},
               {"epoch": 1, "step": 80, "val_score": 0.2, "val_terminal_mse": 0.1, "val_tau_a": 0.9},
               {"epoch": 2, "step": 120, "train_loss": 0.1}]  # an epoch without validation does not count
    assert validation_metrics.at_step(history, 39) == {"epoch": None}
    assert validation_metrics.at_step(history, 80)["val_tau_a"] == 0.9
    assert validation_metrics.at_step(history, 79) == {"epoch": 0, "at_step": 40, "val_score": 0.3,
                                                       "val_terminal_mse": 0.2, "val_tau_a": 0.5}
    assert validation_metrics.at_step(history, 500)["epoch"] == 1
    assert validation_metrics.at_step([{"epoch": 0, "step": 9, "val_score": 0.4}], 10) == {
        "epoch": 0, "at_step": 9, "val_score": 0.4}  # a log from before the per-epoch terminal figures


def test_rl_table_trains_td_reward_models_with_its_own_target_interval(tmp_path):
    import rl_table
    from evta.envs.synthetic import make_dataset

    walks = make_dataset(24, seed=1)[0]
    args = rl_table.TableConfig(rm_epochs=1, rm_patience=1, rm_val_fraction=0.25, rm_ema_every=4)
    info = rl_table.train_reward("evta", walks, "privileged", tmp_path / "rm_evta", args)
    assert info["ema_every"] == 4 and info["epochs_run"] == 1
    assert (tmp_path / "rm_evta.run/checkpoint.safetensors").exists()  # a table stopped mid-training resumes it
    assert info["resumed"] is False  # a fresh model's "seconds" is its whole training time
    log = json.loads((tmp_path / "rm_evta.train.json").read_text())
    assert log == json.loads(json.dumps(info))
    mc = rl_table.train_reward("mc", walks, "privileged", tmp_path / "rm_mc", args)
    assert mc["ema_every"] == 16  # no target network: MC keeps the default, whatever the option
    # a finished model is reused only with the same setting
    assert rl_table.train_reward("evta", walks, "privileged", tmp_path / "rm_evta", args) == log
    args.rm_ema_every = 16
    with pytest.raises(SystemExit, match="--rm-ema-every 4, not 16"):
        rl_table.train_reward("evta", walks, "privileged", tmp_path / "rm_evta", args)


def _serve_result(rps: float, wps: float, wrong: int = 0) -> dict:
    workload = {"throughput_rps": rps, "latency_ms_p50": 100.0, "latency_ms_p99": 200.0, "model_call_ms_p50": 50.0,
                "wrong_answers": wrong, "error_count": 0}
    from evta.results import make_result

    return make_result("bench_serve", rows=[{"workload": "online", "windows_per_s": rps, **workload},
                                            {"workload": "episode", "windows_per_s": wps, **workload,
                                             "throughput_rps": wps / 50, "wrong_answers": 0}],
                       machine_info={"load_average_at_start": 0.2})


def test_serve_alternate_rotates_and_pairs_rounds(tmp_path):
    import serve_alternate as alt

    assert [alt.order(["a", "b", "c"], r) for r in (1, 2, 3, 4)] == [
        ["a", "b", "c"], ["b", "c", "a"], ["c", "a", "b"], ["a", "b", "c"]]
    for r, (new, old) in enumerate([(60, 50), (55, 56), (70, 52)], start=1):
        (tmp_path / f"new_{r}.json").write_text(json.dumps(_serve_result(new, 10 * new, wrong=r == 2)))
        (tmp_path / f"old_{r}.json").write_text(json.dumps(_serve_result(old, 10 * old)))
    (tmp_path / "new_4.json").write_text(json.dumps(_serve_result(99, 990)))  # no partner: not paired
    summary = alt.summarise(["new", "old"], tmp_path, "old")
    assert summary["arms"]["new"]["rounds"] == [1, 2, 3, 4] and summary["arms"]["new"]["wrong"] == 1
    paired = summary["paired"]["new"]
    assert paired["rounds"] == [1, 2, 3]
    assert paired["rps"]["mean"] == pytest.approx((10 - 1 + 18) / 3)
    assert (paired["rps"]["wins"], paired["rps"]["losses"]) == (2, 1)
    assert paired["episode_wps"]["mean"] == pytest.approx(90.0)
    assert "old" not in summary["paired"]
    (tmp_path / "new_x_7.json").write_text(json.dumps(_serve_result(1, 10)))  # an arm named new_x is not new's
    both = alt.summarise(["new", "new_x", "old"], tmp_path, "old")["arms"]
    assert both["new"]["rounds"] == [1, 2, 3, 4] and both["new_x"]["rounds"] == [7]
    (tmp_path / "new_x_7.json").unlink()
    (tmp_path / "bad_1.json").write_text(json.dumps({"meta": {}, "results": []}))  # not in the result schema
    with pytest.raises(SystemExit, match="bad_1.json"):
        alt.summarise(["bad", "old"], tmp_path, "old")
    with pytest.raises(SystemExit, match="NAME=SRC"):
        alt.parse_arms(["new", "old=src"])


def test_the_rl_table_writes_its_tables_into_a_doc_between_markers(tmp_path, monkeypatch):
    import rl_table
    from evta.pipelines.benchmark import write_measured_block

    doc = tmp_path / "RL.md"
    doc.write_text("# prose before\n\n<!-- measured:rl_table:start -->\nold table\n<!-- measured:rl_table:end -->\n\n"
                   "prose after\n")
    monkeypatch.setattr(sys, "argv", ["rl_table.py", "--summary-only", "--out-dir", str(tmp_path / "table"),
                                      "--doc", str(doc)])
    rl_table.main()
    text = doc.read_text()
    table = (tmp_path / "table/table.md").read_text()
    assert text == ("# prose before\n\n<!-- measured:rl_table:start -->\n" + table.rstrip()
                    + "\n<!-- measured:rl_table:end -->\n\nprose after\n")
    # the command it quotes is the table's, not where this summary was written
    assert f"Command: `experiments/paper/rl_table.py --out-dir {tmp_path / 'table'}`." in table
    assert rl_table.run_options(["--doc", "x.md", "--workers", "2", "--doc=y.md", "--background"]) == ["--workers", "2"]
    # without markers the block is appended, and writing it again replaces it rather than adding another
    other = tmp_path / "other.md"
    other.write_text("intro\n")
    write_measured_block(other, "x", "first")
    write_measured_block(other, "x", "second\n")
    assert other.read_text() == "intro\n\n<!-- measured:x:start -->\nsecond\n<!-- measured:x:end -->\n"


def test_the_paper_rl_scripts_take_typed_configs(capsys):
    """rl_table.py's and rler_compare.py's options are typed configs parsed by the machinery of the evta commands,
    those both take written once (PaperOptions); the algorithms' --<algo>-<field> options follow rl_table's."""
    import dataclasses
    import pickle

    import _paper_options
    import rl_table
    import rler_compare

    parser = rl_table.build_parser()
    assert {"--num-demos", "--background", "--doc", "--summary-only", "--grpo-advantage", "--ppo-gamma"} <= set(
        parser._option_string_actions)
    cfg = parser.parse_args(["--num-demos", "push-v3=3", "hammer-v3=1", "--grpo-advantage", "step", "--pilot"])
    assert isinstance(cfg, rl_table.TableConfig) and cfg.pilot and cfg.seeds == [0, 1, 2, 3, 4, 5]
    assert cfg.num_demos == [("push-v3", 3), ("hammer-v3", 1)] and rl_table.num_demos(cfg, "hammer-v3") == 1
    assert rl_table.algorithm(cfg).config.advantage == "step"
    assert pickle.loads(pickle.dumps(cfg)) == cfg  # handed to the worker processes
    values = _paper_options.option_values(cfg)  # what table.json records, as the namespace's vars did
    assert values["grpo_advantage"] == "step" and "algorithm_options" not in values
    assert json.loads(json.dumps(values))["num_demos"] == [["push-v3", 3], ["hammer-v3", 1]]
    for bad in ("push-v3=0", "push-v3"):
        with pytest.raises(SystemExit):
            rl_table.build_parser().parse_args(["--num-demos", bad])
        assert f"argument --num-demos: {bad!r}: expected TASK=N with N >= 1" in capsys.readouterr().err

    args = rler_compare.build_parser().parse_args(["--task", "push-v3", "--arms", "D", "A"])
    assert isinstance(args, rler_compare.CompareConfig) and args.arms == ["A", "D"] and args.seeds == [0, 1, 2, 3]
    assert "--grpo-advantage" not in rler_compare.build_parser()._option_string_actions  # its --iql-beta is RLER's
    assert rler_compare.build_parser().parse_args(["--pilot"]).task is None
    with pytest.raises(SystemExit):
        rler_compare.build_parser().parse_args([])
    assert "--task is required (run --pilot first to choose one)" in capsys.readouterr().err
    shared = _paper_options.PaperOptions.__dataclass_fields__
    for config, renamed in ((rl_table.TableConfig, {}), (rler_compare.CompareConfig, {"workers": "parallel"})):
        for name, field in shared.items():
            assert config.__dataclass_fields__[renamed.get(name, name)].metadata["help"] == field.metadata["help"]
    assert dataclasses.fields(rler_compare.CompareConfig)[-1].name == "rler_args"  # after --, not an option


def test_rl_table_counts_the_wall_time_of_a_stopped_sitting_to_its_last_finished_job(tmp_path):
    import rl_table

    path = tmp_path / "runs.json"
    path.write_text(json.dumps([{"started": "2026-01-01 00:00:00", "seconds": 100.0}]))  # an older, finished run
    stopped = rl_table.Sittings(path)
    stopped.start()
    stopped.tick()  # one job finished, then the sitting was killed
    resumed = rl_table.Sittings(path)
    assert len(resumed.entries) == 2 and resumed.entries[1]["finished"] is False
    resumed.start()
    resumed.tick(finished=True)
    wall = rl_table.Sittings(path).wall()
    assert wall["sittings"] == 3 and wall["sittings_stopped"] == 1 and 100.0 <= wall["wall_seconds"] < 110.0
    rl_table.Sittings(path).tick()  # a summary that runs nothing leaves the record alone
    assert rl_table.Sittings(path).wall() == wall


def test_script_options_come_from_typed_configs(monkeypatch):
    """A study's and a benchmark's options are dataclass fields parsed by the machinery of the evta commands;
    an option that several benchmarks share is written once (BenchOptions) and each takes its own default."""
    import bench_scoring
    import stopping_rule
    from evta.results import parse_config
    from evta.training import TrainConfig

    cfg = parse_config(stopping_rule.StoppingRuleConfig, stopping_rule.__doc__,
                       ["--rules", "epochs", "long", "--walks", "12", "--ema-every", "2"])
    assert (cfg.rules, cfg.walks, cfg.ema_every, cfg.seeds) == (["epochs", "long"], 12, 2, [0])
    assert stopping_rule.StoppingRuleConfig.__dataclass_fields__["threads"].metadata["help"] == \
        TrainConfig.__dataclass_fields__["threads"].metadata["help"]  # the training option's own help
    with pytest.raises(SystemExit):
        parse_config(stopping_rule.StoppingRuleConfig, stopping_rule.__doc__, ["--rules", "nope"])
    monkeypatch.setattr(_common.os, "getloadavg", lambda: (0.1, 0.2, 0.3))
    args, load = _common.parse_timing_config(bench_scoring.ScoringConfig, bench_scoring.__doc__, "bench_scoring",
                                             ["--windows", "5", "--threads", "1"])
    assert (args.windows, args.threads, args.repeats, args.size, load) == ([5], 1, 5, 64, 0.1)
    assert args.out.endswith("bench/out/bench_scoring.json")
    fields = bench_scoring.ScoringConfig.__dataclass_fields__
    assert fields["size"].metadata["help"] == _common.BenchOptions.__dataclass_fields__["size"].metadata["help"]


@pytest.mark.metaworld
def test_demo_dips_replays_expert_demos_and_noises_only_the_gripper(tmp_path):
    """``demo_dips.py --gripper-noise`` replays each stored expert demo exactly (same expert, seed and
    layout), then changes only the gripper action; a store that is not expert demos is refused by name."""
    import demo_dips
    from evta.data.collect import collect

    small = {"cameras": ("corner", "gripperPOV"), "size": 16, "frame_skip": 2, "progress": False}
    demos = collect(tmp_path / "demos", ["button-press-v3"], policy="expert", episodes_per_task=1, workers=1,
                    **small)
    demo, envs = demos[0], {}
    replayed = demo_dips.replay(demos, 0, 0.5, envs)
    quiet = demo_dips.replay(demos, 0, 0.0, envs)
    for env in envs.values():
        env.close()
    assert all(np.array_equal(quiet.observations[k], v) for k, v in demo.observations.items())
    n = min(len(demo.actions), len(replayed.actions))
    assert not np.allclose(replayed.actions[:n, 3], demo.actions[:n, 3])
    # Until the gripper's own motion moves anything, the hand follows the same path.
    np.testing.assert_allclose(replayed.actions[0, :3], demo.actions[0, :3])
    assert replayed.observations["proprio"][:, 3].min() < demo.observations["proprio"][:, 3].min()
    noisy = collect(tmp_path / "noisy", ["button-press-v3"], policy="noisy", episodes_per_task=1, workers=1,
                    max_steps=10, **small)
    with pytest.raises(ValueError, match=r"noisy: episode .*field 'meta'.*policy 'noisy-expert'"):
        demo_dips.replay(noisy, 0, 0.5, {})


def test_demo_dips_voc_without_the_deepest_drop_leaves_out_that_anchor_only():
    import demo_dips
    from evta.data.episode import Episode

    curve = np.array([0.1, 0.2, 0.9, 0.05, 0.95, 0.3, 0.99])  # deepest drop 0.85 at index 3, another at 5

    class Model:
        def predict(self, episode, anchors):
            assert np.array_equal(anchors, [3, 6, 9, 12, 15, 18, 21])
            return curve

    episode = Episode("t", {"state": np.zeros((24, 2), np.float32)}, success=True)
    kept = np.delete(curve, 3)
    assert demo_dips.voc_without_deepest_drop(Model(), episode, 3) == pytest.approx((demo_dips.voc(curve), demo_dips.voc(kept)))
    assert demo_dips.voc(curve) < demo_dips.voc(kept) < 1.0  # the other drop still counts


def test_demo_dips_layout_success_reads_the_training_outcomes_nearest_each_demos_layout():
    import demo_dips
    from evta.data.episode import Episode

    def episode(x: float, success: bool) -> Episode:
        state = np.zeros((3, 39), np.float32)
        state[:, 4], state[:, 36] = x, 1.0  # the object's x; the goal fixed
        return Episode("t", {"state": state}, success=success)

    class Store(list):
        @property
        def records(self):
            return [{"task": ep.task, "success": ep.success} for ep in self]

    # Training: failures only at x ≤ 0.05, successes only at x ≥ 1.0; five of each.
    train = Store([episode(0.01 * i, False) for i in range(5)] + [episode(1.0 + 0.01 * i, True) for i in range(5)])
    train.append(episode(0.9, False))  # one failure among the successes' neighbours
    demos = Store([episode(0.02, True), episode(1.04, True), episode(0.96, True)])
    np.testing.assert_allclose(demo_dips.layout_success(train, demos, "t"), [0.0, 1.0, 0.8])
    shares = np.array([0.0, 1.0, 0.8])
    row = demo_dips._layout_row(shares, [-0.5, 0.9, 0.4])
    assert row["hopeless_demos"] == 1 and row["voc_hopeless"] == -0.5
    assert row["voc_elsewhere"] == pytest.approx(0.65) and row["layout_voc_corr"] > 0.9


def test_demo_dips_reads_only_the_successes_of_a_demo_split(tmp_path):
    """A second demonstrator's split holds its failures too; VOC / VROC (and every figure of the script) read
    its successes only, as the benchmark's evaluation does."""
    import demo_dips
    from evta.data.store import EpisodeStore
    from evta.envs.synthetic import make_dataset

    episodes = make_dataset(12, seed=3)[0]
    store = EpisodeStore(tmp_path / "cross")
    for i, ep in enumerate(episodes):
        store.append(ep, source="synthetic", task=ep.task, seed=i)
    wins = demo_dips.Successes(store)
    assert 0 < len(wins) < len(store) and all(r["success"] for r in wins.records)
    assert [wins[i].success for i in range(len(wins))] == [True] * len(wins)
    assert np.array_equal(wins[0].observations["state"],
                          store[[r["success"] for r in store.records].index(True)].observations["state"])
