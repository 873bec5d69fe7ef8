"""Why offline IQL loses a BC start's success, arm by arm, on one fixed set of the start's rollouts.

RLER improves its policy with IQL on rollouts of the current policy. A run of IQL from the few-shot BC start
on hammer-v3 ended far below the start (0.27 → 0.05). This experiment takes one data set (``--rollouts`` of
the start at exploration ``--sigma``, on MT1's layouts) and trains IQL from the start under arms that change
one thing each: the AWR temperature β (β = 0 makes the actor loss behaviour cloning on the same data, which
must not lose the start's success), the actor's step size and update count, whether the actor also fits the
exploration std, γ, and whether the start's own expert demos join the data (the critics' and the actor's, or
the actor's only), alone and with the paper's settings. Every arm's final policy
is evaluated with deterministic actions on ``--eval-episodes`` fresh layouts (no other step sees them), the
start on the same episodes, so differences are paired.

    .venv/bin/python experiments/rler/iql_start.py --task hammer-v3 --out runs/experiments/iql_start.json
    .venv/bin/python experiments/rler/iql_start.py --arms "beta 0" "beta 0, + demos" "+ demos" "paper" \
        "paper + demos" --seeds 0 1 2 --out runs/experiments/iql_start_seeds.json
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from evta.config import opt
from evta.results import Column, parse_config, print_table, write_result

# One change at a time against "as run" (the settings RLER used); "paper" is the eVTA paper's IQL settings
# (γ 1, expectile 0.7, β 0.3, max weight 20, policy lr 1e-6, value and critic lr 1e-4, 30 epochs).
# "demos": the start's successful expert demos join the data, "all" (critics and actor) or "actor" (the
# actor's AWR data only: the critics learn from the rollouts alone and give the demos' advantages);
# "demo_share": that fraction of each batch drawn from the demos (default: uniformly over the union).
PAPER = {"gamma": 1.0, "actor_lr": 1e-6, "critic_lr": 1e-4, "value_lr": 1e-4, "epochs": 30}
PAPER_CRITICS = {"gamma": 1.0, "critic_lr": 1e-4, "value_lr": 1e-4}
ARMS: dict[str, dict[str, Any]] = {
    "as run": {},
    "beta 0": {"beta": 0.0},
    "beta 0, std fixed": {"beta": 0.0, "learn_log_std": False},
    "beta 0, + demos": {"beta": 0.0, "demos": "all"},
    "std fixed": {"learn_log_std": False},
    "actor lr 1e-5": {"actor_lr": 1e-5},
    "gamma 1": {"gamma": 1.0},
    "+ demos": {"demos": "all"},
    "+ demos, actor only": {"demos": "actor"},
    "paper": PAPER,
    "paper + demos": {**PAPER, "demos": "all"},
    "paper + demos, actor only": {**PAPER, "demos": "actor"},
    "paper critics + demos": {**PAPER_CRITICS, "demos": "all"},
    "paper critics + demos, actor only": {**PAPER_CRITICS, "demos": "actor"},
    "beta 0, + demos, share 0.5": {"beta": 0.0, "demos": "all", "demo_share": 0.5},
    "+ demos, share 0.25": {"demos": "all", "demo_share": 0.25},
    "+ demos, share 0.5": {"demos": "all", "demo_share": 0.5},
    "paper critics + demos, share 0.5": {**PAPER_CRITICS, "demos": "all", "demo_share": 0.5},
}


@dataclasses.dataclass
class IQLStartConfig:
    """The options of ``iql_start.py``."""

    task: str = opt("hammer-v3", "MetaWorld task")
    num_demos: int = opt(5, "expert demos of the BC start")
    bc_epochs: int = opt(100, "BC epochs of the start")
    max_steps: int = opt(150, "episode cap")
    sigma: float = opt(0.1, "exploration std of the start's rollouts (the data)")
    ood: str | None = opt(None, "also evaluate every policy out of distribution (evta rler's --ood, e.g. "
                                "shift-x:0.3), on as many fresh layouts")
    rollouts: int = opt(50, "rollouts of the start in the data (the paper's round: 50)")
    reward: str = opt("sparse", "reward of the critics (a baseline reward: sparse or recap)", choices=["sparse", "recap"])
    steps: int = opt(2000, "IQL updates of an arm without its own epoch count (RLER's per-round default)")
    arms: list[str] = opt(list(ARMS), "arms to run", nargs="+", choices=list(ARMS))
    seeds: list[int] = opt([0], "IQL seeds (each arm runs each)", nargs="+")
    eval_episodes: int = opt(100, "evaluation episodes, each on a fresh layout")
    threads: int = opt(1, "torch threads")
    out: str = opt("runs/experiments/iql_start.json", "JSON written here")


def start_and_data(cfg: IQLStartConfig):
    """The BC start, its demos' transitions and ``cfg.rollouts`` rollouts of it at ``cfg.sigma``."""
    from evta.envs.metaworld import make_env
    from evta.rl.bc import BCConfig, clone_demos, collect_demos
    from evta.rl.starts import grouped_rollouts

    env = make_env(cfg.task, cameras=(), max_steps=cfg.max_steps)
    try:
        demos = collect_demos(cfg.task, cfg.num_demos, max_steps=cfg.max_steps, env=env)
        start, _ = clone_demos(demos, BCConfig(epochs=cfg.bc_epochs))
        data = grouped_rollouts(env, start.with_std(cfg.sigma), 7_000_000, cfg.rollouts, 1)
    finally:
        env.close()
    return start, demos, data


def run_arm(name: str, seed: int, start, demos, data, cfg: IQLStartConfig) -> tuple[Any, dict[str, Any]]:
    from evta.rl.iql import IQLConfig, concat_transitions, episodes_to_transitions, train_iql
    from evta.rl.reward import RewardSpec

    arm = dict(ARMS[name])
    with_demos, epochs = arm.pop("demos", None), arm.pop("epochs", None)
    spec = RewardSpec(cfg.reward, cfg.max_steps)
    transitions = episodes_to_transitions(data, [spec.episode(ep) for ep in data])
    if with_demos:
        good = [d for d in demos if d.success]
        expert = episodes_to_transitions(good, [spec.episode(ep) for ep in good])
        transitions = concat_transitions([transitions, expert], actor_only=[False, with_demos == "actor"],
                                         demo=[False, True])
    base = IQLConfig(seed=seed)
    steps = cfg.steps if epochs is None else max(1, epochs * len(transitions) // base.batch_size)
    iql_cfg = dataclasses.replace(base, steps=steps, **arm)
    t0 = time.time()
    policy, history, _ = train_iql(transitions, start.with_std(cfg.sigma), iql_cfg)
    return policy, {"steps": steps, "transitions": len(transitions), "seconds": time.time() - t0,
                    "final_std": float(policy.log_std.detach().exp().mean()),
                    "final_actor_loss": history[-1]["actor"]}


def main(argv: list[str] | None = None) -> None:
    cfg = parse_config(IQLStartConfig, __doc__, argv)
    torch.set_num_threads(cfg.threads)
    from evta.envs.metaworld import make_env
    from evta.rl.policies import evaluate_policy

    start, demos, data = start_and_data(cfg)
    seeds = range(10_000, 10_000 + cfg.eval_episodes)
    env = make_env(cfg.task, cameras=(), max_steps=cfg.max_steps, layouts="fresh")
    ood = None
    if cfg.ood:
        from evta.pipelines.rler import parse_ood, shift_layouts

        kind, value = parse_ood(cfg.ood)
        ood = (make_env(cfg.task, cameras=(), max_steps=cfg.max_steps, seed=int(value), layouts="fresh")
               if kind == "layouts" else
               shift_layouts(make_env(cfg.task, cameras=(), max_steps=cfg.max_steps, layouts="fresh"), value))
    base = evaluate_policy(env, start, seeds)
    base_ood = evaluate_policy(ood, start, seeds) if ood is not None else None
    rows = [{"arm": "start (BC)", "seed": None, "success": base["success_rate"], "diff": 0.0, "wins": 0,
             "losses": 0, "steps": 0}]
    if base_ood is not None:
        rows[0].update(success_ood=base_ood["success_rate"], diff_ood=0.0)
    for name in cfg.arms:
        for seed in cfg.seeds:
            policy, info = run_arm(name, seed, start, demos, data, cfg)
            res = evaluate_policy(env, policy, seeds)
            a, b = np.asarray(res["outcomes"]), np.asarray(base["outcomes"])
            rows.append({"arm": name, "seed": seed, "success": res["success_rate"], "diff": float(a.mean() - b.mean()),
                         "wins": int((a & ~b).sum()), "losses": int((~a & b).sum()), **info})
            if ood is not None:
                res_ood = evaluate_policy(ood, policy, seeds)
                rows[-1].update(success_ood=res_ood["success_rate"],
                                diff_ood=res_ood["success_rate"] - base_ood["success_rate"])
            print(f"{name} seed {seed}: {res['success_rate']:.2f} (start {base['success_rate']:.2f})"
                  + (f", OOD {rows[-1]['success_ood']:.2f} (start {base_ood['success_rate']:.2f})" if ood else ""),
                  flush=True)
    env.close()
    if ood is not None:
        ood.close()
    columns = [Column("arm"), Column("seed"), Column("success", spec=".2f"), Column("diff", "vs start", "+.2f"),
               Column("wins", "episodes won"), Column("losses", "episodes lost"), Column("steps", "updates"),
               Column("final_std", "std", ".3f")]
    if ood is not None:
        columns[4:4] = [Column("success_ood", "OOD", ".2f"), Column("diff_ood", "OOD vs start", "+.2f")]
    print_table(rows, columns)
    arms = {}
    for name in cfg.arms:
        mine = [r for r in rows if r["arm"] == name]
        diffs = [r["diff"] for r in mine]
        arms[name] = {"seeds": [r["seed"] for r in mine], "success": [r["success"] for r in mine],
                      "mean_success": float(np.mean([r["success"] for r in mine])),
                      "mean_diff": float(np.mean(diffs)),
                      "sd_diff": float(np.std(diffs, ddof=1)) if len(diffs) > 1 else None,
                      "seeds_at_or_above_start": int(sum(d >= 0 for d in diffs))}
        if ood is not None:
            arms[name].update(success_ood=[r["success_ood"] for r in mine],
                              mean_success_ood=float(np.mean([r["success_ood"] for r in mine])),
                              mean_diff_ood=float(np.mean([r["diff_ood"] for r in mine])))
        print(f"{name}: mean {arms[name]['mean_success']:.3f} ({arms[name]['mean_diff']:+.3f} vs start), "
              f"per seed {', '.join(f'{v:.2f}' for v in arms[name]['success'])}")
    beta0 = [r for r in rows if r["arm"] == "beta 0"]
    write_result(cfg.out, "iql_start", kind="experiment", config=cfg, columns=columns, rows=rows,
                 summary={"start_success": base["success_rate"], "start_layouts": base["layouts"],
                          "start_success_ood": None if base_ood is None else base_ood["success_rate"],
                          "data_success": float(np.mean([ep.success for ep in data])), "data_rollouts": len(data),
                          "demo_successes": int(sum(d.success for d in demos)), "arms": arms},
                 goal="IQL with beta 0 (behaviour cloning on the same data) ends at or above the start",
                 goal_met=bool(beta0) and all(r["diff"] >= 0 for r in beta0) if beta0 else None,
                 headline=f"start {base['success_rate']:.2f} on {base['layouts']} fresh layouts; "
                          + ", ".join(f"{r['arm']} {r['success']:.2f}" for r in rows[1:]))


if __name__ == "__main__":
    main()
