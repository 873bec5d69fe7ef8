"""RLER: a tiny closed loop on MetaWorld state observations (``obs="privileged"``), its store provenance,
report, resume after a stop and after a SIGKILL (no episode twice, same final state as an uninterrupted
run), and the fixed baseline's matched budgets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")
pytest.importorskip("torch")

from evta.config import option_fields  # noqa: E402
from evta.data.store import open_store  # noqa: E402
from evta.pipelines.rler import RLERConfig, StopRequested, parse_ood, run_rler  # noqa: E402

TINY = dict(task="push-v3", rounds=2, episodes_per_round=3, eval_episodes=2, num_demos=1, bc_epochs=5,
            max_steps=20, reward_epochs=1, d_model=32, n_layers=1, iql_steps=20, iql_batch=64, seed=3,
            baseline="fixed", obs="privileged")
CLI_ARGS = ["--task", "push-v3", "--rounds", "2", "--episodes-per-round", "3", "--eval-episodes", "2",
            "--num-demos", "1", "--bc-epochs", "5", "--max-steps", "20", "--reward-epochs", "1", "--d-model", "32",
            "--n-layers", "1", "--iql-steps", "20", "--iql-batch", "64", "--seed", "3", "--baseline", "fixed",
            "--obs", "privileged"]


def _without_times(obj):
    if isinstance(obj, dict):
        return {k: _without_times(v) for k, v in obj.items() if k not in ("finished", "out", "seconds")}
    if isinstance(obj, list):
        return [_without_times(v) for v in obj]
    return obj


def _final(out: Path) -> dict:
    state = json.loads((out / "state.json").read_text())
    rounds = json.loads((out / "rounds.json").read_text())
    return {"steps": _without_times(state["steps"]), "rounds": _without_times(rounds)}


def _weights(path: Path) -> dict[str, np.ndarray]:
    from safetensors.numpy import load_file

    return load_file(str(path))


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rler") / "reference"
    run_rler(RLERConfig(out=str(out), **TINY))
    return out


def test_rounds_provenance_report_and_matched_baseline(reference: Path) -> None:
    store = open_store(reference / "store")
    prov = [r["provenance"] for r in store.records]
    rollouts = [p for p in prov if p["source"] == "rollout"]
    assert Counter((p["round"], p["policy"]) for p in rollouts) == {(0, "bc"): 3, (1, "rler-1"): 3}
    evals = Counter((p["source"], p["round"], p["policy"]) for p in prov if p["source"] != "rollout")
    for split in ("eval-id", "eval-ood"):
        assert evals[(split, 0, "bc")] == evals[(split, 1, "rler-1")] == evals[(split, 2, "rler-2")] == 2
        assert evals[(split, 2, "fixed")] == 2
    assert all(p["task"] == "push-v3" for p in prov)
    keys = [(p["source"], p["seed"], p["policy"]) for p in prov]
    assert len(keys) == len(set(keys)), "an episode was stored twice"

    data = json.loads((reference / "rounds.json").read_text())
    assert [r["round"] for r in data["rounds"]] == [0, 1]
    for row in data["rounds"]:
        for split, key in (("eval-id", "success_id"), ("eval-ood", "success_ood")):  # round k's policy π_{k+1}
            outcomes = [r["success"] for r in store.records if r["provenance"]["source"] == split
                        and r["provenance"]["policy"] == f"rler-{row['round'] + 1}"]
            assert len(outcomes) == 2 and row[key] == pytest.approx(np.mean(outcomes))
        assert row["quality"]["n"] == 2 and np.isfinite(row["quality"]["mse"])
        assert np.isfinite(row["quality"]["residual"])
    assert data["rounds"][0]["drift"] is None
    drift = data["rounds"][1]["drift"]
    assert drift["n"] == 3 and np.isfinite(drift["residual"])  # M_0 scored on round 1's rollouts
    report = (reference / "REPORT.md").read_text()
    assert "| rler-2 (π_2) | round 1 |" in report and "fixed (matched)" in report
    assert (reference / "rounds.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # matched budgets: the fixed reward model takes the loop's total optimizer steps, the fixed policy
    # R times the per-round IQL updates, on exactly the loop's rollouts
    state = json.loads((reference / "state.json").read_text())["steps"]
    loop_steps = state["r0.reward"]["train_steps"] + state["r1.reward"]["train_steps"]
    assert loop_steps > 0 and state["fixed.reward"]["train_steps"] == state["fixed.reward"]["budget"] == loop_steps
    assert state["fixed.reward"]["train_episodes"] == 6
    assert state["fixed.policy"]["updates"] == 2 * state["r0.policy"]["updates"] == 40
    assert state["fixed.policy"]["transitions"] == state["r1.policy"]["transitions"]  # policy data "all"
    assert data["fixed"]["reward_train_steps"] == loop_steps
    for name in ("p0", "p1", "p2", "fixed"):
        assert (reference / "policies" / name / "policy.safetensors").exists()
    for where in ("rounds/0", "rounds/1", "fixed"):
        assert (reference / where / "reward" / "model" / "model.safetensors").exists()
    # the rounds' policies differ from the start (IQL did update them)
    p0, p2 = _weights(reference / "policies/p0/policy.safetensors"), _weights(reference / "policies/p2/policy.safetensors")
    assert any(not np.array_equal(p0[k], p2[k]) for k in p0)


def test_stop_and_resume_equals_uninterrupted(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "stopped"
    with pytest.raises(StopRequested):
        run_rler(RLERConfig(out=str(out), stop_after="r1.collect", **TINY))
    state = json.loads((out / "state.json").read_text())["steps"]
    assert list(state)[-1] == "r1.collect" and "r1.reward" not in state
    before = len(open_store(out / "store"))
    run_rler(RLERConfig(out=str(out), **TINY))
    store = open_store(out / "store")
    assert len(store) == len(open_store(reference / "store")) and len(store) > before
    assert _final(out) == _final(reference)
    for name in ("p1", "p2", "fixed"):
        a = _weights(out / "policies" / name / "policy.safetensors")
        b = _weights(reference / "policies" / name / "policy.safetensors")
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_sigkill_then_rerun_loses_and_duplicates_nothing(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "evta.cli", "rler", *CLI_ARGS, "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    index = out / "store" / "index.jsonl"
    deadline = time.time() + 120
    # kill while round 0's rollouts are being collected (after at least one episode is committed)
    while time.time() < deadline and proc.poll() is None:
        if index.exists() and sum(1 for line in index.read_text().splitlines()
                                  if '"rollout"' in line) >= 1:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = json.loads((out / "state.json").read_text())["steps"]
    assert "r1.eval" not in done
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=300)
    store = open_store(out / "store")
    keys = [(r["provenance"]["source"], r["provenance"]["seed"], r["provenance"]["policy"]) for r in store.records]
    assert len(keys) == len(set(keys))
    assert len(store) == len(open_store(reference / "store"))
    assert _final(out) == _final(reference)


def test_other_config_is_refused_and_bad_options(reference: Path) -> None:
    with pytest.raises(ValueError, match="state.json.*another configuration"):
        run_rler(RLERConfig(out=str(reference), **{**TINY, "episodes_per_round": 4}))
    with pytest.raises(ValueError, match="--ood"):
        parse_ood("sideways:1")
    with pytest.raises(ValueError, match="--reward-data"):
        RLERConfig(out="x", **{**TINY, "reward_data": "some"})
    with pytest.raises(ValueError, match="--stop-after"):
        RLERConfig(out="x", **{**TINY, "stop_after": "r9.eval"})
    for old, new in (("state", "privileged"), ("images", "cameras")):  # the values before observation sets
        with pytest.raises(ValueError, match=f"--obs '{old}' was renamed: use --obs {new}"):
            RLERConfig(out="x", **{**TINY, "obs": old})
    with pytest.raises(ValueError, match="--obs"):
        RLERConfig(out="x", **{**TINY, "obs": "everything"})
    assert RLERConfig(out="x", **{**TINY, "obs": "cameras"}).env_cameras == ("corner", "gripperPOV")
    assert RLERConfig(out="x", **TINY).env_cameras == ()
    assert parse_ood("shift-x:0.05") == ("shift-x", 0.05) and parse_ood("layouts:7") == ("layouts", 7.0)


def test_cli_help_lists_the_options() -> None:
    from evta.cli import build_parser

    parser = build_parser(only="rler")
    args = parser.parse_args(["rler", "--task", "push-v3", "--out", "o", "--algo", "grpo", "--reward-data", "all"])
    from evta.cli.rler import config_from_args

    cfg = config_from_args(args)
    assert (cfg.algo, cfg.reward_data, cfg.policy_data, cfg.baseline) == ("grpo", "all", "all", "none")
    assert cfg.obs == "cameras+proprio"  # the default observation set; the policy reads the state either way


def test_every_config_field_is_a_flag_and_parses_to_the_config(tmp_path: Path) -> None:
    import argparse

    from evta.cli.rler import add_arguments, config_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert {a.dest for a in parser._actions} - {"help"} == {f.name for _, f, _, _ in option_fields(RLERConfig)}
    # every field set away from its default, through the CLI, gives the config built directly
    values = dict(task="reach-v3", out="o", rounds=3, episodes_per_round=12, algo="grpo", reward_data="all",
                  policy_data="new", seed=5, obs="cameras", cameras=("corner",), size=32, max_steps=80, num_demos=2,
                  bc_epochs=7, eval_episodes=4, ood="layouts:3", reward_method="mc", reward_epochs=2, reward_lr=1e-3,
                  window=3, stride=1, text_encoder="minilm", d_model=32, n_layers=1, reward_schedule="given",
                  reward_model=str(tmp_path), sigma=0.2, heldout_episodes=8, group_size=4, collect_group_size=3, iql_steps=10, iql_batch=16,
                  iql_beta=1.0, iql_gamma=1.0, iql_critic_lr=1e-4, iql_demos="none", iql_demo_share=0.0, policy_episodes=8,
                  eval_layouts="fresh", reward_val_fraction=0.2, reward_patience=2, reward_patience_steps=50,
                  reward_min_steps=-1, reward_weight_average=0.99, fixed_reward_steps="converged", collect_ood=0.25,
                  policy_lr=1e-4, threads=2, baseline="none", stop_after="r1.policy")
    (tmp_path / "config.json").write_text("{}")  # where --reward-model looks for a model
    assert set(values) == {f.name for _, f, _, _ in option_fields(RLERConfig)}  # the reward training's too
    argv = []
    for name, value in values.items():
        argv += ["--" + name.replace("_", "-"), *(map(str, value) if isinstance(value, tuple) else [str(value)])]
    cfg = config_from_args(parser.parse_args(argv))
    assert cfg == RLERConfig(**values) and cfg.cameras == ("corner",)
    assert config_from_args(parser.parse_args(["--task", "push-v3", "--out", "o", "--baseline", "fixed",
                                               "--cameras", "corner", "topview"])).cameras == ("corner", "topview")
    with pytest.raises(ValueError, match="--obs 'state' was renamed"):  # the old names get their hint, not argparse's
        config_from_args(parser.parse_args(["--task", "push-v3", "--out", "o", "--obs", "state"]))
    # --iql-demos goes with the offline algorithm only (the values above use grpo)
    assert config_from_args(parser.parse_args(["--task", "push-v3", "--out", "o", "--iql-demos", "actor"])
                            ).iql_demos == "actor"
    with pytest.raises(ValueError, match="--iql-demos all: .*offline"):
        RLERConfig(task="push-v3", out="o", algo="grpo", iql_demos="all")
    assert config_from_args(parser.parse_args(["--task", "push-v3", "--out", "o", "--iql-demos", "all",
                                               "--iql-demo-share", "0.5"])).iql_demo_share == 0.5
    with pytest.raises(ValueError, match="--iql-demo-share"):
        RLERConfig(task="push-v3", out="o", iql_demo_share=0.5)  # no demos to draw


def _best_of(history: list[dict]) -> dict:
    scored = [h for h in history if "val_score" in h]
    return min(scored, key=lambda h: h["val_score"])


def test_every_reward_model_early_stops_and_the_fixed_arm_converges_or_matches(tmp_path: Path) -> None:
    """--reward-val-fraction/--reward-patience: every round's reward model (M_0 included) holds out part of its
    training rollouts and returns the weights of its best validation score, reported per round; the fixed arm
    trains to its own early stop (converged) or, matched, for exactly the loop's steps on every rollout."""
    early = {**TINY, "episodes_per_round": 6, "reward_epochs": 30, "reward_lr": 3e-2, "reward_val_fraction": 0.34,
             "reward_patience": 1}
    out = tmp_path / "converged"
    run_rler(RLERConfig(out=str(out), **early, fixed_reward_steps="converged"))
    state = json.loads((out / "state.json").read_text())["steps"]
    rows = json.loads((out / "rounds.json").read_text())
    for where, step in (("rounds/0", "r0.reward"), ("rounds/1", "r1.reward"), ("fixed", "fixed.reward")):
        log = json.loads((out / where / "reward" / "train_log.json").read_text())
        assert log["config"]["val_fraction"] == 0.34 and log["config"]["patience"] == 1
        best = _best_of(log["history"])
        got = state[step]
        assert got["val_episodes"] == log["val_episodes"] > 0
        assert (got["best_step"], got["best_epoch"]) == (best["step"], best["epoch"])
        assert got["best_val_score"] == pytest.approx(best["val_score"])
        assert got["train_steps"] == log["step"] >= got["best_step"]
        assert got["stopped_early"] == (got["epochs_run"] < 30)
        if got["stopped_early"]:  # patience 1: one epoch past the best
            assert got["epochs_run"] == got["best_epoch"] + 2
    assert any(state[step]["stopped_early"] for step in ("r0.reward", "r1.reward", "fixed.reward"))
    assert state["fixed.reward"]["steps_rule"] == "converged" and state["fixed.reward"]["train_episodes"] == 12
    assert [r["reward_training"]["best_step"] for r in rows["rounds"]] == [state["r0.reward"]["best_step"],
                                                                          state["r1.reward"]["best_step"]]
    assert rows["fixed"]["reward_steps_rule"] == "converged"
    report = (out / "REPORT.md").read_text()
    assert "early stopping on 34% of each round's rollouts" in report
    assert f"round 0: best at step {state['r0.reward']['best_step']}" in report and "fixed: best at step" in report

    # matched: the fixed arm trains for the loop's total steps on all 12 rollouts, with no validation split
    matched = tmp_path / "matched"
    run_rler(RLERConfig(out=str(matched), **early))
    steps = json.loads((matched / "state.json").read_text())["steps"]
    assert steps["r0.reward"] == {**state["r0.reward"], "finished": steps["r0.reward"]["finished"]}  # same round 0
    log = json.loads((matched / "fixed" / "reward" / "train_log.json").read_text())
    assert log["config"]["val_fraction"] == 0.0 and log["val_episodes"] == 0 and log["train_episodes"] == 12
    loop = steps["r0.reward"]["train_steps"] + steps["r1.reward"]["train_steps"]
    assert steps["fixed.reward"]["train_steps"] == loop and "best_step" not in steps["fixed.reward"]
    with pytest.raises(ValueError, match="--fixed-reward-steps converged"):
        RLERConfig(out="x", **TINY, fixed_reward_steps="converged")  # no validation split to stop on


def test_collect_ood_draws_part_of_each_collection_and_held_out_set_under_the_shift(tmp_path: Path) -> None:
    """--collect-ood F: that fraction of every round's collection and held-out rollouts comes from the shifted
    env (marked meta["split"] = "ood", on their own layouts), the rest as before; the reward step scores the
    OOD part alone before and after adaptation, and the evaluation must be on fresh layouts."""
    from evta.pipelines.rler import make_split_env

    cfg = {**TINY, "episodes_per_round": 4, "group_size": 2, "heldout_episodes": 4, "collect_ood": 0.5,
           "eval_layouts": "fresh", "baseline": "none"}
    out = tmp_path / "ood"
    run_rler(RLERConfig(out=str(out), **cfg))
    store = open_store(out / "store")
    ood_env, id_env = make_split_env(RLERConfig(out="x", **cfg), "ood"), make_split_env(RLERConfig(out="x", **cfg), "id")
    try:
        for source, per_round in (("rollout", 4), ("heldout", 4)):
            for k in (0, 1):
                ids = [i for i, r in enumerate(store.records) if r["provenance"]["source"] == source
                       and r["provenance"]["round"] == k]
                assert len(ids) == per_round
                splits = [store[i].meta.get("split") for i in ids]
                assert splits.count("ood") == per_round // 2 and splits.count(None) == per_round // 2
                for i in ids:  # the stored start is the reset of the env its split names, at its layout
                    ep = store[i]
                    env = ood_env if ep.meta.get("split") == "ood" else id_env
                    start = env.reset(seed=int(ep.meta["group"]))[0]["state"] if "group" in ep.meta else None
                    if start is not None:
                        np.testing.assert_allclose(ep.observations["state"][0][4:7], start[4:7], atol=1e-5)
    finally:
        ood_env.close()
        id_env.close()
    state = json.loads((out / "state.json").read_text())["steps"]
    assert state["r0.collect"]["episodes_ood"] == 2 and state["r0.collect"]["episodes"] == 4
    outcomes = {i: r["success"] for i, r in enumerate(store.records)}
    held1_ood = [i for i, r in enumerate(store.records) if r["provenance"]["source"] == "heldout"
                 and r["provenance"]["round"] == 1 and store[i].meta.get("split") == "ood"]
    assert state["r1.collect"]["heldout_success_ood"] == pytest.approx(np.mean([outcomes[i] for i in held1_ood]))
    rw = state["r1.reward"]
    assert rw["heldout_after_ood"]["n"] == rw["heldout_before_ood"]["n"] == 2 and rw["heldout_after"]["n"] == 4
    assert "present" in rw["drift_gate_ood"] and "heldout_after_ood" in state["r0.reward"]
    assert "drift_gate_ood" not in state["r0.reward"]  # no previous model to drift
    assert "Their out-of-distribution part alone" in (out / "REPORT.md").read_text()
    with pytest.raises(ValueError, match="--eval-layouts fresh"):
        RLERConfig(out="x", **{**cfg, "eval_layouts": "mt1"})
    with pytest.raises(ValueError, match="--collect-ood 1.5"):
        RLERConfig(out="x", **{**cfg, "collect_ood": 1.5})


def test_shifted_layouts_move_object_and_goal() -> None:
    from evta.pipelines.rler import make_split_env

    cfg = RLERConfig(out="x", **{**TINY, "ood": "shift-x:0.1"})
    id_env, ood_env = make_split_env(cfg, "id"), make_split_env(cfg, "ood")
    try:
        a, b = id_env.reset(seed=10_001)[0]["state"], ood_env.reset(seed=10_001)[0]["state"]
        assert b[4] == pytest.approx(a[4] + 0.1, abs=1e-4)  # puck x
        assert b[5] == pytest.approx(a[5], abs=1e-4)
        assert b[-3] == pytest.approx(a[-3] + 0.1, abs=1e-4)  # goal x
    finally:
        id_env.close()
        ood_env.close()


def test_fresh_evaluation_layouts_are_held_out_and_shifted() -> None:
    """--eval-layouts fresh: evaluation resets draw layouts that are not MT1's 50 (which the demos and
    rollouts draw from), and the OOD env moves those fresh layouts by the shift."""
    from evta.pipelines.rler import make_split_env

    cfg = RLERConfig(out="x", **{**TINY, "ood": "shift-x:0.1", "eval_layouts": "fresh"})
    mt1, fresh, shifted = (make_split_env(cfg, "id"), make_split_env(cfg, "id", (), "fresh"),
                           make_split_env(cfg, "ood", (), "fresh"))
    try:
        seen = {tuple(np.round(mt1.reset(seed=s)[0]["state"][4:7], 4)) for s in range(400)}
        assert len(seen) <= 50  # MT1's layouts repeat
        for seed in range(10_000, 10_005):
            a, b = fresh.reset(seed=seed)[0]["state"], shifted.reset(seed=seed)[0]["state"]
            assert tuple(np.round(a[4:7], 4)) not in seen
            assert b[4] == pytest.approx(a[4] + 0.1, abs=1e-4) and b[5] == pytest.approx(a[5], abs=1e-4)
    finally:
        for env in (mt1, fresh, shifted):
            env.close()


def test_online_grpo_rounds_and_matched_interaction_budget(arms: Path) -> None:
    """GRPO scores its rollouts online (no relabel pass), and the fixed arm gets the rounds' whole interaction
    budget (arm A of ``arms``: GRPO rounds with ``--baseline fixed``)."""
    out = arms / "push-v3-grpo/seed3/A"
    data = json.loads((out / "rounds.json").read_text())
    state = json.loads((out / "state.json").read_text())["steps"]
    assert "skipped" in state["r0.relabel"] and "skipped" in state["fixed.relabel"]
    per_round = [state[f"r{k}.policy"]["episodes"] for k in range(2)]
    assert per_round == [GRPO_TINY["policy_episodes"]] * 2 and state["fixed.policy"]["episodes"] == sum(per_round)
    assert data["fixed"] is not None and len(data["rounds"]) == 2


def test_fixed_arm_shares_the_loops_seeds(tmp_path: Path, monkeypatch) -> None:
    """The fixed baseline optimises with the seeds of the loop's round 0 and, for GRPO, on the same layouts
    in the same order as the loop's rounds 0 … R−1 (nothing is trained: train_grpo is recorded)."""
    import types

    import evta.models.factory as factory
    import evta.rl.grpo as grpo
    import evta.rl.run as rl_run
    from evta.pipelines.rler import RLERRun

    configs = []

    class Saved:
        def save_pretrained(self, *args, **kwargs):
            return None

    def fake_train_grpo(env, start, reward_fn, cfg, on_iteration=None, on_group=None):
        configs.append(cfg)
        return Saved(), [{"episodes": cfg.episodes, "train_success": 0.0, "group_tau_a": None}]

    monkeypatch.setattr(grpo, "train_grpo", fake_train_grpo)
    monkeypatch.setattr(rl_run, "make_task_env", lambda *a, **k: types.SimpleNamespace(close=lambda: None))
    monkeypatch.setattr(factory, "observation_spec", lambda model: {})
    run = RLERRun(RLERConfig(out=str(tmp_path / "seeds"), **{**TINY, "algo": "grpo", "policy_episodes": 32}))
    monkeypatch.setattr(run, "load_reward", lambda k: None)
    monkeypatch.setattr(run, "load_policy", lambda k: Saved())
    monkeypatch.setattr(run, "explorer", lambda policy: policy)
    run.policy(0)
    run.policy(1)
    run.fixed_policy()
    round0, round1, fixed = configs
    assert fixed.seed == round0.seed and fixed.episodes == round0.episodes + round1.episodes
    assert grpo.group_seeds(fixed) == grpo.group_seeds(round0) + grpo.group_seeds(round1)
    assert not set(grpo.group_seeds(round0)) & set(grpo.group_seeds(round1))  # each round sees new layouts


# ---------------------------------------------------------------------- arms with shared seeds (GRPO rounds)
GRPO_TINY = {**{k: v for k, v in TINY.items() if k != "baseline"}, "algo": "grpo", "policy_episodes": 8,
             "episodes_per_round": 4, "collect_group_size": 2, "group_size": 2, "heldout_episodes": 4,
             "sigma": 0.2, "max_steps": 20}
DRIVER_ARGS = ["--task", "push-v3", "--seeds", "3", "--rounds", "2", "--algo", "grpo", "--policy-episodes", "8",
               "--episodes-per-round", "4", "--collect-group-size", "2", "--group-size", "2",
               "--heldout-episodes", "4", "--sigma", "0.2", "--eval-episodes", "2", "--reward-epochs", "1"]
DRIVER_EXTRA = ["--num-demos", "1", "--bc-epochs", "5", "--max-steps", "20", "--d-model", "32", "--n-layers", "1",
                "--iql-batch", "64", "--iql-steps", "20"]
ARM_RUNS = {"A": {"reward_schedule": "evolve", "baseline": "fixed"}, "B": {"reward_schedule": "frozen"},
            "D": {"reward_schedule": "sparse"}}


def _driver():
    import importlib.util

    spec = importlib.util.spec_from_file_location("rler_compare", Path(__file__).parents[1] / "experiments/paper/rler_compare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def arms(tmp_path_factory) -> Path:
    """Arms A (+ C), B and D of one seed, where the driver puts them (``OUT/push-v3-grpo/seed3/<arm>``)."""
    root = tmp_path_factory.mktemp("arms")
    for arm, extra in ARM_RUNS.items():
        run_rler(RLERConfig(out=str(root / "push-v3-grpo" / "seed3" / arm), **{**GRPO_TINY, **extra}))
    return root


def _prov(out: Path) -> list[dict]:
    return [r["provenance"] for r in open_store(out / "store").records]


def test_grpo_rounds_keep_grouped_rollouts_and_measure_drift(arms: Path) -> None:
    out = arms / "push-v3-grpo/seed3/A"
    store = open_store(out / "store")
    prov = _prov(out)
    counts = Counter((p["source"], p["round"], p["policy"]) for p in prov if p["source"] != "eval-id"
                     and p["source"] != "eval-ood")
    assert counts == {("rollout", 0, "bc"): 4, ("heldout", 0, "bc"): 4, ("heldout", 1, "rler-1"): 4,
                      ("grpo", 0, "grpo-0"): 8, ("grpo", 1, "grpo-1"): 8}
    keys = [(p["source"], p["seed"], p["policy"]) for p in prov]
    assert len(keys) == len(set(keys)), "an episode was stored twice"
    # grouped: every GRPO / held-out rollout names its layout, and each layout has group_size rollouts
    for source in ("grpo", "heldout", "rollout"):
        ids = [i for i, p in enumerate(prov) if p["source"] == source]
        groups = Counter((prov[i]["policy"], store[i].meta["group"]) for i in ids)
        assert set(groups.values()) == {2}
        assert all(prov[i]["seed"] == store[i].meta["group"] * 1000 + store[i].meta["rollout"] for i in ids)
    # the held-out rollouts of every round share layouts and noise seeds: only the policy differs
    held = {k: {p["seed"] for p in prov if p["source"] == "heldout" and p["round"] == k} for k in (0, 1)}
    assert held[0] == held[1]

    state = json.loads((out / "state.json").read_text())["steps"]
    assert state["r0.reward"]["train_episodes"] == 4  # round 0: the collection
    assert state["r1.reward"]["train_episodes"] == 8  # round 1: round 0's GRPO rollouts
    assert "skipped" in state["r1.collect"] and state["r1.collect"]["heldout"] == 4
    r1 = state["r1.reward"]
    assert r1["heldout_before"]["n"] == r1["heldout_after"]["n"] == 4 and r1["drift"]["n"] == 8
    assert "group_tau_a" in r1["heldout_after"] and r1["heldout_after"]["groups"] == 2
    assert set(r1["drift_gate"]) == {"mse_up", "group_tau_a_down", "present"}
    assert r1["drift_gate"]["mse_up"] == pytest.approx(r1["heldout_before"]["mse"] - r1["heldout_after"]["mse"])
    assert "shift_gate" in r1 and "drift_gate" not in state["r0.reward"]
    # exploration at σ = 0.2, every round
    for k in (0, 1):
        assert state[f"r{k}.policy"]["history"][0]["std"] == pytest.approx(0.2, abs=0.02)
        assert state[f"r{k}.policy"]["stored_rollouts"] == 8 and len(state[f"r{k}.policy"]["train_success"]) == 2

    # arm C: the loop's pooled reward data, its total steps, the whole interaction budget, a curve
    assert state["fixed.reward"]["train_episodes"] == 12
    assert state["fixed.reward"]["train_steps"] == state["r0.reward"]["train_steps"] + r1["train_steps"]
    assert state["fixed.policy"]["episodes"] == 16
    assert (out / "policies/fixed-1/policy.safetensors").exists()
    data = json.loads((out / "rounds.json").read_text())
    assert [c["budget"] for c in data["curve"]] == [0, 8, 16] == [c["budget"] for c in data["fixed"]["curve"]]
    from evta.pipelines.rler import drift_verdict

    r1_state = state["r1.reward"]
    assert data["rounds"][1]["drift_present"] == r1_state["drift_gate"]["present"] == \
        drift_verdict(r1_state["heldout_before"], r1_state["heldout_after"])["present"]
    assert "drift present" in (out / "REPORT.md").read_text()


def test_arms_share_start_layouts_and_noise(arms: Path) -> None:
    base = arms / "push-v3-grpo/seed3"
    p0 = {arm: _weights(base / arm / "policies/p0/policy.safetensors") for arm in ARM_RUNS}
    assert all(np.array_equal(p0["A"][k], p0[arm][k]) for arm in "BD" for k in p0["A"])
    grpo_seeds = {arm: [p["seed"] for p in _prov(base / arm) if p["source"] == "grpo"] for arm in ARM_RUNS}
    assert grpo_seeds["A"] == grpo_seeds["B"] == grpo_seeds["D"]  # the same layouts and noise, in order
    evals = {arm: [(p["source"], p["seed"]) for p in _prov(base / arm) if p["source"].startswith("eval")]
             for arm in ARM_RUNS}
    assert set(evals["A"]) == set(evals["B"]) == set(evals["D"])
    # A and B differ only from round 1 on: round 0 (M_0, then GRPO) is bit-identical
    a1, b1 = _weights(base / "A/policies/p1/policy.safetensors"), _weights(base / "B/policies/p1/policy.safetensors")
    assert all(np.array_equal(a1[k], b1[k]) for k in a1)

    frozen = json.loads((base / "B/state.json").read_text())["steps"]["r1.reward"]
    assert frozen["frozen"] and frozen["train_steps"] == 0 and not (base / "B/rounds/1/reward").exists()
    assert frozen["heldout_before"] == frozen["heldout_after"]  # M_0 on both sides
    sparse = json.loads((base / "D/state.json").read_text())["steps"]
    assert "skipped" in sparse["r0.reward"] and not (base / "D/rounds/0/reward").exists()
    assert sparse["r1.policy"]["episodes"] == 8


def test_given_reward_arm_runs_the_loops_rounds_on_the_fixed_model(arms: Path, tmp_path: Path) -> None:
    """Arm C′: the fixed model of arm A's run under the loop's rounds, exploration resets and optimiser restarts:
    the same start, layouts and noise as A, no reward training, that model on both sides of every round."""
    base = arms / "push-v3-grpo/seed3"
    fixed = base / "A/fixed/reward/model"
    out = tmp_path / "Cp"
    run_rler(RLERConfig(out=str(out), **GRPO_TINY, reward_schedule="given", reward_model=str(fixed)))
    state = json.loads((out / "state.json").read_text())["steps"]
    for k in (0, 1):
        assert state[f"r{k}.reward"]["given"] == str(fixed) and state[f"r{k}.reward"]["train_steps"] == 0
        assert not (out / f"rounds/{k}/reward").exists()
    assert state["r1.reward"]["heldout_before"] == state["r1.reward"]["heldout_after"]  # one model both sides
    p0 = _weights(base / "A/policies/p0/policy.safetensors")
    assert all(np.array_equal(p0[k], v) for k, v in _weights(out / "policies/p0/policy.safetensors").items())
    a_rounds = [p["seed"] for p in _prov(base / "A") if p["source"] == "grpo"]
    assert [p["seed"] for p in _prov(out) if p["source"] == "grpo"] == a_rounds
    # round 0's GRPO read the fixed model's reward: its scores of the held-out rollouts are that model's
    from evta.eval.quality import reward_quality
    from evta.models.factory import load_model

    store = open_store(out / "store")
    held = [store[i] for i, p in enumerate(_prov(out)) if p["source"] == "heldout" and p["round"] == 0]
    assert state["r0.reward"]["heldout_after"]["mse"] == pytest.approx(reward_quality(held, load_model(fixed))["mse"])


def test_given_reward_needs_its_model_and_only_that_schedule_takes_one(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="--reward-model DIR goes with --reward-schedule given"):
        RLERConfig(out="x", **{**TINY, "reward_schedule": "given"})
    with pytest.raises(ValueError, match="--reward-model DIR goes with --reward-schedule given"):
        RLERConfig(out="x", **{**TINY, "reward_schedule": "evolve", "reward_model": str(tmp_path)})
    with pytest.raises(FileNotFoundError, match="no reward model there"):
        RLERConfig(out="x", **{k: v for k, v in TINY.items() if k != "baseline"}, reward_schedule="given",
                   reward_model=str(tmp_path))


def test_grpo_round_rerun_after_kill_duplicates_nothing(arms: Path, tmp_path: Path) -> None:
    """A kill during round 1's GRPO leaves its rollouts stored and the step unfinished: the rerun redoes the
    step, stores no rollout twice and ends where the uninterrupted run ended."""
    import shutil

    done = arms / "push-v3-grpo/seed3/D"
    out = tmp_path / "D"
    shutil.copytree(done, out)
    state = json.loads((out / "state.json").read_text())
    for step in ("r1.policy", "r1.eval"):
        del state["steps"][step]
    (out / "state.json").write_text(json.dumps(state))
    shutil.rmtree(out / "policies/p2")
    run_rler(RLERConfig(out=str(out), **{**GRPO_TINY, **ARM_RUNS["D"]}))
    assert len(open_store(out / "store")) == len(open_store(done / "store"))
    assert _final(out) == _final(done)
    a, b = _weights(out / "policies/p2/policy.safetensors"), _weights(done / "policies/p2/policy.safetensors")
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_driver_summary_commands_and_pilot_gain(arms: Path) -> None:
    from evta.cli import build_parser
    from evta.cli.rler import config_from_args

    driver = _driver()
    args = driver.build_parser().parse_args(DRIVER_ARGS + ["--out-dir", str(arms)])
    args.rler_args, args.arms = DRIVER_EXTRA, ["A", "B", "C", "D"]
    # the driver's commands are exactly the runs above (a rerun of the driver resumes them)
    for arm, extra in ARM_RUNS.items():
        cmd = driver.rler_command(args, 3, arm)
        cfg = config_from_args(build_parser(only="rler").parse_args(cmd[3:]))
        assert cfg.key() == RLERConfig(out="x", **{**GRPO_TINY, **extra}).key()
        assert cfg.baseline == extra.get("baseline", "none")
    assert [job for _, job in driver.jobs(args)] == ["A", "B", "D"] and driver.jobs(args, after_a=True) == []
    # arm C′ runs after A, on the model of A's fixed baseline
    every = driver.build_parser().parse_args(DRIVER_ARGS + ["--out-dir", str(arms)])
    every.rler_args = DRIVER_EXTRA
    assert every.arms == list(driver.ARMS) and driver.jobs(every, after_a=True) == [(3, "Cp")]
    assert driver.schedule(every) == ([(3, "A"), (3, "B"), (3, "D"), (3, "Cp")], {(3, "Cp"): (3, "A")})
    cfg = config_from_args(build_parser(only="rler").parse_args(driver.rler_command(every, 3, "Cp")[3:]))
    fixed = arms / "push-v3-grpo/seed3/A/fixed/reward/model"
    assert (cfg.reward_schedule, cfg.reward_model) == ("given", str(fixed))
    assert cfg.key() == RLERConfig(out="x", **GRPO_TINY, reward_schedule="given", reward_model=str(fixed)).key()
    iql = driver.build_parser().parse_args(DRIVER_ARGS[:7] + ["iql", "--iql-demos", "actor", "--iql-gamma", "1",
                                                              "--eval-layouts", "fresh"])
    cfg = config_from_args(build_parser(only="rler").parse_args(driver.rler_command(iql, 3, "B")[3:]))
    assert (cfg.algo, cfg.iql_demos, cfg.iql_gamma, cfg.eval_layouts) == ("iql", "actor", 1.0, "fresh")
    every.arms = ["A", "Cp"]  # C′ needs C's model even when C itself is not asked for
    assert driver.rler_command(every, 3, "A")[-2:] == ["--baseline", "fixed"]
    summary = driver.write_summary(args, [], 1.0)
    assert set(summary["results"]) == set("ABCD") and all(3 in r for r in summary["results"].values())
    for split in ("id", "ood", "mean"):
        assert set(summary["paired_tests"][split]) == set("BCD")
        assert all("p_holm" in t for t in summary["paired_tests"][split].values())
    assert summary["drift"][0]["A_seeds"] == 1 and isinstance(summary["drift_in_any_round"], bool)
    exp = arms / "push-v3-grpo"
    assert "| A: RLER" in (exp / "summary.md").read_text()
    # one seed per pair here: the summary says no difference can be significant, and how many seeds can be
    assert "cannot give p below 2/2^1 = 1.000" in (exp / "summary.md").read_text()
    assert "pass Holm over 3 comparisons" in (exp / "summary.md").read_text()  # A − B, A − C, A − D
    assert driver.p_floor(4) == 0.125 and driver.min_pairs_for_holm() == 7  # 2/2^7 = 0.016 <= 0.05 / 3
    assert (exp / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    pilot = driver.pilot_command(args, "plate-slide-v3")
    cfg = config_from_args(build_parser(only="rler").parse_args(pilot[3:]))
    assert (cfg.reward_schedule, cfg.algo, cfg.rounds, cfg.sigma) == ("sparse", "grpo", 1, 0.2)
    gain = driver.training_gain([0.0, 0.25, 0.25, 0.5, 0.5, 0.5, 0.75, 1.0])
    assert gain["first"] == pytest.approx(0.125) and gain["last"] == pytest.approx(0.875)
    assert gain["gain"] == pytest.approx(0.75)


def test_drift_gate() -> None:
    from evta.pipelines.rler import drift_verdict

    assert drift_verdict({"mse": 0.20, "group_tau_a": 0.5}, {"mse": 0.17, "group_tau_a": 0.5})["present"]
    gate = drift_verdict({"mse": 0.20, "group_tau_a": 0.4}, {"mse": 0.19, "group_tau_a": 0.5})
    assert gate["present"] and gate["group_tau_a_down"] == pytest.approx(0.1)
    assert not drift_verdict({"mse": 0.20, "group_tau_a": 0.45}, {"mse": 0.18, "group_tau_a": 0.5})["present"]
    assert not drift_verdict({"mse": 0.2, "group_tau_a": float("nan")}, {"mse": 0.2, "group_tau_a": 0.9})["present"]
    assert not drift_verdict({"mse": 0.2, "group_tau_a": None}, {"mse": 0.2, "group_tau_a": 0.9})["present"]


def test_iql_beta_and_sparse_relabel(reference: Path, tmp_path: Path, monkeypatch) -> None:
    import evta.rl.iql as iql
    from evta.pipelines.rler import RLERRun
    from evta.rl.relabel import load_rewards

    seen = []
    monkeypatch.setattr(iql, "transitions_from_store", lambda *a, **k: [])
    monkeypatch.setattr(iql, "train_iql", lambda data, start, cfg, **k: (seen.append(cfg) or start, [], None))
    run = RLERRun(RLERConfig(out=str(tmp_path / "beta"), **{**TINY, "iql_beta": 1 / 0.3}))
    _, info = run._optimise(None, 0, [], None, 0, 5, 0)
    assert seen[0].beta == pytest.approx(1 / 0.3) and info["beta"] == pytest.approx(1 / 0.3)

    sparse = RLERRun(RLERConfig(out=str(tmp_path / "sparse"), **{**TINY, "baseline": "none",
                                                                 "reward_schedule": "sparse"}))
    sparse.store = open_store(reference / "store")
    ids = [i for i, r in enumerate(sparse.store.records) if r["provenance"]["source"] == "rollout"]
    sparse._relabel(0, ids, tmp_path / "sparse" / "rewards.jsonl")
    rewards = load_rewards(tmp_path / "sparse" / "rewards.jsonl")
    for i in ids:
        rec = sparse.store.records[i]
        r = rewards[int(rec["id"])]
        assert r.sum() == float(rec["success"]) and (not rec["success"] or r[-1] == 1.0)
    with pytest.raises(ValueError, match="--baseline fixed"):
        RLERConfig(out="x", **{**TINY, "reward_schedule": "frozen"})
    with pytest.raises(ValueError, match="--heldout-episodes"):
        RLERConfig(out="x", **{**GRPO_TINY, "heldout_episodes": 3})


def test_iql_demos_join_the_loops_and_the_fixed_arms_data(tmp_path: Path, monkeypatch) -> None:
    """--iql-demos: the start's expert demos are stored once, relabelled with the rollouts and in every IQL
    data set, the loop's rounds' and the fixed arm's (actor: marked the actor's only; all: unmarked); a
    stopped and resumed run with the option ends as the uninterrupted one."""
    import evta.rl.iql as iql
    from evta.pipelines.rler import RLERRun
    from evta.rl.relabel import load_rewards

    seen = []
    real = iql.train_iql

    def recording(data, start, cfg, **kwargs):
        seen.append(data)
        return real(data, start, cfg, **kwargs)

    monkeypatch.setattr(iql, "train_iql", recording)
    cfg = {**TINY, "num_demos": 2, "iql_demos": "actor", "iql_gamma": 1.0, "iql_critic_lr": 1e-4}
    out = tmp_path / "demos"
    run_rler(RLERConfig(out=str(out), **cfg))
    store = open_store(out / "store")
    demos = [i for i, r in enumerate(store.records) if r["provenance"]["source"] == "demo"]
    assert [store.records[i]["provenance"]["seed"] for i in demos] == [0, 1]  # the BC start's demo seeds, once
    assert all(store.records[i]["provenance"]["policy"] == "expert" for i in demos)
    # the start was cloned from these demos: the same expert episodes bc_policy collects
    from evta.envs.metaworld import make_env
    from evta.rl.bc import collect_demos

    env = make_env("push-v3", cameras=(), max_steps=20, seed=0)
    fresh = collect_demos("push-v3", 2, max_steps=20, env=env)
    env.close()
    for i, ep in zip(demos, fresh):
        np.testing.assert_array_equal(store[i].actions, ep.actions)
    used = [i for i in demos if store.records[i]["success"]] or demos
    demo_steps = sum(len(store[i].actions) for i in used)
    assert demo_steps > 0
    state = json.loads((out / "state.json").read_text())["steps"]
    assert len(seen) == 3  # rounds 0, 1 and the fixed arm
    for data, step, rounds in zip(seen, ("r0.policy", "r1.policy", "fixed.policy"), ([0], [0, 1], [0, 1])):
        rollouts = [i for i, r in enumerate(store.records) if r["provenance"]["source"] == "rollout"
                    and r["provenance"]["round"] in rounds]
        assert len(data) == sum(len(store[i].actions) for i in rollouts) + demo_steps
        assert data.actor_only is not None and int(data.actor_only.sum()) == demo_steps
        demo_states = np.concatenate([store[i].observations["state"][:-1] for i in used])
        np.testing.assert_array_equal(data.states[data.actor_only], demo_states)  # the demos' transitions
        assert not data.actor_only[:len(data) - demo_steps].any()  # the rollouts train the critics
        assert state[step]["demo_transitions"] == demo_steps and state[step]["demos"] == "actor"
    for rewards in ("rounds/0/rewards.jsonl", "rounds/1/rewards.jsonl", "fixed/rewards.jsonl"):
        table = load_rewards(out / rewards)
        assert all(int(store.records[i]["id"]) in table for i in used)
    assert "expert demos (actor)" in (out / "REPORT.md").read_text()

    # "all": the same demo transitions, trained on by the critics too (no mark)
    both = RLERRun(RLERConfig(out=str(tmp_path / "all"), **{**cfg, "iql_demos": "all"}))
    both.store = store
    ids = [i for i, r in enumerate(store.records) if r["provenance"]["source"] == "rollout"
           and r["provenance"]["round"] == 0]
    data = both.iql_data(ids, out / "rounds/0/rewards.jsonl")
    assert data.actor_only is None and len(data) == len(seen[0])
    np.testing.assert_array_equal(data.demo, seen[0].actor_only)  # the demos are marked for --iql-demo-share
    np.testing.assert_array_equal(data.states, seen[0].states)
    none = RLERRun(RLERConfig(out=str(tmp_path / "none"), **{**cfg, "iql_demos": "none"}))
    none.store = store
    assert none.demo_ids() == [] and len(none.iql_data(ids, out / "rounds/0/rewards.jsonl")) == len(data) - demo_steps

    # stopped after round 0's relabelling (the demos stored and relabelled) and resumed: the same run
    resumed = tmp_path / "resumed"
    with pytest.raises(StopRequested):
        run_rler(RLERConfig(out=str(resumed), stop_after="r0.relabel", **cfg))
    run_rler(RLERConfig(out=str(resumed), **cfg))
    assert _final(resumed) == _final(out)
    for name in ("p1", "p2", "fixed"):
        a = _weights(resumed / "policies" / name / "policy.safetensors")
        b = _weights(out / "policies" / name / "policy.safetensors")
        assert all(np.array_equal(a[k], b[k]) for k in a)


def test_driver_runs_a_dependent_after_its_run_and_not_after_a_failure(tmp_path: Path) -> None:
    """run_all: a command named in ``after`` starts only once the one it waits for has finished, and never
    when that one failed; the others run regardless."""
    driver = _driver()

    def writes(name: str, code: int = 0, wait: str = "") -> list[str]:
        check = f"assert __import__('os').path.exists({str(tmp_path / wait)!r}); " if wait else ""
        return [sys.executable, "-c", f"import sys, time; time.sleep(0.5); {check}"
                f"open({str(tmp_path / name)!r}, 'w'); sys.exit({code})"]

    commands = {"A": writes("A"), "Cp": writes("Cp", wait="A"), "A2": writes("A2", code=1), "Cp2": writes("Cp2"),
                "B": writes("B")}
    failed = driver.run_all(commands, 2, after={"Cp": "A", "Cp2": "A2"})
    assert failed == ["A2"]
    assert {p.name for p in tmp_path.iterdir()} == {"A", "Cp", "A2", "B"}  # Cp ran after A; Cp2 never
