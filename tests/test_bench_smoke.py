"""Every bench and experiment script run once, as ``__main__`` in a process of its own, with its smallest
settings: it exits 0 and writes what it says it writes (into the test's tmp_path, never bench/out/ or runs/), a
result in the one schema of :mod:`evta.results`.

Timing benchmarks get ``--busy-ok`` (they refuse a busy machine otherwise, see bench/_common.py). The
scripts that read a finished ``evta demo`` run share one made here from the synthetic random walk (its
stores, an ``evta train`` run and the files a demo run leaves), so no simulator runs for them. A benchmark
that ``run_all.py`` knows also has its result read by ``run_all.headline``, the summary row run_all prints.
Scripts whose cheapest run still takes minutes, or that are run by another test already, are listed in
``SKIPPED`` with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
EXPERIMENTS = ROOT / "experiments"
sys.path.insert(0, str(BENCH))

import run_all  # noqa: E402
from evta.results import read_result  # noqa: E402

SCRIPT_PATHS = {p.stem: p for p in sorted([*BENCH.glob("*.py"), *EXPERIMENTS.rglob("*.py")])
                if not p.stem.startswith("_")}
"""every bench and experiment script by name (names are unique across both trees)"""
SCRIPTS = sorted(SCRIPT_PATHS)
EXPERIMENT_NAMES = {p.stem for p in EXPERIMENTS.rglob("*.py")}
BENCHMARKS = {Path(script).stem for script, *_ in run_all.BENCHES.values()}
OWN_FORMAT = {"rl_table": "the paper's RL table keeps the format its doc block and resumable cells are read from"}
"""scripts whose output is not a result in the schema, with the reason"""


@dataclass(frozen=True)
class Smoke:
    """One script's smallest run."""

    argv: Callable[[Path, Path], list[str]]
    """its arguments from ``(tmp, run)``: the script's own folder and the shared fake demo run"""
    output: str = "out.json"
    """the JSON it must write, relative to ``tmp``"""
    needs: tuple[str, ...] = ()
    """modules without which it is skipped"""
    marks: tuple = ()
    reads_run: bool = False
    """whether it reads the fake demo run (it then starts once that is built)"""
    prepare: Callable[[Path, Path], None] | None = None
    """what it expects in ``tmp`` before it starts, from ``(tmp, run)``"""


def _seed_finished_variant(tmp: Path, run: Path) -> None:
    """A ``time_to_quality`` output folder whose baseline variant finished earlier (so it is reused, not rerun)."""
    variant = tmp / "ttq" / "baseline"
    variant.mkdir(parents=True)
    for name in ("timings.json", "results.json", "benchmark.json"):
        shutil.copy(run / name, variant / name)
    (variant / "ttq_run.json").write_text(json.dumps({"command": "evta demo", "wall_s": 60.0, "load_before": 0.1,
                                                      "load_after": 0.2}))


def _seed_finished_cell(tmp: Path, run: Path) -> None:
    """One finished ``window_k_ablation`` cell (w=5, K=16); the others are reported as not done."""
    cell = tmp / "ablation" / "w5_k16"
    cell.mkdir(parents=True)
    shutil.copy(run / "results.json", cell / "results.json")


METAWORLD = (pytest.mark.metaworld,)
SMOKE: dict[str, Smoke] = {
    "bench_collect": Smoke(lambda t, r: ["--tasks", "drawer-close-v3", "--episodes", "1", "--size", "16",
                                         "--max-steps", "10", "--workers", "1", "--busy-ok",
                                         "--out", str(t / "out.json")], needs=("metaworld",), marks=METAWORLD),
    "bench_contention": Smoke(lambda t, r: ["--kinds", "python", "render", "--size", "16", "--seconds", "0.1",
                                            "--repeats", "1", "--busy-ok", "--out", str(t / "out.json")],
                              needs=("metaworld",), marks=METAWORLD),
    "bench_encoder": Smoke(lambda t, r: ["--images", "2", "--repeats", "1", "--busy-ok",
                                         "--out", str(t / "out.json")]),
    "bench_flops": Smoke(lambda t, r: ["--threads", "1", "--steps", "1", "--matmul", "64", "--busy-ok",
                                       "--out", str(t / "out.json")]),
    "bench_memory": Smoke(lambda t, r: ["--episodes", "2", "--frames", "9", "--size", "32", "--steps", "1",
                                        "--cache", "2", "--threads", "1", "--obs-set", "privileged",
                                        "--out", str(t / "out.json")]),
    "bench_render": Smoke(lambda t, r: ["--cameras", "corner", "--size", "16", "--renders", "1", "--busy-ok",
                                        "--out", str(t / "out.json")], needs=("metaworld",), marks=METAWORLD),
    "bench_scoring": Smoke(lambda t, r: ["--frames", "9", "--windows", "3", "--size", "16", "--batch", "4",
                                         "--repeats", "1", "--threads", "1", "--last-layer", "reward-row",
                                         "--busy-ok", "--out", str(t / "out.json")]),
    "bench_serve": Smoke(lambda t, r: ["--requests", "4", "--concurrency", "2", "--hostile", "0", "--warmup", "1",
                                       "--image-size", "16", "--threads", "1", "--time-cap", "60", "--busy-ok",
                                       "--out", str(t / "out.json")], needs=("uvicorn", "starlette")),
    "bench_conv_width": Smoke(lambda t, r: ["--channels", "8-16", "4-8", "--steps", "1", "--repeats", "1",
                                            "--images", "4", "--busy-ok", "--out", str(t / "out.json")]),
    "bench_td_vs_mc": Smoke(lambda t, r: ["--steps", "1", "--repeats", "1", "--threads", "1", "--batch-size", "4",
                                          "--busy-ok", "--out", str(t / "out.json")]),
    "bench_training": Smoke(lambda t, r: ["--chunks", "2", "--frame-skips", "2", "--methods", "td", "--episodes",
                                          "2", "--frames", "11", "--size", "16", "--batch-size", "4", "--steps", "1",
                                          "--repeats", "1", "--threads", "1", "--busy-ok",
                                          "--out", str(t / "out.json")]),
    "bench_vlm": Smoke(lambda t, r: ["--batch", "1", "--image-size", "32", "--steps", "1", "--threads", "1",
                                     "--out", str(t / "out.json")], needs=("transformers", "peft"),
                       marks=(pytest.mark.vlm,)),
    "bench_vlm_memory": Smoke(lambda t, r: ["--sizes", "tiny", "--windows", "1", "--out", str(t / "out.json")],
                              needs=("transformers", "peft"), marks=(pytest.mark.vlm,)),
    "bench_wrapper": Smoke(lambda t, r: ["--envs", "1", "--steps", "2", "--size", "16", "--busy-ok",
                                         "--out", str(t / "out.json")], needs=("metaworld",), marks=METAWORLD),
    "context_ablation": Smoke(lambda t, r: ["--episodes", "4", "--epochs", "1", "--seeds", "0",
                                            "--out", str(t / "out.json")]),
    "layouts_ablation": Smoke(lambda t, r: ["--preset", "smoke", "--methods", "td", "--jobs", "1", "--threads", "1",
                                            "--workers", "1", "--episodes", "1", "--eval-rollouts", "1", "--demos",
                                            "1", "--epochs", "1", "--out-dir", str(t / "lay")],
                              "lay/layouts_ablation.json", needs=("metaworld",), marks=METAWORLD),
    "iql_start": Smoke(lambda t, r: ["--num-demos", "1", "--bc-epochs", "1", "--max-steps", "10", "--rollouts", "2",
                                     "--steps", "1", "--arms", "as run", "beta 0", "--eval-episodes", "2",
                                     "--out", str(t / "out.json")], needs=("metaworld",), marks=METAWORLD),
    "start_rule": Smoke(lambda t, r: ["--tasks", "drawer-close-v3", "--demos", "1", "--shifts", "shift-x:0.1",
                                      "--episodes", "2", "--expert-episodes", "1", "--bc-epochs", "1", "--max-steps",
                                      "10", "--out", str(t / "out.json")], needs=("metaworld",), marks=METAWORLD),
    "bc_layout_rates": Smoke(lambda t, r: ["--tasks", "drawer-close-v3", "--fresh", "2", "--mt1", "1",
                                           "--construction-seeds", "0", "--out", str(t / "out.json")],
                             needs=("metaworld",), marks=METAWORLD),
    "demo_dips": Smoke(lambda t, r: ["--data", str(r / "data/seed0"), "--out", str(t / "out.json"), str(r / "train/td")],
                       reads_run=True),
    "layout_gap": Smoke(lambda t, r: ["--data", str(r / "data/seed0"), "--out", str(t / "out.json"), str(r / "train/td"),
                                      "--goal-pixels", "drawer-close-v3"], reads_run=True),
    "rl_table": Smoke(lambda t, r: ["--summary-only", "--out-dir", str(t / "table")], "table/table.json"),
    "serve_alternate": Smoke(lambda t, r: ["--arm", f"a={ROOT / 'src'}", "--arm", f"b={ROOT / 'src'}", "--rounds", "1",
                                           "--out-dir", str(t / "alt"), "--busy-ok",
                                           "--bench-args=--requests 4 --concurrency 2 --hostile 0 --warmup 1 "
                                           "--image-size 16 --threads 1 --time-cap 60"],
                             "alt/summary.json", needs=("uvicorn", "starlette")),
    "stopping_rule": Smoke(lambda t, r: ["--walks", "12", "--test-walks", "4", "--rules", "epochs", "recipe",
                                         "floor2x", "long", "--epochs", "1", "--ema-every", "1",
                                         "--out", str(t / "out.json")]),
    "state_only": Smoke(lambda t, r: ["--run", str(r), "--epochs", "1", "--text-encoder", "hash",
                                      "--out", str(t / "out.json")],
                        reads_run=True),
    "terminal_fit": Smoke(lambda t, r: ["--runs", str(r), "--threads", "1", "--out", str(t / "out.json")],
                          reads_run=True),
    "terminal_separability": Smoke(lambda t, r: ["--train", str(r / "data/seed0/train_rollouts"), "--test",
                                                 str(r / "data/seed0/eval_rollouts"), "--out", str(t / "out.json")],
                                   reads_run=True),
    "time_to_quality": Smoke(lambda t, r: ["--out", str(t / "ttq"), "--variants", "baseline", "--busy-ok"],
                             "ttq/time_to_quality.json", reads_run=True, prepare=_seed_finished_variant),
    "timing_leak": Smoke(lambda t, r: ["--tasks", "drawer-close-v3", "--episodes", "5", "--frame-skips", "2",
                                       "--out", str(t / "out.json")], needs=("metaworld",), marks=METAWORLD),
    "validation_metrics": Smoke(lambda t, r: ["--store", str(r / "data/seed0/train_rollouts"), "--out",
                                              str(t / "out.json"), str(r / "train/td"), "--at-steps", "0", "100000"],
                                reads_run=True),
    "window_k_ablation": Smoke(lambda t, r: ["--data", str(r), "--out", str(t / "ablation"), "--summary-only",
                                             "--json", str(t / "out.json")], reads_run=True,
                               prepare=_seed_finished_cell),
}
SKIPPED = {
    "gpu_check": "tests/test_gpu_check.py runs it on CPU (tiny Qwen3-VL, smallest settings) in-process",
    "rler_compare": "its cheapest run is one `evta rler` per arm on MetaWorld (minutes); tests/test_rler.py "
                    "checks its commands, summary, paired tests and pilot gain on four real arms",
    "run_all": "runs every timing benchmark at --quick into bench/out/ (minutes); each is smoke-run here, "
               "and run_all.headline reads their JSON",
}


def test_every_script_is_smoke_run_or_skipped_with_a_reason():
    assert set(SMOKE) | set(SKIPPED) == set(SCRIPTS) and not set(SMOKE) & set(SKIPPED)
    assert set(SMOKE) >= BENCHMARKS


def make_demo_run(run: Path) -> Path:
    """What ``evta demo --out`` leaves for one seed, on the synthetic random walk: the splits' stores, a TD
    model in ``runs/seed0/td/model`` (from ``evta train``, whose ``--out`` is ``train/td``), benchmark.json,
    results.json and timings.json."""
    from evta.cli import main as evta
    from evta.data.store import EpisodeStore
    from evta.envs.synthetic import make_dataset

    data = run / "data" / "seed0"
    rollouts = {"train_rollouts": make_dataset(20, seed=0)[0], "eval_rollouts": make_dataset(12, seed=1)[0]}
    rollouts["eval_demos"] = [ep for ep in make_dataset(12, seed=2)[0] if ep.success][:3]
    for split, episodes in rollouts.items():
        store = EpisodeStore(data / split)
        for i, ep in enumerate(episodes):
            store.append(ep, source="synthetic", task=ep.task, seed=i)
    assert {ep.success for ep in rollouts["train_rollouts"]} == {True, False}  # both outcomes to separate
    assert evta(["train", "--store", str(data / "train_rollouts"), "--out", str(run / "train" / "td"),
                 "--epochs", "1", "--val-fraction", "0.15", "--seed", "0", "--text-encoder", "hash",
                 "--obs-set", "privileged", "--d-model", "32", "--n-layers", "1", "--threads", "1",
                 "--no-progress-bar"]) in (0, None)
    shutil.copytree(run / "train" / "td" / "model", run / "runs" / "seed0" / "td" / "model")
    avg = {"voc": 0.8, "vroc": 0.9, "mse": 0.05, "tau_a": 0.95}
    (run / "results.json").write_text(json.dumps({"evta": {"average": avg}}))
    (run / "timings.json").write_text(json.dumps({"seed0/collect/train_rollouts": 10.0, "seed0/train/td": 30.0,
                                                  "seed0/eval/td": 2.0}))
    (run / "benchmark.json").write_text(json.dumps({
        "config": {"methods": ["td"], "jobs": 1, "ema_every": 16},
        "selection": {"0": {"td": {"best_val_score": 0.1, "best_epoch": 0, "history": [{}]}}}}))
    return run


def _available(smoke: Smoke) -> bool:
    import importlib.util

    return all(importlib.util.find_spec(module) is not None for module in smoke.needs)


# Each script runs as __main__ (runpy) in a process of its own, forked from one launcher that has imported numpy
# and torch once: that start-up (~4 s of CPU) is most of a smallest run, and paying it once for all of them
# keeps the file within its budget. Up to MAX_AT_ONCE scripts run side by side. Protocol: one JSON job a
# line on stdin ({"name", "script", "argv", "log"}), one {"name", "rc"} line on stdout as each finishes.
MAX_AT_ONCE = 4
LAUNCHER = r"""
import json, os, runpy, select, sys, time, traceback
import numpy, torch  # noqa: F401  (loaded before the forks)

def run(job):
    fd = os.open(job["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    code = 0
    try:
        sys.argv = [job["script"], *job["argv"]]
        sys.path.insert(0, os.path.dirname(job["script"]))
        runpy.run_path(job["script"], run_name="__main__")
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)

pending, running, eof, buf = [], {}, False, b""
while not (eof and not pending and not running):
    if not eof and select.select([0], [], [], 0.05)[0]:
        chunk = os.read(0, 65536)
        eof = not chunk
        *lines, buf = (buf + chunk).split(b"\n")
        pending += [json.loads(line) for line in lines if line.strip()]
    elif eof:
        time.sleep(0.05)
    while pending and len(running) < int(sys.argv[1]):
        job = pending.pop(0)
        pid = os.fork()
        if pid == 0:
            run(job)
        running[pid] = job["name"]
    for pid in list(running):
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            print(json.dumps({"name": running.pop(pid), "rc": os.waitstatus_to_exitcode(status)}), flush=True)
"""


@pytest.fixture(scope="module")
def runs(request, tmp_path_factory) -> dict[str, tuple[Path, Future]]:
    """The selected scripts' runs as ``{name: (its folder, its exit status to come)}``; its output is in
    ``<folder>/log.txt``. The scripts that read the fake demo run start once it is built."""
    root = tmp_path_factory.mktemp("bench")
    selected = {item.callspec.params["name"] for item in request.session.items
                if getattr(item, "originalname", None) == "test_script_runs_with_its_smallest_settings"}
    names = [n for n in SMOKE if n in selected and _available(SMOKE[n])]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1",
           "OPENBLAS_NUM_THREADS": "1"}
    launcher = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(MAX_AT_ONCE)], cwd=ROOT, env=env,
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    started: dict[str, tuple[Path, Future]] = {}

    def report() -> None:
        for line in launcher.stdout:
            done = json.loads(line)
            started[done["name"]][1].set_result(done["rc"])
        for _, future in started.values():  # the launcher died: what did not finish failed
            if not future.done():
                future.set_result(-1)

    def start(name: str) -> None:
        tmp = root / name
        tmp.mkdir()
        smoke = SMOKE[name]
        if smoke.prepare is not None:
            smoke.prepare(tmp, root / "demo")
        started[name] = (tmp, Future())
        job = {"name": name, "script": str(SCRIPT_PATHS[name]), "argv": smoke.argv(tmp, root / "demo"),
               "log": str(tmp / "log.txt")}
        launcher.stdin.write(json.dumps(job) + "\n")
        launcher.stdin.flush()

    for name in (n for n in names if not SMOKE[n].reads_run):
        start(name)
    reader = threading.Thread(target=report, daemon=True)
    reader.start()
    if any(SMOKE[n].reads_run for n in names):
        make_demo_run(root / "demo")
    for name in (n for n in names if SMOKE[n].reads_run):
        start(name)
    launcher.stdin.close()
    yield started
    launcher.wait(timeout=600)
    reader.join(timeout=10)


def _cases():
    for name in SCRIPTS:
        if name in SKIPPED:
            yield pytest.param(name, marks=pytest.mark.skip(reason=SKIPPED[name]), id=name)
        else:  # a script in neither table fails its own case (and the test above) instead of the collection
            yield pytest.param(name, marks=SMOKE[name].marks if name in SMOKE else (), id=name)


@pytest.mark.parametrize("name", list(_cases()))
def test_script_runs_with_its_smallest_settings(name: str, runs: dict[str, tuple[Path, Future]]):
    if name not in SMOKE:
        pytest.fail(f"{SCRIPT_PATHS[name]}: give it a smallest run in SMOKE, or a reason in SKIPPED")
    smoke = SMOKE[name]
    for module in smoke.needs:
        pytest.importorskip(module)
    tmp, future = runs[name]
    rc = future.result(timeout=600)
    assert rc == 0, f"{name} exited {rc}\n" + (tmp / "log.txt").read_text()[-5000:]
    if name in OWN_FORMAT:
        assert json.loads((tmp / smoke.output).read_text())
        return
    result = read_result(tmp / smoke.output)  # refused unless it is in the one result schema
    assert result["name"] == name and result["kind"] == ("experiment" if name in EXPERIMENT_NAMES else "benchmark")
    assert result["rows"] or result["summary"]
    if name in BENCHMARKS:  # run_all's summary row reads this JSON
        goal, measured, met = run_all.headline(result)
        assert measured and "unreadable" not in measured


def test_results_follow_one_schema():
    from evta.results import Column, format_table, make_result, validate

    result = make_result("bench_x", config={"threads": 1, "out": Path("x.json")}, rows=[{"w": 5, "speedup": 2.5}],
                         columns=[Column("w"), Column("speedup", spec=".1f", suffix="x")], summary={"best": 2.5},
                         goal="speedup >= 2", goal_met=True, headline="2.5x", machine_info={"load_average_at_start": 0.1})
    assert validate(json.loads(json.dumps(result))) == []
    assert result["config"]["out"] == "x.json" and "load_average_at_end" in result["machine"]
    assert run_all.headline(result) == ("speedup >= 2", "2.5x", "True")
    assert validate({**result, "rows": {}}) == ["'rows' is dict"]
    assert validate({**result, "kind": "study"}) == ["kind 'study' is not one of benchmark, experiment"]
    assert "missing 'machine'" in validate({k: v for k, v in result.items() if k != "machine"})
    assert format_table(result["rows"], [Column("w"), Column("speedup", spec=".1f", suffix="x")]).splitlines() == [
        "w speedup", "5    2.5x"]
    assert format_table([{"a": 1, "b": None}], markdown=True).splitlines() == ["| a | b |", "|---|---|", "| 1 | - |"]


def test_run_all_reads_every_result_the_same_way(tmp_path):
    from evta.results import read_result, write_result

    for name in ("bench_a", "bench_b"):
        write_result(tmp_path / f"{name}.json", name, rows=[{"x": 1}], headline=f"{name} measured",
                     goal=None if name == "bench_a" else "x >= 1", goal_met=None if name == "bench_a" else True)
    assert run_all.headline(read_result(tmp_path / "bench_a.json")) == ("report", "bench_a measured", "-")
    assert run_all.headline(read_result(tmp_path / "bench_b.json")) == ("x >= 1", "bench_b measured", "True")
    (tmp_path / "old.json").write_text(json.dumps({"benchmark": "bench_old", "rows": []}))
    with pytest.raises(ValueError, match="not a result file"):
        read_result(tmp_path / "old.json")
