"""RLER against fixed and sparse rewards, arms with shared seeds, paired tests across seeds; resumable.

    .venv/bin/python experiments/paper/rler_compare.py --pilot --pilot-tasks hammer-v3 coffee-push-v3 plate-slide-v3
    .venv/bin/python experiments/paper/rler_compare.py --task hammer-v3 --seeds 0 1 2 3 --background

Arms (every arm of a seed starts from the same BC policy and sees the same GRPO layouts and exploration
noise, the same held-out and evaluation episodes, and the same interaction budget):

* ``A`` RLER: the reward model fine-tuned every round on the new policy's rollouts
  (``evta rler --reward-schedule evolve``);
* ``B`` frozen: round 0's reward model held fixed for the whole budget (``--reward-schedule frozen``);
* ``C`` matched fixed: one model trained on arm A's pooled reward data with arm A's total optimizer
  steps, then the start policy optimised once with the whole budget (``--baseline fixed`` of arm A's run);
* ``Cp`` (C′) the fixed reward under the loop's rounds: C's model for every round, with A's rounds,
  exploration resets and optimiser restarts (``--reward-schedule given --reward-model A/fixed/reward/model``),
  so that A − C′ differs in the evolving reward alone; it starts as soon as its seed's arm A run (with C)
  has finished, so that whole seeds finish first;
* ``D`` sparse: 1 at success, no model (``--reward-schedule sparse``).

Each (seed, arm) is one ``evta rler`` run in ``OUT/<task>-<algo>/seed<S>/<A|B|Cp|D>`` (C lives in A's
directory); a rerun of this command resumes every unfinished run and skips finished ones, so it can be
stopped at any time. After each run finishes, the summary is rewritten: ``OUT/<task>-<algo>/summary.json``,
``summary.md`` and ``curves.png`` (success of every arm along the budget, mean over seeds). Paired tests
(``evta.eval.stats.compare_arms``: sign-flip test over seeds, Holm-adjusted over the family A−B, A−C, A−C′, A−D,
Student-t interval) are on the final policies' success, per split.

``--pilot`` instead runs a short sparse-reward GRPO round on each ``--pilot-tasks`` task and reports the
training-success gain (mean training success over the last quarter of the budget minus the first
quarter), to choose a task on which the policy improves at all. Anything after ``--`` is passed to every
``evta rler`` command verbatim (e.g. ``-- --num-demos 3 --max-steps 120``).
"""

# No `from __future__ import annotations`: tests load this file by its path, outside sys.modules, where a
# dataclass cannot resolve string annotations (CompareConfig's).
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from evta.config import opt, same_as
from evta.pipelines.rler import RLERConfig
from evta.results import write_json

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the shared options, also when loaded by its path
from _paper_options import ConfigParser, PaperOptions, option_values  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_OUT = ROOT / "bench" / "out" / "rler_arms"
ARMS = ("A", "B", "C", "Cp", "D")
ARM_NAMES = {"A": "RLER (evolving reward)", "B": "round-0 reward, frozen", "C": "matched fixed reward",
             "Cp": "fixed reward, the loop's rounds", "D": "sparse reward"}
SCHEDULE = {"A": "evolve", "B": "frozen", "Cp": "given", "D": "sparse"}
AFTER_A = ("Cp",)  # arms that read arm A's finished run
PILOT_GAIN = 0.15


@dataclasses.dataclass
class CompareConfig:
    """The options of ``rler_compare.py``, most of them passed on to every ``evta rler`` run
    (:class:`evta.pipelines.rler.RLERConfig`'s); the arguments after ``--`` are in ``rler_args``."""

    task: str | None = same_as(RLERConfig, "task", default=None,
                               help="MetaWorld task (default: none; required unless --pilot: choose it with the pilot)")
    seeds: list[int] = same_as(PaperOptions, "seeds")
    arms: list[str] = opt(list(ARMS), "arms to run, " + "; ".join(f"{a}: {n}" for a, n in ARM_NAMES.items())
                          + " (C runs inside A's run; Cp after it, on C's model)", nargs="+", choices=ARMS)
    rounds: int = same_as(RLERConfig, "rounds", default=3)
    algo: str = same_as(RLERConfig, "algo", default="grpo", choices=["iql", "grpo"],
                        help="policy optimiser: iql (offline, on the collected rollouts) or grpo (online)")
    policy_episodes: int = same_as(RLERConfig, "policy_episodes", default=128,
                                   help="GRPO interaction episodes per round (the fixed baseline gets R times as many)")
    episodes_per_round: int = same_as(RLERConfig, "episodes_per_round", default=48,
                                      help="collected rollouts per round (GRPO: round 0 only; later rounds train on "
                                           "GRPO's)")
    collect_group_size: int = same_as(RLERConfig, "collect_group_size", default=8)
    group_size: int = same_as(RLERConfig, "group_size")
    heldout_episodes: int = same_as(RLERConfig, "heldout_episodes", default=48)
    sigma: float = same_as(PaperOptions, "sigma")
    eval_episodes: int = same_as(RLERConfig, "eval_episodes", default=100)
    reward_epochs: int = same_as(RLERConfig, "reward_epochs", default=30,
                                 help="reward-model epochs per round (TD on 48 rollouts: 5 epochs are ~75 steps, "
                                      "short of converged)")
    reward_data: str = same_as(RLERConfig, "reward_data")
    iql_steps: int = same_as(RLERConfig, "iql_steps")
    iql_beta: float = same_as(RLERConfig, "iql_beta")
    iql_demos: str = same_as(RLERConfig, "iql_demos")
    iql_gamma: float = same_as(RLERConfig, "iql_gamma")
    iql_critic_lr: float = same_as(RLERConfig, "iql_critic_lr")
    eval_layouts: str = same_as(RLERConfig, "eval_layouts")
    obs: str = same_as(RLERConfig, "obs", default="privileged",
                       help="reward-model observation set (privileged: the simulator state, as the RL table's main "
                            "cells)")
    ood: str = same_as(RLERConfig, "ood")
    parallel: int = same_as(PaperOptions, "workers")
    out_dir: str = same_as(PaperOptions, "out_dir", default=str(DEFAULT_OUT))
    pilot: bool = opt(False, "run the sparse-GRPO task pilot instead")
    pilot_tasks: list[str] = opt(["hammer-v3", "coffee-push-v3", "plate-slide-v3"],
                                 "tasks of the pilot, one sparse-GRPO run each", nargs="+")
    pilot_episodes: int = opt(256, "GRPO interaction episodes of each pilot run")
    pilot_eval_episodes: int = opt(30, "evaluation episodes per split of each pilot run")
    pilot_seed: int = opt(0, "seed of the pilot runs")
    background: bool = same_as(PaperOptions, "background")
    rler_args: list[str] = dataclasses.field(default_factory=list)
    """the arguments after ``--``, passed to every ``evta rler`` command verbatim"""

    def __post_init__(self) -> None:
        if not self.pilot and not self.task:
            raise ValueError("--task is required (run --pilot first to choose one)")
        self.arms = [a for a in ARMS if a in self.arms]


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---------------------------------------------------------------------- commands
def common_args(args: CompareConfig) -> list[str]:
    out = ["--rounds", str(args.rounds), "--algo", args.algo, "--episodes-per-round", str(args.episodes_per_round),
           "--collect-group-size", str(args.collect_group_size), "--group-size", str(args.group_size),
           "--heldout-episodes", str(args.heldout_episodes), "--eval-episodes", str(args.eval_episodes),
           "--reward-epochs", str(args.reward_epochs), "--reward-data", args.reward_data,
           "--policy-episodes", str(args.policy_episodes), "--iql-steps", str(args.iql_steps),
           "--iql-beta", str(args.iql_beta), "--iql-demos", args.iql_demos, "--iql-gamma", str(args.iql_gamma),
           "--iql-critic-lr", str(args.iql_critic_lr), "--eval-layouts", args.eval_layouts,
           "--obs", args.obs, "--ood", args.ood, "--threads", "1"]
    if args.sigma is not None:
        out += ["--sigma", str(args.sigma)]
    return out + list(args.rler_args)


def experiment_dir(args: CompareConfig) -> Path:
    return Path(args.out_dir) / f"{args.task}-{args.algo}"


def run_dir(args: CompareConfig, seed: int, job: str) -> Path:
    return experiment_dir(args) / f"seed{seed}" / job


def needs_c(args: CompareConfig) -> bool:
    """Arm A's run also trains the fixed baseline C: for C itself, or for the arms that optimise C's model."""
    return "C" in args.arms or any(a in args.arms for a in AFTER_A)


def jobs(args: CompareConfig, after_a: bool = False) -> list[tuple[int, str]]:
    """(seed, run) pairs, seed-major so that whole seeds finish first; arm C runs inside arm A's run. With
    ``after_a``: the arms that read arm A's finished run (C′), run after the others."""
    if after_a:
        return [(seed, arm) for seed in args.seeds for arm in AFTER_A if arm in args.arms]
    runs = [a for a in ("A", "B", "D") if a in args.arms or (a == "A" and needs_c(args))]
    return [(seed, run) for seed in args.seeds for run in runs]


def schedule(args: CompareConfig) -> tuple[list[tuple[int, str]], dict[tuple[int, str], tuple[int, str]]]:
    """Every (seed, run) in the order they start, seed by seed (a seed's C′ right after its A), and what each
    waits for: ``{(seed, "Cp"): (seed, "A")}`` (C′ reads A's finished fixed model)."""
    first, later = jobs(args), jobs(args, after_a=True)
    order = [key for seed in args.seeds for key in first + later if key[0] == seed]
    return order, {key: (key[0], "A") for key in later}


def rler_command(args: CompareConfig, seed: int, job: str) -> list[str]:
    cmd = [sys.executable, "-m", "evta.cli", "rler", "--task", args.task, "--seed", str(seed),
           "--reward-schedule", SCHEDULE[job], *common_args(args), "--out", str(run_dir(args, seed, job))]
    if job == "A" and needs_c(args):
        cmd += ["--baseline", "fixed"]
    if SCHEDULE[job] == "given":
        cmd += ["--reward-model", str(run_dir(args, seed, "A") / "fixed" / "reward" / "model")]
    return cmd


def pilot_dir(args: CompareConfig, task: str) -> Path:
    return Path(args.out_dir) / "pilot" / f"{task}-seed{args.pilot_seed}"


def pilot_command(args: CompareConfig, task: str) -> list[str]:
    return [sys.executable, "-m", "evta.cli", "rler", "--task", task, "--seed", str(args.pilot_seed),
            "--reward-schedule", "sparse", "--algo", "grpo", "--rounds", "1", "--episodes-per-round", "1",
            "--group-size", str(args.group_size), "--policy-episodes", str(args.pilot_episodes),
            "--eval-episodes", str(args.pilot_eval_episodes), "--obs", "privileged", "--threads", "1",
            *(["--sigma", str(args.sigma)] if args.sigma is not None else []), *args.rler_args,
            "--out", str(pilot_dir(args, task))]


def run_all(commands: dict[Any, list[str]], parallel: int, on_done: Any = None,
            after: dict[Any, Any] | None = None) -> list[Any]:
    """Run the commands in their order, ``parallel`` at a time, each one named in ``after`` only once the
    command it waits for has finished (and not at all when that one failed); returns the keys whose command
    failed."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT / "src")}
    after = {k: v for k, v in (after or {}).items() if v in commands}
    pending, running, failed, finished = list(commands), {}, [], set()
    start = time.time()
    while pending or running:
        for key in [k for k in pending if after.get(k) in failed]:
            pending.remove(key)
            log(f"{key}: not run, {after[key]} failed")
        while len(running) < parallel:
            ready = [k for k in pending if k not in after or after[k] in finished]
            if not ready:
                break
            key = ready[0]
            pending.remove(key)
            log(f"{key}: {' '.join(commands[key])}")
            running[key] = subprocess.Popen(commands[key], env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
        time.sleep(1)
        for key, proc in list(running.items()):
            if proc.poll() is not None:
                del running[key]
                log(f"{key}: exit {proc.returncode} ({time.time() - start:.0f} s since start)")
                if proc.returncode:
                    failed.append(key)
                else:
                    finished.add(key)
                    if on_done is not None:
                        on_done()
    return failed


# ---------------------------------------------------------------------- results
def load_rounds(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads((path / "rounds.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def arm_results(args: CompareConfig) -> dict[str, dict[int, dict[str, Any]]]:
    """``{arm: {seed: {"final": {"id", "ood"}, "curve": [...], "rounds": [...]}}}`` for every finished run."""
    out: dict[str, dict[int, dict[str, Any]]] = {a: {} for a in args.arms}
    for seed in args.seeds:
        for arm in args.arms:
            data = load_rounds(run_dir(args, seed, "A" if arm == "C" else arm))
            if data is None:
                continue
            if arm == "C":
                if not data.get("fixed"):
                    continue
                curve = data["fixed"]["curve"]
            else:
                if len(data["rounds"]) != args.rounds or "success_id" not in data["rounds"][-1]:
                    continue
                curve = data["curve"]
            out[arm][seed] = {"final": {"id": curve[-1]["success_id"], "ood": curve[-1]["success_ood"]},
                              "curve": curve, "rounds": data["rounds"] if arm != "C" else None,
                              "budget_unit": data["budget_unit"]}
    return out


def mean_sd(values: list[float]) -> tuple[float, float]:
    values = [v for v in values if v is not None and not math.isnan(v)]
    if not values:
        return math.nan, math.nan
    m = sum(values) / len(values)
    return m, (sum((v - m) ** 2 for v in values) / max(1, len(values) - 1)) ** 0.5


def paired_tests(results: dict[str, dict[int, dict[str, Any]]]) -> dict[str, Any]:
    from evta.eval.stats import compare_arms

    tests: dict[str, Any] = {}
    others = [a for a in results if a != "A"]
    for split in ("id", "ood", "mean"):
        table = {arm: {seed: (r["final"]["id"] + r["final"]["ood"]) / 2 if split == "mean" else r["final"][split]
                       for seed, r in per_seed.items()} for arm, per_seed in results.items()}
        if "A" in table and table["A"] and others:
            tests[split] = compare_arms(table, "A", others)
    return tests


def drift_summary(results: dict[str, dict[int, dict[str, Any]]], rounds: int) -> list[dict[str, Any]]:
    """Per round, over seeds: the previous model (before) and the adapted model (after) on π_k's held-out
    rollouts in arm A, how many seeds had drift present, and arm B's frozen model against itself."""
    rows = []
    for k in range(1, rounds):
        row: dict[str, Any] = {"round": k}
        for arm in ("A", "B"):
            per_seed = [r["rounds"][k] for r in results.get(arm, {}).values()]
            if not per_seed:
                continue
            for which in ("heldout_before", "heldout_after"):
                for metric in ("mse", "group_tau_a"):
                    row[f"{arm}_{which}_{metric}"] = mean_sd([(r.get(which) or {}).get(metric, math.nan)
                                                              for r in per_seed])[0]
            row[f"{arm}_drift_present"] = sum(bool(r.get("drift_present")) for r in per_seed)
            row[f"{arm}_previous_degraded"] = sum(bool(r.get("previous_degraded")) for r in per_seed)
            row[f"{arm}_seeds"] = len(per_seed)
        rows.append(row)
    return rows


def _cell(v: float, digits: int = 3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def p_floor(pairs: int) -> float:
    """The smallest two-sided p an exact sign-flip test over ``pairs`` nonzero differences can give."""
    return 2.0 / 2 ** pairs


def min_pairs_for_holm(comparisons: int = 3, alpha: float = 0.05) -> int:
    """The fewest pairs whose smallest possible p passes Holm's first threshold ``alpha / comparisons``."""
    return next(n for n in range(1, 64) if p_floor(n) <= alpha / comparisons)


def markdown(args: CompareConfig, results: dict[str, Any], tests: dict[str, Any], drift: list[dict[str, Any]],
             failed: list[Any]) -> str:
    seeds = sorted({s for per_seed in results.values() for s in per_seed})
    lines = [f"# RLER arms on {args.task} ({args.algo}, {args.rounds} rounds)", "",
             f"Seeds {seeds}; {args.eval_episodes} ID and {args.eval_episodes} OOD evaluation episodes per policy "
             f"(OOD: {args.ood}), deterministic actions; exploration σ {args.sigma}; reward models on "
             f"`{args.obs}`; {args.heldout_episodes} held-out rollouts per round ({args.group_size} per layout).", "",
             "| arm | seeds | success ID | success OOD | per seed (ID / OOD) |", "|---|---|---|---|---|"]
    for arm, per_seed in results.items():
        ids = [per_seed[s]["final"]["id"] for s in sorted(per_seed)]
        oods = [per_seed[s]["final"]["ood"] for s in sorted(per_seed)]
        (mi, si), (mo, so) = mean_sd(ids), mean_sd(oods)
        pairs = ", ".join(f"{a:.2f} / {b:.2f}" for a, b in zip(ids, oods))
        lines.append(f"| {arm}: {ARM_NAMES[arm]} | {len(per_seed)} | {_cell(mi, 2)} ± {_cell(si, 2)} "
                     f"| {_cell(mo, 2)} ± {_cell(so, 2)} | {pairs} |")
    drift_rounds = [r["round"] for r in drift if r.get("A_drift_present")]
    lines += ["", "Paired tests, A − other arm over seeds (sign-flip p, Holm over the family, 95% t interval):", "",
              "| split | other arm | n | mean A − other | 95% CI | p | p (Holm) | wins / losses / ties |",
              "|---|---|---|---|---|---|---|---|"]
    for split, family in tests.items():
        for other, t in family.items():
            lines.append(f"| {split} | {other} | {t['n']} | {t['mean']:+.3f} | [{t['ci_low']:+.3f}, {t['ci_high']:+.3f}] "
                         f"| {t['p']:.3f} | {t['p_holm']:.3f}{' *' if t['significant'] else ''} "
                         f"| {t['wins']} / {t['losses']} / {t['ties']} |")
    pairs = min((t["n"] for family in tests.values() for t in family.values()), default=0)
    family = max((len(f) for f in tests.values()), default=0)  # Holm runs over each split's comparisons
    if pairs and pairs < min_pairs_for_holm(family):
        lines += ["", f"With {pairs} paired seeds an exact sign-flip test cannot give p below 2/2^{pairs} = "
                  f"{p_floor(pairs):.3f}, so no difference here can pass Holm over {family} comparisons at 0.05; "
                  f"{min_pairs_for_holm(family)} seeds are the fewest that can."]
    if not drift_rounds:
        lines += ["", "**No drift was measured in arm A in any round** (previous model's terminal MSE never "
                  "≥ 0.03 above the adapted one's, within-group τ_a never ≥ 0.1 below, on any seed): the "
                  "comparison of arms above is one of rounds without drift."]
    lines += ["", "Drift per round (mean over seeds, π_k's held-out rollouts; before = M_{k−1}, after = M_k; "
              "drift present: seeds passing the gate; previous degraded: M_{k−1} worse on π_k than on π_{k−1}):",
              "", "| round | A MSE before | A MSE after | A group τ_a before | A group τ_a after | A drift present "
              "| A previous degraded | B previous degraded |", "|---|---|---|---|---|---|---|---|"]
    for r in drift:
        lines.append(f"| {r['round']} | {_cell(r.get('A_heldout_before_mse'))} | {_cell(r.get('A_heldout_after_mse'))} "
                     f"| {_cell(r.get('A_heldout_before_group_tau_a'))} | {_cell(r.get('A_heldout_after_group_tau_a'))} "
                     f"| {r.get('A_drift_present', 'n/a')}/{r.get('A_seeds', 0)} "
                     f"| {r.get('A_previous_degraded', 'n/a')}/{r.get('A_seeds', 0)} "
                     f"| {r.get('B_previous_degraded', 'n/a')}/{r.get('B_seeds', 0)} |")
    if failed:
        lines += ["", f"Failed runs (rerun this command to retry): {failed}"]
    lines += ["", "![curves](curves.png)", ""]
    return "\n".join(lines)


def plot_curves(results: dict[str, Any], path: Path, title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 3.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharey=True)
    unit = "budget"
    for arm, per_seed in results.items():
        if not per_seed:
            continue
        curves = [r["curve"] for r in per_seed.values()]
        unit = next(iter(per_seed.values()))["budget_unit"]
        n = min(len(c) for c in curves)
        xs = [curves[0][i]["budget"] for i in range(n)]
        for ax, split in zip(axes, ("id", "ood")):
            stats = [mean_sd([c[i][f"success_{split}"] for c in curves]) for i in range(n)]
            means = [m for m, _ in stats]
            ax.plot(xs, means, marker="o", label=f"{arm}: {ARM_NAMES[arm]}")
            if len(curves) > 1:
                ax.fill_between(xs, [m - s / len(curves) ** 0.5 for m, s in stats],
                                [m + s / len(curves) ** 0.5 for m, s in stats], alpha=0.15)
    for ax, split in zip(axes, ("in distribution", "out of distribution")):
        ax.set_title(f"success, {split}")
        ax.set_xlabel(unit)
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("success (mean ± s.e. over seeds)")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def write_summary(args: CompareConfig, failed: list[Any], seconds: float) -> dict[str, Any]:
    results = arm_results(args)
    tests = paired_tests(results)
    drift = drift_summary(results, args.rounds)
    out = experiment_dir(args)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"args": {k: v for k, v in option_values(args).items() if k != "background"},
               "commands": {f"seed{s}/{j}": rler_command(args, s, j) for s, j in jobs(args)},
               "results": results, "paired_tests": tests, "drift": drift,
               "drift_in_any_round": any(r.get("A_drift_present") for r in drift),
               "failed": [list(f) for f in failed], "seconds": seconds}
    write_json(out / "summary.json", summary)
    (out / "summary.md").write_text(markdown(args, results, tests, drift, failed))
    plot_curves(results, out / "curves.png", f"{args.task}, {args.algo}, seeds {sorted(args.seeds)}")
    return summary


def training_gain(train_success: list[float]) -> dict[str, float]:
    """Mean training success over the last quarter of the iterations minus the first quarter (≥ 1 each)."""
    n = len(train_success)
    q = max(1, n // 4)
    first, last = sum(train_success[:q]) / q, sum(train_success[-q:]) / q
    return {"first": first, "last": last, "gain": last - first, "iterations": n}


def pilot(args: CompareConfig) -> int:
    commands = {task: pilot_command(args, task) for task in args.pilot_tasks}
    failed = run_all(commands, args.parallel)
    rows = []
    for task in args.pilot_tasks:
        state_path = pilot_dir(args, task) / "state.json"
        if task in failed or not state_path.exists():
            rows.append({"task": task, "failed": True})
            continue
        steps = json.loads(state_path.read_text())["steps"]
        gain = training_gain(steps["r0.policy"]["train_success"])
        rows.append({"task": task, **gain, "bc_success_id": steps["start"]["success_id"],
                     "final_success_id": steps["r0.eval"]["success_id"], "improves": gain["gain"] >= PILOT_GAIN})
    lines = [f"# Sparse-GRPO pilot: {args.pilot_episodes} episodes, σ {args.sigma}, seed {args.pilot_seed}", "",
             "| task | train success, first quarter | last quarter | gain | BC eval ID | final eval ID | "
             f"gain ≥ {PILOT_GAIN} |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("failed"):
            lines.append(f"| {r['task']} | failed | | | | | |")
        else:
            lines.append(f"| {r['task']} | {r['first']:.2f} | {r['last']:.2f} | {r['gain']:+.2f} "
                         f"| {r['bc_success_id']:.2f} | {r['final_success_id']:.2f} | {'yes' if r['improves'] else 'no'} |")
    text = "\n".join(lines) + "\n"
    out = Path(args.out_dir) / "pilot"
    out.mkdir(parents=True, exist_ok=True)
    (out / "pilot.md").write_text(text)
    write_json(out / "pilot.json", {"args": option_values(args), "commands": commands, "tasks": rows})
    print(text)
    return 1 if failed else 0


def build_parser() -> ConfigParser:
    """The command line: :class:`CompareConfig`'s options; ``parse_args`` gives a :class:`CompareConfig`."""
    return ConfigParser(CompareConfig, __doc__, epilog="arguments after -- go to every evta rler command")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    own, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    args = build_parser().parse_args(own)
    args.rler_args = extra
    if args.background:
        log_path = Path(args.out_dir) / ("pilot.log" if args.pilot else f"{args.task}-{args.algo}.log")
        log_path.parent.mkdir(parents=True, exist_ok=True)
        rest = [a for a in own if a != "--background"] + (["--", *extra] if extra else [])
        with open(log_path, "ab") as fh:
            proc = subprocess.Popen(["nohup", sys.executable, "-W", "ignore", __file__, *rest], stdout=fh,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        print(f"running in the background (pid {proc.pid}); log: {log_path}")
        return 0
    if args.pilot:
        return pilot(args)
    start = time.time()
    order, after = schedule(args)
    commands = {key: rler_command(args, *key) for key in order}
    failed = run_all(commands, args.parallel, on_done=lambda: write_summary(args, [], time.time() - start),
                     after=after)
    summary = write_summary(args, failed, time.time() - start)
    print((experiment_dir(args) / "summary.md").read_text())
    return 1 if failed or not summary["results"].get("A") else 0


if __name__ == "__main__":
    sys.exit(main())
