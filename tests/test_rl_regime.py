"""The reward table's few-shot regime on the real simulator, tiny budgets: reward data from the calibrated BC
policy beside the start's own rollouts, the gate set on held-out layouts, the failure ordering reported."""

import json
import sys
from pathlib import Path
from types import SimpleNamespace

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
    # the start, layouts, data mix and a non-default count of start layouts name the set
    assert root.name == "obs-privileged-d1-fresh-rmbcstart3-rml1"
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
    # every closeness measure, the documented one (closest approach) repeated as failure_ordering
    assert set(evta["failure_ordering_by"]) == {"closest", "end", "lift", "closest_untied", "end_untied", "lift_untied"}
    assert evta["closeness"] == "closest"
    assert evta["failure_ordering"] == evta["failure_ordering_by"]["closest"]["value"]
    assert info["gate_statistics"]["closeness"] == "closest" and info["gate_statistics_end"]["closeness"] == "end"
    # the ordering gate counts: a model without a measurable ordering cannot pass it
    assert evta["gate_pass"] is (evta["heldout_tau_a"] >= 0.8 and evta["failure_ordering"] is not None
                                 and evta["failure_ordering"] >= 0.3)
    # the gate set is held out: none of its layouts is one of the reward data's
    gate = EpisodeStore(root / "gate")
    train = {layout_key(EpisodeStore(root / name)[i]) for name in ("rm_rollouts", "rm_bc_rollouts")
             for i in range(len(EpisodeStore(root / name)))}
    assert not train & {layout_key(gate[i]) for i in range(len(gate))}
    assert all(gate[i].meta["closest_obj_to_target"] <= gate[i].meta["obj_to_target"] for i in range(len(gate)))
    # asking a prepared set for evta_soft on the closest distance trains only that model, beside the others
    soft = _args(tmp_path, "--rm-data", "bc+start", "--rm-bc-rollouts", "3", "--gate-ordering", "0.3",
                 "--soft-distance", "closest")
    again = rl_table.prepare("drawer-close-v3", "privileged", ["sparse", "evta", "evta_soft"], soft)
    assert json.dumps(again["rewards"]["evta"]) == json.dumps(info["rewards"]["evta"])  # kept (NaN-safe compare)
    assert again["rewards"]["evta_soft"]["dir"] == str(root / "rm_evta_soft-closest")
    assert again["rewards"]["evta_soft"]["soft_distance"] == "closest"
    assert (root / "rm_evta_soft-closest").is_dir() and not (root / "rm_evta_soft").exists()
    assert json.dumps(rl_table.prepare("drawer-close-v3", "privileged", ["sparse", "evta"], args)) == \
        json.dumps(again)  # everything asked for is there: nothing re-measured
    # --remeasure measures the gate again with the models as trained (none retrained: same epochs, same numbers)
    re = rl_table.prepare("drawer-close-v3", "privileged", ["sparse", "evta"],
                          _args(tmp_path, "--rm-data", "bc+start", "--rm-bc-rollouts", "3", "--gate-ordering", "0.3",
                                "--remeasure"))
    assert json.dumps(re["rewards"]["evta"]) == json.dumps(info["rewards"]["evta"])
    assert json.dumps(re["rewards"]["evta_soft"]) == json.dumps(again["rewards"]["evta_soft"])  # not asked: kept


@pytest.mark.slow
def test_reward_data_on_fresh_layouts(tmp_path):
    """--rm-data-layouts fresh: each BC-policy rollout on its own layout, each group of start rollouts on one of
    its own, none of them MT1's (the default's) and none the gate's."""
    from evta.data.store import EpisodeStore
    from evta.envs.metaworld import make_env
    from evta.rl.policies import layout_key

    args = _args(tmp_path, "--rm-data", "bc+start", "--rm-bc-rollouts", "3", "--rm-layouts", "2",
                 "--rm-data-layouts", "fresh")
    info = rl_table.prepare("drawer-close-v3", "privileged", ["sparse", "evta"], args)
    root = rl_table.obs_root(args, "drawer-close-v3", "privileged")
    assert root.name == "obs-privileged-d1-fresh-rmbcstart3-rml2-rmfresh" and info["rm_data_layouts"] == "fresh"
    layouts = {name: [layout_key(s[i]) for i in range(len(s))] for name in ("rm_bc_rollouts", "rm_rollouts", "gate")
               for s in [EpisodeStore(root / name)]}
    bc, start = layouts["rm_bc_rollouts"], layouts["rm_rollouts"]
    assert len(set(bc)) == 3  # one layout per BC-policy rollout
    assert start[0] == start[1] and start[2] == start[3] and start[0] != start[2]  # one per group of 2
    assert not (set(bc) | set(start)) & set(layouts["gate"])
    env = make_env("drawer-close-v3", max_steps=2, seed=rl_table.BC_LAYOUT_SEED)  # the default's 50 layouts
    mt1 = set()
    for seed in range(400):  # every one of MT1's 50 layouts, drawn at random per reset
        first = SimpleNamespace(observations={"state": env.reset(seed=seed)[0]["state"][None]})
        mt1.add(layout_key(first))
    env.close()
    assert len(mt1) == 50
    assert not set(bc) & mt1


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
                "dynamics": [{"episodes": 16 * (i + 1), "train_success": 0.1 * (i + 1), "all_failure_fraction": a,
                              "failure_ordering": o, "failure_ordering_groups": 1} for i, (a, o) in enumerate(rows)]}

    cells = [cell(0, [(1.0, 0.5), (0.5, None), (0.0, 0.1)]), cell(1, [(0.5, 0.3), (0.5, 0.2)])]
    d = rl_table.dynamics(cells, "t", "privileged", "evta")
    assert d["seeds"] == 2 and d["episodes"] == [16, 32]  # the iterations both seeds have
    assert d["all_failure_fraction"] == pytest.approx([0.75, 0.5])
    assert d["failure_ordering"] == pytest.approx([0.4, 0.2])  # an iteration without an ordering is left out
    assert rl_table.dynamics(cells, "t", "privileged", "sparse") == {}
    md = "\n".join(rl_table.dynamics_markdown({"t/privileged/evta": d, "t/privileged/sparse": {}}))
    # all-failure (0.75 + 0.5) / 2, ordering (0.4 + 0.2) / 2, training success of the first and last quarter
    assert "| t | privileged | evta | 2 | 0.62 | 0.30 | 0.100 → 0.200 |" in md and "| sparse |" not in md
    assert rl_table.dynamics_markdown({}) == []


def test_gate_table_reports_both_closeness_measures(tmp_path):
    """The gate table has a column per closeness measure; an entry prepared before the closest approach was
    recorded shows its one (end) ordering and a dash for the others; evta_soft's model names its distance."""
    args = _args(tmp_path, "--soft-distance", "closest")
    assert rl_table.model_dir(args, "t", "privileged", "evta_soft").name == "rm_evta_soft-closest"
    assert rl_table.model_dir(args, "t", "privileged", "evta").name == "rm_evta"
    assert rl_table.model_dir(_args(tmp_path), "t", "privileged", "evta_soft").name == "rm_evta_soft"
    new = {"heldout_tau_a": 0.9, "heldout_mse": 0.05, "group_tau_a": 1.0, "group_tau_a_groups": 4,
           "failure_ordering": 0.4, "failure_ordering_by": {"closest": {"value": 0.4, "groups": 8, "se": 0.125},
                                                            "end": {"value": -0.1, "groups": 11, "se": None},
                                                            "lift": {"value": 0.63, "groups": 5, "se": 0.06}},
           "soft_distance": "closest", "gate_pass": True}
    old = {"heldout_tau_a": 0.9, "heldout_mse": 0.05, "group_tau_a": 1.0, "group_tau_a_groups": 4,
           "failure_ordering": 0.12, "failure_ordering_groups": 15, "gate_pass": True}
    md = rl_table.gate_markdown({("t", "privileged"): {"rewards": {"evta_soft": new, "evta": old}}})
    assert "failure ordering (closest) | failure ordering (end) | failure ordering (lift)" in md
    assert "| evta_soft (closest) |" in md and "| 0.40 ± 0.12 (n=8) | -0.10 (n=11) | 0.63 ± 0.06 (n=5) |" in md
    assert "| evta |" in md and "| — | 0.12 (n=15) | — |" in md
