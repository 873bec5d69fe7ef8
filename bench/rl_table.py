"""The reward comparison table: rewards × MetaWorld tasks × seeds, same BC start, same budget.

For each task: the few-shot BC start policy (shared by every cell); reward models trained once on the
``--obs-set`` observations (default cameras+proprio; ``privileged`` renders no cameras and reads the
simulator state, as the earlier state-only tables did) — ``evta`` (TD) and ``mc`` on rollouts of the BC
policy itself (stochastic, the "rollouts of the SFT policy" of the paper), ``progress`` on expert
demonstrations — then one
``evta rl`` cell per (reward, seed): the same algorithm, the same number of interaction episodes, and
success over the same fixed evaluation episodes. Cells already finished are skipped (rerun to resume).

    .venv/bin/python bench/rl_table.py --tasks push-v3 reach-v3 drawer-close-v3 --seeds 0 1 --episodes 128
    .venv/bin/python bench/rl_table.py ... --background     # detached; log in bench/out/rl_table.log

Writes bench/out/rl_table.json, bench/out/rl_table.md and bench/out/rl_curves_<task>.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from evta.observations import DEFAULT_OBS_SET, OBS_SETS

REWARDS = ("sparse", "recap", "mc", "progress", "evta")
CAMERAS = ("corner", "gripperPOV")
METHOD_OF = {"evta": "td", "mc": "mc", "progress": "progress"}


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def train_reward_models(task: str, root: Path, bc_dir: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Train the mc / progress / evta models of one task (skipped when already there)."""
    import torch

    from evta.metrics import kendall_tau_a
    from evta.rl.bc import collect_demos
    from evta.rl.grpo import sample_episode
    from evta.rl.policies import GaussianPolicy
    from evta.rl.run import make_task_env
    from evta.training import TrainConfig, train

    info_path = root / "reward_models.json"
    if info_path.exists():
        info = json.loads(info_path.read_text())
        if info.get("obs_set", "privileged") != args.obs_set:  # tables before --obs-set were state-only
            raise SystemExit(f"{info_path}: reward models of obs set {info.get('obs_set', 'privileged')!r}, but "
                             f"--obs-set {args.obs_set}: use another --out-dir")
        return info
    policy = GaussianPolicy.from_pretrained(bc_dir)
    cameras = CAMERAS if args.obs_set != "privileged" else ()  # the policy reads the state either way
    env = make_task_env(task, cameras=cameras, max_steps=args.max_steps)
    gen = torch.Generator().manual_seed(12345)
    rollouts = [sample_episode(env, policy, 3_000_000 + i, gen)[0] for i in range(args.rm_rollouts)]
    held_out = [sample_episode(env, policy, 4_000_000 + i, gen)[0] for i in range(args.rm_heldout)]
    demos = collect_demos(task, args.rm_demos, seed=5_000_000, max_steps=args.max_steps, env=env)
    env.close()
    info: dict[str, Any] = {"obs_set": args.obs_set, "rollouts": len(rollouts),
                            "rollout_success": float(np.mean([e.success for e in rollouts])),
                            "demos": len(demos), "models": {}}
    for reward, method in METHOD_OF.items():
        data = demos if method == "progress" else rollouts
        cfg = TrainConfig(method=method, epochs=args.rm_epochs, text_encoder="hash", obs_set=args.obs_set, seed=0,
                          progress_bar=False, threads=1)
        t0 = time.time()
        model = train(data, cfg)
        model.save_pretrained(root / f"rm_{reward}")
        finals = [float(model.predict(ep, anchors=np.array([ep.num_frames - 1]))[0]) for ep in held_out]
        outcomes = [ep.success for ep in held_out]
        tau = kendall_tau_a([task] * len(held_out), outcomes, finals)
        info["models"][reward] = {"method": method, "dir": str(root / f"rm_{reward}"), "seconds": time.time() - t0,
                                  "heldout_tau_a": tau, "heldout_success": float(np.mean(outcomes))}
        log(f"{task}: reward model {reward} ({method}) trained in {time.time() - t0:.0f} s, held-out tau_a {tau:.2f}")
    info_path.write_text(json.dumps(info, indent=2) + "\n")
    return info


def summarise(cells: list[dict[str, Any]], tasks: list[str], rewards: list[str]) -> dict[str, Any]:
    table: dict[str, Any] = {}
    for task in tasks:
        row = {}
        for reward in rewards:
            finals = [c["final_success"] for c in cells if c["task"] == task and c["reward"] == reward]
            if finals:
                row[reward] = {"mean": float(np.mean(finals)), "std": float(np.std(finals)), "n": len(finals)}
        bc = [c["bc_success"] for c in cells if c["task"] == task]
        if bc:
            row["bc"] = {"mean": float(bc[0]), "std": 0.0, "n": 1}
        table[task] = row
    averages = {}
    for reward in [*rewards, "bc"]:
        vals = [table[t][reward]["mean"] for t in tasks if reward in table.get(t, {})]
        if vals:
            averages[reward] = float(np.mean(vals))
    return {"per_task": table, "average": averages}


def markdown(summary: dict[str, Any], tasks: list[str], rewards: list[str], meta: dict[str, Any]) -> str:
    cols = ["bc", *rewards]
    lines = [f"Success rate after {meta['episodes']} interaction episodes ({meta['algo']}), "
             f"{meta['eval_episodes']} fixed evaluation episodes per task, mean ± std over seeds {meta['seeds']}; "
             f"`bc` = the shared few-shot start policy; reward models read `{meta.get('obs_set', 'privileged')}`.", "",
             "| task | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for task in tasks:
        row = summary["per_task"].get(task, {})
        cells = []
        for c in cols:
            v = row.get(c)
            cells.append("—" if v is None else (f"{v['mean']:.2f}" if c == "bc" else f"{v['mean']:.2f} ± {v['std']:.2f}"))
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    avg = summary["average"]
    lines.append("| **average** | " + " | ".join(f"**{avg[c]:.2f}**" if c in avg else "—" for c in cols) + " |")
    return "\n".join(lines) + "\n"


def plot_task(cells: list[dict[str, Any]], task: str, rewards: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for reward in rewards:
        curves = [c["curve"] for c in cells if c["task"] == task and c["reward"] == reward]
        if not curves:
            continue
        n = min(len(c) for c in curves)
        x = [curves[0][i]["episodes"] for i in range(n)]
        y = np.array([[c[i]["eval_success"] for i in range(n)] for c in curves])
        ax.plot(x, y.mean(0), marker="o", label=reward)
        if len(curves) > 1:
            ax.fill_between(x, y.min(0), y.max(0), alpha=0.15)
    ax.set_xlabel("interaction episodes")
    ax.set_ylabel("eval success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(task)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["push-v3", "reach-v3", "drawer-close-v3"])
    parser.add_argument("--rewards", nargs="+", default=list(REWARDS), choices=REWARDS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--algo", default="grpo", choices=["grpo", "ppo", "iql"])
    parser.add_argument("--episodes", type=int, default=128, help="interaction episodes per cell")
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--rm-rollouts", type=int, default=60, help="BC rollouts to train mc/evta on")
    parser.add_argument("--rm-heldout", type=int, default=20, help="held-out BC rollouts for the reward check")
    parser.add_argument("--rm-demos", type=int, default=20, help="expert demos for the progress reward")
    parser.add_argument("--rm-epochs", type=int, default=8)
    parser.add_argument("--obs-set", choices=list(OBS_SETS), default=DEFAULT_OBS_SET,
                        help="what the reward models read (privileged: no cameras, the simulator state)")
    parser.add_argument("--out-dir", default="bench/out/rl_table")
    parser.add_argument("--summary-only", action="store_true",
                        help="write the table from the cells already finished, run nothing")
    parser.add_argument("--name", default="rl_table", help="output name: bench/out/NAME.json / .md / .log")
    parser.add_argument("--background", action="store_true", help="run detached, log to bench/out/NAME.log")
    args = parser.parse_args()

    if args.background:
        argv = [a for a in sys.argv[1:] if a != "--background"]
        Path("bench/out").mkdir(parents=True, exist_ok=True)
        logf = open(Path("bench/out") / f"{args.name}.log", "a")  # noqa: SIM115 (handed to the child)
        proc = subprocess.Popen([sys.executable, "-W", "ignore", __file__, *argv], stdout=logf, stderr=subprocess.STDOUT,
                                start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
        print(f"started pid {proc.pid}; log bench/out/{args.name}.log")
        return

    import torch

    from evta.rl.run import CellConfig, load_or_train_bc, run_cell

    torch.set_num_threads(1)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.time()
    cells: list[dict[str, Any]] = []
    rm_info: dict[str, Any] = {}
    for task in args.tasks:
        root = out_dir / task
        bc_dir = root / "bc"
        base = CellConfig(task=task, reward="sparse", algo=args.algo, episodes=args.episodes, out=str(root),
                          bc_dir=str(bc_dir), max_steps=args.max_steps, eval_episodes=args.eval_episodes)
        if not args.summary_only:
            _, bc_meta = load_or_train_bc(base)
            log(f"{task}: BC start success {bc_meta['eval']['success_rate']:.2f} "
                f"({bc_meta['key']['num_demos']} demos)")
        if any(r in METHOD_OF for r in args.rewards) and not args.summary_only:
            rm_info[task] = train_reward_models(task, root, bc_dir, args)
        elif (root / "reward_models.json").exists():
            rm_info[task] = json.loads((root / "reward_models.json").read_text())
        for seed in args.seeds:
            for reward in args.rewards:
                cell_dir = root / f"{reward}_{args.algo}_e{args.episodes}_seed{seed}"
                metrics_path = cell_dir / "metrics.json"
                if metrics_path.exists():
                    cells.append(json.loads(metrics_path.read_text()))
                    continue
                if args.summary_only:
                    continue
                model_dir = rm_info[task]["models"][reward]["dir"] if reward in METHOD_OF else None
                cfg = CellConfig(task=task, reward=reward, algo=args.algo, episodes=args.episodes, seed=seed,
                                 out=str(cell_dir), reward_model=model_dir, obs_set=args.obs_set if model_dir else None,
                                 bc_dir=str(bc_dir),
                                 max_steps=args.max_steps, eval_episodes=args.eval_episodes)
                m = run_cell(cfg)
                cells.append(m)
                log(f"{task} {reward} seed {seed}: {m['bc_success']:.2f} -> {m['final_success']:.2f} "
                    f"({m['seconds']:.0f} s)")
    summary = summarise(cells, args.tasks, args.rewards)
    meta = {"algo": args.algo, "episodes": args.episodes, "eval_episodes": args.eval_episodes, "seeds": args.seeds,
            "tasks": args.tasks, "rewards": args.rewards, "max_steps": args.max_steps, "obs_set": args.obs_set,
            "command": " ".join(["bench/rl_table.py", *sys.argv[1:]]), "seconds": time.time() - started}
    slim = [{k: c[k] for k in ("task", "reward", "algo", "seed", "bc_success", "final_success", "curve", "seconds")}
            for c in cells]
    Path("bench/out").mkdir(parents=True, exist_ok=True)
    Path(f"bench/out/{args.name}.json").write_text(json.dumps(
        {"meta": meta, "summary": summary, "reward_models": rm_info, "cells": slim}, indent=2, default=float) + "\n")
    md = markdown(summary, args.tasks, args.rewards, meta)
    Path(f"bench/out/{args.name}.md").write_text(md)
    suffix = "" if args.name == "rl_table" else f"_{args.name}"
    for task in args.tasks:
        plot_task(cells, task, args.rewards, Path(f"bench/out/rl_curves_{task}{suffix}.png"))
    print(md)
    log(f"done in {time.time() - started:.0f} s; wrote bench/out/{args.name}.json, {args.name}.md, rl_curves_*.png")


if __name__ == "__main__":
    main()
