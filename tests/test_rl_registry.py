"""The one algorithm interface: the registry and the options it generates, a toy algorithm added as one file
plus one registration line and run through ``evta rl`` and the table's cell runner, and what RLER takes from
an algorithm's declared properties instead of its name."""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest

from evta.rl import algorithms
from evta.rl.algorithms import ALGORITHMS, Budget, Marks, algorithm_from_args, get_algorithm, register

ROOT = Path(__file__).parents[1]


@pytest.fixture
def toy():
    """The toy algorithm registered for one test (and removed afterwards)."""
    from rl_toy_algorithm import Toy

    register(Toy)  # the one registration line
    yield Toy
    ALGORITHMS.pop(Toy.name)


def _table():
    spec = importlib.util.spec_from_file_location("rl_table", ROOT / "experiments/paper/rl_table.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_registered_algorithms_and_their_properties():
    assert list(algorithms.names()) == ["ppo", "grpo", "iql"]
    grpo, ppo, iql = get_algorithm("grpo"), get_algorithm("ppo"), get_algorithm("iql")
    assert (grpo.online, grpo.groups_rollouts, grpo.exact_marks) == (True, True, True)
    assert (ppo.online, ppo.groups_rollouts, ppo.exact_marks) == (True, False, False)
    assert (iql.online, iql.lr_field, iql.progress_key, iql.budget_unit) == (False, "actor_lr", "iql_steps",
                                                                              "IQL updates")
    with pytest.raises(ValueError, match="--algo: unknown 'sac'"):
        get_algorithm("sac")


def test_marks_fire_once_each_in_order():
    seen = []
    marks = Marks([4, 2], lambda progress, policy: seen.append(progress))
    fired = [p for p in (1, 2, 3, 5, 6, 9) if marks.reached(p)]
    assert fired == [2, 5]  # 2 reaches mark 2; 5 reaches mark 4; then none is left
    assert not Marks([1], None).reached(3)  # no callback: nothing is due


def test_grpo_budget_whole_iterations_and_layout_stream():
    grpo = get_algorithm("grpo").with_options(group_size=4, groups=2)
    assert grpo.episodes_used(Budget(episodes=20)) == 16 and grpo.episodes_used(Budget(episodes=3)) == 8
    cfg = grpo.run_config(Budget(episodes=16, layout_seed=5, first_episode=32))
    assert (cfg.episodes, cfg.layout_seed, cfg.first_group) == (16, 5, 8)
    assert get_algorithm("grpo").describe() == "episode-level GRPO (groups of 8)"


def test_options_are_generated_from_the_configs_and_reach_them():
    parser = argparse.ArgumentParser()
    algorithms.add_algorithm_arguments(parser)
    args = parser.parse_args(["--ppo-gamma", "1", "--ppo-gae-lambda", "0.9", "--grpo-advantage", "step",
                              "--iql-beta", "3.3", "--no-ppo-normalize-reward"])
    ppo, grpo, iql = (algorithm_from_args(name, args).config for name in ("ppo", "grpo", "iql"))
    assert (ppo.gamma, ppo.gae_lambda, ppo.normalize_reward, ppo.lr) == (1.0, 0.9, False, 3e-5)
    assert (grpo.advantage, grpo.group_size) == ("step", 8) and iql.beta == pytest.approx(3.3)
    defaults = parser.parse_args([])
    assert algorithm_from_args("ppo", defaults).config == get_algorithm("ppo").config  # defaults unchanged
    with pytest.raises(SystemExit):
        parser.parse_args(["--grpo-advantage", "token"])
    # the runner's fields are not options
    assert "--ppo-episodes" not in parser._option_string_actions and "--iql-steps" not in parser._option_string_actions
    # the cell's own --lr sets each algorithm's policy step size
    assert get_algorithm("iql").with_options(seed=3, lr=1e-3).config.actor_lr == 1e-3
    assert get_algorithm("iql").with_options(seed=3).config.seed == 3


def test_evta_rl_and_the_table_accept_the_estimator_options():
    from evta.cli import build_parser
    from evta.cli.rl import CONFIGS

    args = build_parser(only="rl").parse_args(["rl", "--task", "reach-v3", "--reward", "sparse", "--algo", "ppo",
                                               "--out", "x", "--ppo-gamma", "1", "--ppo-gae-lambda", "0.95",
                                               "--iql-steps", "10"])
    assert algorithm_from_args(args.algo, args).config.gamma == 1.0 and args.iql_steps == 10  # old names work
    assert len(CONFIGS) == 1 + len(ALGORITHMS)
    table = _table()
    targs = table.build_parser().parse_args(["--algo", "grpo", "--grpo-advantage", "step", "--out-dir", "o"])
    assert table.algorithm(targs).config.advantage == "step"
    assert table.cell_dir(targs, "push-v3", "privileged", "evta", 0).name == "evta_grpo_advantagestep_e256_seed0"
    plain = table.build_parser().parse_args(["--out-dir", "o"])
    assert table.cell_dir(plain, "push-v3", "privileged", "evta", 0).name == "evta_grpo_e256_seed0"  # as before


def test_rler_takes_its_options_to_the_algorithms_that_have_them():
    from evta.pipelines.rler import RLERConfig, configured_algorithm

    base = dict(task="push-v3", out="x", iql_batch=64, iql_beta=1.0, group_size=4)
    assert configured_algorithm(RLERConfig(algo="iql", **base)).config.batch_size == 64
    assert configured_algorithm(RLERConfig(algo="iql", **base)).config.beta == 1.0
    assert configured_algorithm(RLERConfig(algo="grpo", **base)).config.group_size == 4
    ppo = configured_algorithm(RLERConfig(algo="ppo", **base)).config
    assert ppo.batch_size == 256  # IQL's batch size is not PPO's


def test_no_algorithm_name_is_compared_outside_the_registry():
    pattern = re.compile(r"""(==|!=|\bin)\s*\(?\s*["'](ppo|grpo|iql)["']|["'](ppo|grpo|iql)["']\s*(==|!=)""")
    for rel in ("src/evta/rl/run.py", "src/evta/pipelines/rler.py", "experiments/paper/rl_table.py",
                "experiments/paper/rler_compare.py",
                "src/evta/cli/rl.py", "src/evta/cli/rler.py"):
        text = (ROOT / rel).read_text()
        assert not pattern.search(text), f"{rel}: {pattern.search(text).group(0)}"
    assert pattern.search('if cfg.algo == "grpo":') and pattern.search("x != 'iql'")  # the pattern does catch one


@pytest.mark.metaworld
def test_a_toy_algorithm_runs_through_evta_rl_and_the_table(toy, tmp_path):
    pytest.importorskip("metaworld")
    from evta.cli import main
    from evta.rl.policies import GaussianPolicy

    small = ["--num-demos", "1", "--bc-epochs", "5", "--max-steps", "25", "--eval-episodes", "2"]
    out = tmp_path / "cell"
    assert main(["rl", "--task", "reach-v3", "--reward", "sparse", "--algo", "toy", "--toy-shift", "0.25",
                 "--episodes", "4", "--curve-points", "2", "--out", str(out), "--bc-dir", str(tmp_path / "bc"),
                 *small]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["algo"] == "toy" and metrics["config"] == {"shift": 0.25, "seed": 0}
    assert [row["episode"] for row in metrics["history"]] == [0, 1, 2, 3]
    # the sparse reward reached the algorithm: each return is 1 for a success, 0 for a failure
    assert [row["return"] for row in metrics["history"]] == [float(row["success"]) for row in metrics["history"]]
    assert [p["episodes"] for p in metrics["curve"]] == [0, 2, 4]  # the mark at 2 episodes, then the final point
    bc, final = GaussianPolicy.from_pretrained(tmp_path / "bc"), GaussianPolicy.from_pretrained(out / "policy")
    np.testing.assert_allclose(final.action_net.bias.detach().numpy(), bc.action_net.bias.detach().numpy() + 0.25,
                               atol=1e-6)

    table = _table()
    args = table.build_parser().parse_args(["--algo", "toy", "--toy-shift", "0.5", "--episodes", "2",
                                            "--max-steps", "25", "--eval-episodes", "2", "--curve-eval-episodes", "1",
                                            "--out-dir", str(tmp_path / "table")])
    cell = table.run_one_cell("reach-v3", "privileged", "recap", 0, args)
    assert cell["algo"] == "toy" and cell["config"]["shift"] == 0.5 and len(cell["history"]) == 2
    for row in cell["history"]:  # RECAP: a failure at the 25-step cap returns exactly -1, a success more
        assert row["return"] == pytest.approx(-1.0) if not row["success"] else -1.0 < row["return"] <= 0.0
    assert table.cell_dir(args, "reach-v3", "privileged", "recap", 0).name == "recap_toy_shift0.5_e2_seed0"
    assert (table.cell_dir(args, "reach-v3", "privileged", "recap", 0) / "metrics.json").exists()


def test_fresh_evaluation_layouts_are_counted_and_disjoint_from_mt1s(toy, tmp_path):
    """--eval-layouts fresh: every evaluation episode on a layout of its own, none of MT1's 50 that the BC demos
    and training draw from; the cell reports how many distinct layouts it was evaluated on."""
    pytest.importorskip("metaworld")
    from evta.cli import main
    from evta.envs.policies import ExpertPolicy, rollout
    from evta.rl.policies import layout_key
    from evta.rl.run import make_task_env

    mt1 = make_task_env("reach-v3", max_steps=10)
    fresh = make_task_env("reach-v3", max_steps=10, layouts="fresh")
    try:
        expert = ExpertPolicy("reach-v3")
        trained_on = {layout_key(rollout(mt1, expert, seed=s)) for s in range(120)}
        evaluated = [layout_key(rollout(fresh, expert, seed=s)) for s in range(6)]
    finally:
        mt1.close(), fresh.close()
    assert len(trained_on) <= 50 and len(set(evaluated)) == 6 and not trained_on & set(evaluated)

    out = tmp_path / "cell"
    assert main(["rl", "--task", "reach-v3", "--reward", "sparse", "--algo", "toy", "--episodes", "2",
                 "--curve-points", "1", "--out", str(out), "--bc-dir", str(tmp_path / "bc"), "--num-demos", "1",
                 "--bc-epochs", "5", "--max-steps", "25", "--eval-episodes", "3", "--eval-layouts", "fresh"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["eval_layouts"] == "fresh" and metrics["eval_distinct_layouts"] == 3
    assert metrics["bc"]["key"]["eval_layouts"] == "fresh"


def test_the_table_names_cells_and_starts_by_their_demo_count_and_evaluation_layouts(toy, tmp_path):
    table = _table()
    args = table.build_parser().parse_args(["--num-demos", "reach-v3=2", "--eval-layouts", "fresh", "--episodes",
                                            "2", "--out-dir", str(tmp_path)])
    assert table.num_demos(args, "reach-v3") == 2 and table.num_demos(args, "push-v3") is None
    assert table.bc_dir(args, "reach-v3").name == "bc-d2-fresh" and table.bc_dir(args, "push-v3").name == "bc-fresh"
    assert table.cell_dir(args, "reach-v3", "privileged", "sparse", 0).name == "sparse_grpo_d2_evalfresh_e2_seed0"
    cfg = table.base_cell(args, "reach-v3")
    assert (cfg.num_demos, cfg.eval_layouts) == (2, "fresh")
    plain = table.build_parser().parse_args(["--out-dir", str(tmp_path)])
    assert table.bc_dir(plain, "reach-v3").name == "bc"  # the default start keeps its cache
    assert table.cell_dir(plain, "reach-v3", "privileged", "sparse", 0).name == "sparse_grpo_e256_seed0"
    with pytest.raises(SystemExit):
        table.build_parser().parse_args(["--num-demos", "reach-v3=0"])
