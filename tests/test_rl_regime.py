"""The reward table's few-shot regime on the real simulator, tiny budgets: reward data from the calibrated BC
policy beside the start's own rollouts, the gate set on held-out layouts, the failure ordering reported."""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments" / "paper"))

import rl_table  # noqa: E402


def _args(tmp_path, *extra: str):
    return rl_table.build_parser().parse_args([
        "--tasks", "drawer-close-v3", "--rewards", "sparse", "evta", "--out-dir", str(tmp_path), "--max-steps", "20",
        "--gate-groups", "2", "--group-size", "2", "--rm-layouts", "1", "--rm-epochs", "1", "--rm-patience", "1",
        "--eval-episodes", "2", "--num-demos", "drawer-close-v3=1", "--eval-layouts", "fresh", *extra])


@pytest.mark.slow
def test_prepare_trains_on_bc_policy_and_start_rollouts(tmp_path):
    from evta.envs.bc import bc_entry
    from evta.rl.policies import layout_key

    args = _args(tmp_path, "--rm-data", "bc+start", "--rm-bc-rollouts", "3", "--gate-ordering", "0.3")
    info = rl_table.prepare("drawer-close-v3", "privileged", ["sparse", "evta"], args)
    root = rl_table.obs_root(args, "drawer-close-v3", "privileged")
    assert root.name == "obs-privileged-d1-fresh-rmbcstart3"  # the start, layouts and data mix name the set
    assert info["rm_data"] == "bc+start" and info["rm_bc_rollouts"] == 3 and info["rm_rollouts"] == 2
    assert info["gate_layouts"] == "fresh" and info["gate_statistics"]["groups"] == 2

    from evta.data.store import EpisodeStore

    bc = EpisodeStore(root / "rm_bc_rollouts")
    entry = bc_entry("drawer-close-v3")
    assert len(bc) == 3 and all(bc[i].meta["policy"] == "bc-policy" for i in range(3))
    assert bc[0].meta["bc_num_demos"] == entry.num_demos and bc[0].meta["seed"] == rl_table.RM_BC_SEED
    evta = info["rewards"]["evta"]
    assert evta["train_episodes"] + evta["val_episodes"] == 5  # 3 BC-policy + 2 start rollouts
    assert "failure_ordering" in evta and "failure_ordering_groups" in evta
    # the ordering gate counts: a model without a measurable ordering cannot pass it
    assert evta["gate_pass"] is (evta["heldout_tau_a"] >= 0.8 and evta["failure_ordering"] is not None
                                 and evta["failure_ordering"] >= 0.3)
    # the gate set is held out: none of its layouts is one of the reward data's
    gate = EpisodeStore(root / "gate")
    train = {layout_key(EpisodeStore(root / name)[i]) for name in ("rm_rollouts", "rm_bc_rollouts")
             for i in range(len(EpisodeStore(root / name)))}
    assert not train & {layout_key(gate[i]) for i in range(len(gate))}


@pytest.mark.slow
def test_pilot_scans_demo_counts(tmp_path, capsys):
    args = _args(tmp_path, "--pilot-demos", "1", "--workers", "1")
    result = rl_table.scan_task("drawer-close-v3", args)
    assert [r["num_demos"] for r in result["rows"]] == [1] and result["scan"]["layouts"] == "fresh"
    assert (tmp_path / "drawer-close-v3" / "start_scan_s0.2.json").exists()
    assert rl_table.scan_task("drawer-close-v3", args)["rows"] == result["rows"]  # cached


def test_dynamics_average_iterations_over_seeds():
    def cell(seed, rows):
        return {"task": "t", "obs_set": "privileged", "reward": "evta", "seed": seed,
                "dynamics": [{"episodes": 16 * (i + 1), "train_success": 0.1, "all_failure_fraction": a,
                              "failure_ordering": o, "failure_ordering_groups": 1} for i, (a, o) in enumerate(rows)]}

    cells = [cell(0, [(1.0, 0.5), (0.5, None), (0.0, 0.1)]), cell(1, [(0.5, 0.3), (0.5, 0.2)])]
    d = rl_table.dynamics(cells, "t", "privileged", "evta")
    assert d["seeds"] == 2 and d["episodes"] == [16, 32]  # the iterations both seeds have
    assert d["all_failure_fraction"] == pytest.approx([0.75, 0.5])
    assert d["failure_ordering"] == pytest.approx([0.4, 0.2])  # an iteration without an ordering is left out
    assert rl_table.dynamics(cells, "t", "privileged", "sparse") == {}
