"""`evta demo`: presets and split bookkeeping (fast), and one end-to-end smoke run on MetaWorld (slow).

The smoke run is the real pipeline (rendered MetaWorld rollouts, soft-target augmentation, four trained
methods, evaluation, report) at a size that only checks the plumbing, not the numbers.
"""

import json
import math
import re

import numpy as np
import pytest

from evta import Episode, EpisodeStore
from evta.envs.tasks import difficulty_of
from evta.pipelines.benchmark import (
    METHODS,
    PRESETS,
    SPLITS,
    BenchmarkConfig,
    check_disjoint,
    data_balance,
    preset_config,
    split_seed,
    training_order,
)


def test_presets_cover_the_difficulty_levels():
    demo = preset_config("demo")
    assert len(demo.tasks) >= 6
    assert {difficulty_of(t) for t in demo.tasks} == {"easy", "medium", "hard", "very_hard"}
    assert demo.demos >= 30
    full = preset_config("full")
    levels = [difficulty_of(t) for t in full.tasks]
    assert all(levels.count(level) >= 2 for level in ("easy", "medium", "hard", "very_hard"))
    assert len(full.seeds) == 3 and full.demos >= 30
    policy = preset_config("policy")  # the paper's protocol on the demo tasks: BC-policy rollouts, 5 seeds
    assert policy.tasks == demo.tasks and policy.rollouts == "bc" and demo.rollouts == "noisy"
    assert len(policy.seeds) == 5 and policy.eval_rollouts >= 40 and policy.min_steps == -1
    assert set(PRESETS) == {"smoke", "demo", "policy", "full"}


def test_overrides_and_validation():
    cfg = preset_config("demo", tasks=["push-v3"], seeds=[3, 4], episodes=7, epochs=None)
    assert cfg.tasks == ["push-v3"] and cfg.seeds == [3, 4] and cfg.episodes == 7
    assert cfg.epochs == PRESETS["demo"]["epochs"]  # None means "keep the preset's"
    assert cfg.n_train_demos == 7  # the progress baseline gets the same episode budget by default
    with pytest.raises(ValueError, match="unknown method"):
        BenchmarkConfig(methods=["td", "ppo"])
    with pytest.raises(ValueError, match="unknown preset"):
        preset_config("huge")
    with pytest.raises(ValueError, match="--episodes"):
        preset_config("smoke", episodes=0)
    with pytest.raises(ValueError, match="multiple of --frame-skip"):
        preset_config("smoke", frame_skip=3)


def _demo_cli(argv):
    import argparse

    from evta.cli import demo
    from evta.config import explicit_fields

    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    args = parser.parse_args(["--out", "x", *argv])
    return args, preset_config(args.preset, **explicit_fields(BenchmarkConfig, args, skip=("preset", "progress_bar")))


def test_every_demo_option_comes_from_the_config_and_an_explicit_flag_beats_the_preset():
    from evta.config import option_fields

    # every field is an option (the training settings' too): the config is the one place options, defaults and
    # help live
    args, cfg = _demo_cli([])
    defaults = {f.name: default for _, f, default, _ in option_fields(BenchmarkConfig)}
    for name in defaults:
        assert hasattr(args, name), name
    assert cfg.epochs == PRESETS["demo"]["epochs"] and cfg.patience == PRESETS["demo"]["patience"]
    # a flag equal to the dataclass default still overrides the preset's value
    default_epochs = defaults["epochs"]
    assert default_epochs == BenchmarkConfig().epochs == 2
    assert default_epochs != PRESETS["demo"]["epochs"]
    _, cfg = _demo_cli(["--epochs", str(default_epochs), "--patience", "0", "--seed", "4", "5"])
    assert cfg.epochs == default_epochs and cfg.patience == 0 and cfg.seeds == [4, 5]
    # the presets' target interval (chosen on validation data) reaches TD's training config; the paper's
    # K = 16 stays the dataclass default and is one flag away
    from evta.pipelines.benchmark import train_config

    _, cfg = _demo_cli([])
    assert cfg.ema_every == PRESETS["demo"]["ema_every"] == 4
    assert train_config(cfg, "td", 0, None).ema_every == 4
    _, cfg = _demo_cli(["--ema-every", "16"])
    assert cfg.ema_every == 16 == defaults["ema_every"]
    assert train_config(_demo_cli([])[1], "mc", 0, None).ema_every == 16  # TD's setting: MC keeps the default
    _, cfg = _demo_cli(["--preset", "smoke", "--methods", "td", "mc", "--progress-failures", "--stride", "4",
                        "--precision", "bf16-target"])
    assert cfg.methods == ["td", "mc"] and cfg.progress_failures and cfg.stride == 4
    assert cfg.precision == "bf16-target" and cfg.tasks == preset_config("smoke").tasks
    assert train_config(cfg, "mc", 0, None).val_split == "episode"
    _, cfg = _demo_cli(["--val-split", "layout"])
    assert cfg.val_split == "layout" and train_config(cfg, "td", 0, None).val_split == "layout"


def test_split_seeds_are_distinct():
    seeds = [split_seed(s, split) for s in range(5) for split in SPLITS]
    assert len(set(seeds)) == len(seeds)


def test_methods_train_longest_first_and_every_method_has_a_place():
    assert sorted(training_order(list(METHODS))) == sorted(METHODS)
    assert training_order(["mc", "progress", "td", "td_soft"]) == ["td", "td_soft", "progress", "mc"]
    assert training_order(["mc", "td"]) == ["td", "mc"]


def _episode(task: str, success: bool, seed: int) -> Episode:
    state = np.zeros((4, 3), np.float32)
    return Episode(task=task, observations={"state": state}, success=success, meta={"env_name": task})


def test_check_disjoint_and_balance(tmp_path):
    a, b = EpisodeStore(tmp_path / "a"), EpisodeStore(tmp_path / "b")
    a.append(_episode("push-v3", True, 1), source="metaworld", task="push-v3", seed=1)
    a.append(_episode("push-v3", False, 2), source="metaworld", task="push-v3", seed=2)
    b.append(_episode("push-v3", True, 3), source="metaworld", task="push-v3", seed=3)
    check_disjoint({"train_rollouts": a.root, "eval_rollouts": b.root})
    balance = data_balance({"train_rollouts": a.root}, ["push-v3"])
    assert balance["train_rollouts"]["push-v3"] == {"episodes": 2, "successes": 1, "frames": 8}
    b.append(_episode("push-v3", False, 2), source="metaworld", task="push-v3", seed=2)
    with pytest.raises(RuntimeError, match="seed 2.*train_rollouts"):
        check_disjoint({"train_rollouts": a.root, "eval_rollouts": b.root})


SMOKE = ["demo", "--preset", "smoke", "--episodes", "4", "--train-demos", "3", "--demos", "2",
         "--eval-rollouts", "4", "--epochs", "1", "--workers", "1", "--size", "32", "--d-model", "32",
         "--text-encoder", "hash", "--threads", "2", "--no-progress"]


@pytest.mark.metaworld
@pytest.mark.slow
def test_demo_smoke_end_to_end(tmp_path, monkeypatch):
    pytest.importorskip("metaworld")
    pytest.importorskip("torch")
    monkeypatch.setenv("MUJOCO_GL", "egl")
    from evta.cli import main

    out = tmp_path / "demo"
    assert main([*SMOKE, "--out", str(out)]) == 0

    results = json.loads((out / "results.json").read_text())
    assert set(results) == {name for name, *_ in METHODS.values()}
    task = "drawer-close-v3"
    for name, res in results.items():
        assert set(res) >= {"average", "tasks"}
        for scope in (res["average"], res["tasks"][task]):
            for key in ("voc", "vroc", "mse", "brier", "ece"):
                assert isinstance(scope[key], float) and math.isfinite(scope[key]), (name, key)
                assert 0.0 <= scope[key] <= 1.0 or key in ("voc", "vroc")
            assert -1.0 <= scope["voc"] <= 1.0 and -1.0 <= scope["vroc"] <= 1.0
            # τ_a exists exactly when the held-out rollouts of the task have both outcomes
            both = res["tasks"][task]["n_success"] > 0 and res["tasks"][task]["n_failure"] > 0
            assert (scope["tau_a"] is not None) == both, name
        assert res["tasks"][task]["n_demos"] == 2 and res["tasks"][task]["n_rollouts"] == 4

    info = json.loads((out / "benchmark.json").read_text())
    # the methods were trained two at a time in spawned processes (--jobs 2 by default, threads shared),
    # and each process's training time reached timings.json
    assert info["config"]["jobs"] == 2
    assert {f"seed0/train/{m}" for m in METHODS} <= set(json.loads((out / "timings.json").read_text()))
    for m in METHODS:
        assert json.loads((out / "runs" / "seed0" / m / "train_log.json").read_text())["config"]["threads"] == 1
    balance = info["balance"]["0"]
    assert balance["train_rollouts"][task]["episodes"] == 4
    assert balance["train_demos"][task]["episodes"] == 3
    assert balance["eval_demos"][task] == {"episodes": 2, "successes": 2,
                                           "frames": balance["eval_demos"][task]["frames"]}
    for split in SPLITS:  # each split's provenance records its own collection seed as the round
        records = EpisodeStore(out / "data" / "seed0" / split).records
        assert {r["provenance"]["round"] for r in records} == {SPLITS[split][1]}
    # every method's figures are its own model's on the held-out stores: evaluated again here, they agree
    from evta.eval.evaluate import evaluate
    from evta.models.reward_model import RewardModel

    data = out / "data" / "seed0"
    for method, (name, *_) in METHODS.items():
        model = RewardModel.from_pretrained(out / "runs" / "seed0" / method / "model")
        again = evaluate(model, EpisodeStore(data / "eval_demos"), EpisodeStore(data / "eval_rollouts"),
                         every=info["config"]["every"])
        for key in ("voc", "vroc", "mse", "brier", "ece"):
            assert results[name]["tasks"][task][key] == pytest.approx(again["tasks"][task][key], abs=1e-6), \
                (method, key)
    # td_soft trains on the augmented copy: failures carry soft targets below 1, successes 1.0
    soft = EpisodeStore(out / "data" / "seed0" / "train_rollouts_soft").records
    assert all((r["target"] == 1.0) == r["success"] for r in soft)

    report = (out / "REPORT.md").read_text()
    assert "0.80" in report and "0.44" in report and "differ" in report  # the paper's row and the caveat
    assert task in report and "success balance" in report
    # the terminal-MSE split: one row per method, and its parts add up to the method's MSE
    split = report.split("Where the terminal MSE comes from", 1)[1].split("\n#", 1)[0]
    assert sum(line.startswith("| eVTA (TD) |") for line in split.splitlines()) == 1
    for name, res in results.items():
        avg = res["average"]
        total = sum(avg[k] for k in ("mse_success_high", "mse_success_low", "mse_failure_low", "mse_failure_high"))
        assert total == pytest.approx(avg["mse"]), name
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert {"methods.png", "reliability.png", "rollouts_evta.png", "demos_progress.png"} <= set(pngs)
    assert all((out / "plots" / p).stat().st_size > 2000 for p in pngs)
    images = re.findall(r"^!\[[^\n]*\]\(([^()\s]+)\)$", report, flags=re.M)
    assert len(images) == 2 + 2 * len(METHODS)
    for image in images:
        assert (out / image).exists(), image

    # Resuming the finished run collects and trains nothing (no step timing changes) and reproduces the
    # results exactly.
    timings_before = json.loads((out / "timings.json").read_text())
    assert main([*SMOKE, "--out", str(out)]) == 0
    assert json.loads((out / "results.json").read_text()) == results
    assert json.loads((out / "timings.json").read_text()) == timings_before

    # The docs block: generated from the run, replaced in place (prose outside kept), plots copied;
    # the compact form has the average table and the goal check only.
    from evta.pipelines.benchmark import update_results_doc

    doc = tmp_path / "docs" / "RESULTS.md"
    doc.parent.mkdir()
    doc.write_text("intro\n\n<!-- measured:smoke:start -->\nold\n<!-- measured:smoke:end -->\n\nafter\n")
    update_results_doc(doc, "smoke", out, tmp_path / "docs" / "images")
    update_results_doc(doc, "smoke_compact", out, tmp_path / "docs" / "images", compact=True)
    text = doc.read_text()
    assert text.startswith("intro\n") and "\nafter\n" in text and "\nold\n" not in text
    assert text.count("<!-- measured:smoke:start -->") == 1 and text.count("<!-- measured:smoke_compact:end -->") == 1
    full, compact = text.split("<!-- measured:smoke_compact:start -->")
    assert "Per difficulty level" in full and "images/smoke_methods.png" in full
    assert (tmp_path / "docs" / "images" / "smoke_methods.png").exists()
    assert "Average over tasks" in compact and "Goals for eVTA" in compact
    assert "Per difficulty level" not in compact and "![" not in compact
    assert not list((tmp_path / "docs" / "images").glob("smoke_compact_*"))


def test_expert_training_demos_are_collected_only_for_the_progress_baseline():
    assert preset_config("smoke", methods=["td", "mc"]).needed_splits() == ["train_rollouts", "eval_demos",
                                                                           "eval_rollouts"]
    assert preset_config("smoke", methods=["td", "progress"]).needed_splits() == list(SPLITS)


def test_the_data_table_has_one_cell_per_column_with_and_without_training_demos():
    from evta.pipelines.benchmark import balance_markdown

    tasks = ["push-v3", "hammer-v3"]
    row = {t: {"episodes": 4, "successes": 2, "frames": 40} for t in tasks}
    for splits in (list(SPLITS), ["train_rollouts", "eval_demos", "eval_rollouts"]):
        info = {"config": {"tasks": tasks}, "difficulty": {t: "medium" for t in tasks},
                "balance": {"0": {split: row for split in splits}}}
        header, _, *rows = balance_markdown(info).strip().splitlines()
        assert len(rows) == len(tasks)
        assert all(r.count("|") == header.count("|") for r in rows), (header, rows)
        assert ("not collected" in rows[0]) == ("train_demos" not in splits)


def test_goal_lines_follow_the_preset_and_count_the_metrics_ahead_of_the_baseline():
    """The policy preset checks eVTA (TD) against its own goals (the paper's protocol) and against being ahead
    of MC on at least 3 of the 4 metrics; the demo preset (and any preset without goals of its own) against
    the demo goals, with the count but no goal on it."""
    from evta.pipelines.benchmark import POLICY_GOALS, goal_lines

    td = {"average": {"voc": 0.87, "vroc": 0.82, "mse": 0.055, "tau_a": 0.92}}
    mc = {"average": {"voc": 0.90, "vroc": 0.80, "mse": 0.060, "tau_a": 0.91}}
    policy = goal_lines({"evta": td, "mc": mc}, "policy")
    assert policy == [
        "- voc: 0.870 (goal >= 0.85) — met; does not beat MC regression (0.900)",
        "- vroc: 0.820 (goal >= 0.8) — met; beats MC regression (0.800)",
        "- mse: 0.055 (goal <= 0.06) — met; beats MC regression (0.060)",
        "- tau_a: 0.920 (goal >= 0.93) — MISSED; beats MC regression (0.910)",
        "- ahead of MC regression on 3 of 4 metrics (goal >= 3) — met"]
    assert [g[0] for g in POLICY_GOALS] == ["voc", "vroc", "mse", "tau_a"]
    worse = goal_lines({"evta": td, "mc": {"average": {**mc["average"], "mse": 0.05}}}, "policy")
    assert worse[-1] == "- ahead of MC regression on 2 of 4 metrics (goal >= 3) — MISSED"
    for preset in ("demo", "full", None):
        lines = goal_lines({"evta": td, "mc": mc}, preset)
        assert lines[0] == "- voc: 0.870 (goal >= 0.9) — MISSED; does not beat MC regression (0.900)"
        assert lines[-1] == "- ahead of MC regression on 3 of 4 metrics"
    assert goal_lines({"evta": td}, "policy")[-1].startswith("- tau_a")  # no baseline run: no count


def test_terminal_val_metric_reaches_td_and_mc_and_progress_keeps_its_own(tmp_path):
    from evta.pipelines.benchmark import train_config

    cfg = preset_config("smoke", val_metric="terminal_mse")
    assert [train_config(cfg, m, 0, tmp_path).val_metric for m in ("td", "mc", "progress")] == \
        ["terminal_mse", "terminal_mse", "brier"]
