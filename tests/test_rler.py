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

from evta.rler import RLERConfig, StopRequested, parse_ood, run_rler  # noqa: E402
from evta.store import open_store  # noqa: E402

TINY = dict(task="push-v3", rounds=2, episodes_per_round=3, eval_episodes=2, num_demos=1, bc_epochs=5,
            max_steps=40, reward_epochs=1, d_model=32, n_layers=1, iql_steps=20, iql_batch=64, seed=3,
            baseline="fixed", obs="privileged")
CLI_ARGS = ["--task", "push-v3", "--rounds", "2", "--episodes-per-round", "3", "--eval-episodes", "2",
            "--num-demos", "1", "--bc-epochs", "5", "--max-steps", "40", "--reward-epochs", "1", "--d-model", "32",
            "--n-layers", "1", "--iql-steps", "20", "--iql-batch", "64", "--seed", "3", "--baseline", "fixed",
            "--obs", "privileged"]


def _without_times(obj):
    if isinstance(obj, dict):
        return {k: _without_times(v) for k, v in obj.items() if k not in ("finished", "out")}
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
        assert 0.0 <= row["success_id"] <= 1.0 and 0.0 <= row["success_ood"] <= 1.0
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
    from evta.rler import config_from_args

    cfg = config_from_args(args)
    assert (cfg.algo, cfg.reward_data, cfg.policy_data, cfg.baseline) == ("grpo", "all", "all", "none")
    assert cfg.obs == "cameras+proprio"  # the default observation set; the policy reads the state either way


def test_shifted_layouts_move_object_and_goal() -> None:
    from evta.rler import make_split_env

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


def test_online_grpo_rounds_and_matched_interaction_budget(tmp_path: Path) -> None:
    cfg = RLERConfig(out=str(tmp_path / "grpo"), **{**TINY, "algo": "grpo", "policy_episodes": 16,
                                                   "episodes_per_round": 2, "max_steps": 30})
    data = run_rler(cfg)
    state = json.loads((tmp_path / "grpo" / "state.json").read_text())["steps"]
    assert "skipped" in state["r0.relabel"] and "skipped" in state["fixed.relabel"]
    per_round = [state[f"r{k}.policy"]["episodes"] for k in range(2)]
    assert per_round == [16, 16] and state["fixed.policy"]["episodes"] == sum(per_round)
    assert data["fixed"] is not None and len(data["rounds"]) == 2


def test_fixed_arm_shares_the_loops_seeds(tmp_path: Path, monkeypatch) -> None:
    """The fixed baseline optimises with the seeds of the loop's round 0 and, for GRPO, on the same layouts
    in the same order as the loop's rounds 0 … R−1 (nothing is trained: train_grpo is recorded)."""
    import types

    import evta.models.factory as factory
    import evta.rl.grpo as grpo
    import evta.rl.run as rl_run
    from evta.rler import RLERRun

    configs = []

    class Saved:
        def save_pretrained(self, *args, **kwargs):
            return None

    def fake_train_grpo(env, start, reward_fn, cfg):
        configs.append(cfg)
        return Saved(), [{"episodes": cfg.episodes}]

    monkeypatch.setattr(grpo, "train_grpo", fake_train_grpo)
    monkeypatch.setattr(rl_run, "make_task_env", lambda *a, **k: types.SimpleNamespace(close=lambda: None))
    monkeypatch.setattr(factory, "observation_spec", lambda model: {})
    run = RLERRun(RLERConfig(out=str(tmp_path / "seeds"), **{**TINY, "algo": "grpo", "policy_episodes": 32}))
    monkeypatch.setattr(run, "load_reward", lambda k: None)
    monkeypatch.setattr(run, "load_policy", lambda k: Saved())
    run.policy(0)
    run.policy(1)
    run.fixed_policy()
    round0, round1, fixed = configs
    assert fixed.seed == round0.seed and fixed.episodes == round0.episodes + round1.episodes
    assert grpo.group_seeds(fixed) == grpo.group_seeds(round0) + grpo.group_seeds(round1)
    assert not set(grpo.group_seeds(round0)) & set(grpo.group_seeds(round1))  # each round sees new layouts
