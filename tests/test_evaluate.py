"""evaluate() and `evta eval` on small real-format episodes.

A tiny model that fulfils the SuccessModel contract exactly (its p̂ is the mean of the first state
coordinate over the unpadded frames of a window) gives hand-computable answers; the lead's
RewardModel, trained for a moment on the synthetic random walk, checks the whole path end to end.
"""

import csv
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from evta import Episode, EpisodeStore  # noqa: E402
from evta.cli import eval as eval_cli  # noqa: E402
from evta.cli import main as cli_main  # noqa: E402
from evta.data.windows import eval_anchors  # noqa: E402
from evta.eval import metrics, report  # noqa: E402
from evta.eval.evaluate import evaluate  # noqa: E402
from evta.models.base import SuccessModel  # noqa: E402


class MeanProgressModel(SuccessModel):
    """p̂(x_t) = mean over the window's real (unpadded) frames of ``state[0]``."""

    def __init__(self, window: int = 5, stride: int = 2, corrupt: bool = False):
        super().__init__()
        self.window, self.stride, self.corrupt = window, stride, corrupt
        self.gain = torch.nn.Parameter(torch.ones(()))

    @property
    def observation_keys(self):
        return ["state"]

    def encode_frames(self, frames):
        return (frames["state"][:, :1] * self.gain)[:, None, :]  # [N, 1 token, d=1]

    def score_features(self, tasks, features, mask):
        values = features[:, :, 0, 0]
        weights = mask.to(values.dtype)
        p = (values * weights).sum(1) / weights.sum(1)
        return p + float("nan") if self.corrupt else p

    def check_episode(self, episode):
        if "state" not in episode.observations:
            raise ValueError(f"episode {episode.name!r}: field 'observations': needs 'state'")


def _walk(final, frames=21, success=True, task="reach the goal", env_name=None, name=None, suite=None):
    progress = np.linspace(0.0, final, frames, dtype=np.float32)
    state = np.stack([progress, np.zeros_like(progress)], axis=1)
    meta = {k: v for k, v in (("env_name", env_name), ("suite", suite)) if v}
    return Episode(task=task, observations={"state": state}, success=success, meta=meta, name=name)


def _data():
    demos = [_walk(1.0, env_name="A", name=f"demoA{i}", frames=21 + i) for i in range(3)]
    demos += [_walk(1.0, env_name="B", name="demoB"), _walk(0.5, success=False, env_name="B", name="badB")]
    rollouts = [_walk(1.0, env_name="A", name="a-s"), _walk(0.3, success=False, env_name="A", name="a-f"),
                _walk(1.0, env_name="B", name="b-s")]
    return demos, rollouts


def test_hand_computed_metrics():
    model = MeanProgressModel()
    demos, rollouts = _data()
    res = evaluate(model, demos, rollouts, every=5, suites={"A": "easy", "B": "hard"})
    task_a, task_b = res["tasks"]["A"], res["tasks"]["B"]
    # a monotone demo: forward p̂ rises, reversed p̂ (windows [a+8..a], padding masked) falls
    assert task_a["voc"] == pytest.approx(1.0) and task_a["vroc"] == pytest.approx(1.0)
    assert task_a["n_demos"] == 3 and task_b["n_demos"] == 1 and task_b["n_demos_failed_skipped"] == 1
    # terminal window of a 21-frame walk: frames 12..20 step 2 -> mean progress 0.8 * final
    assert task_a["mse"] == pytest.approx(((0.8 - 1.0) ** 2 + (0.8 * 0.3) ** 2) / 2)
    assert task_a["tau_a"] == pytest.approx(1.0)
    assert math.isnan(task_b["tau_a"])  # only successes among B's rollouts
    assert res["average"]["tau_a"] == pytest.approx(1.0)  # macro over tasks with both outcomes
    assert task_b["mse"] == pytest.approx(0.04)
    assert res["average"]["mse"] == pytest.approx((task_a["mse"] + 0.04) / 2)
    assert (task_a["n_rollouts"], task_a["n_success"], task_a["n_failure"]) == (2, 1, 1)

    # Brier/ECE at the VOC anchors plus the terminal frame, against the hard outcome
    anchors = np.append(eval_anchors(21, 5), 20)
    p_success = model.predict(rollouts[0], anchors)
    p_failure = model.predict(rollouts[1], anchors)
    expected = metrics.brier(np.concatenate([p_success, p_failure]),
                             np.concatenate([np.ones(len(anchors)), np.zeros(len(anchors))]))
    assert task_a["brier"] == pytest.approx(expected)
    assert task_a["n_anchors"] == 2 * len(anchors)
    full = [model.predict(r) for r in rollouts[:2]]
    assert task_a["residual"] == pytest.approx(metrics.temporal_consistency_residual(full, 2))

    assert res["suites"]["easy"]["voc"] == pytest.approx(1.0) and res["suites"]["easy"]["tasks"] == ["A"]
    assert res["suites"]["hard"]["mse"] == pytest.approx(0.04)
    assert res["average"]["n_rollouts"] == 3 and res["average"]["n_tasks"] == 2
    assert sum(res["reliability"]["count"]) == 3 * len(anchors)


def test_reversed_windows_look_backwards_from_the_end():
    # T = 22 (not a multiple of k): forward anchors [5, 10, 15, 20], reversed anchors [2, 7, 12, 17]
    demo = _walk(1.0, frames=23)
    curve = evaluate(MeanProgressModel(), [demo], [], every=5)["curves"]["demos"]["reach the goal"][0]
    # forward anchor 5: frames [-3, -1, 1, 3, 5] -> mean of 1, 3, 5
    assert curve["forward"][0] == pytest.approx(3 / 22)
    # first reversed anchor = original frame 20, window [28, 26, 24, 22, 20]: beyond-the-end frames padded
    assert curve["reversed"][0] == pytest.approx(21 / 22)
    # last reversed anchor = original 5: window [13, 11, 9, 7, 5]
    assert curve["reversed"][-1] == pytest.approx(9 / 22)
    assert len(curve["reversed"]) == len(curve["forward"]) == 4


def test_vroc_sees_reversed_presentation_in_order():
    # a demo that is flat then rises: forward rises (VOC > 0) and reversed falls (VROC > 0)
    progress = np.concatenate([np.zeros(10), np.linspace(0, 1, 21)]).astype(np.float32)
    demo = Episode(task="t", observations={"state": np.stack([progress, progress], 1)}, success=True)
    res = evaluate(MeanProgressModel(), [demo], [], every=3)
    curve = res["curves"]["demos"]["t"][0]
    assert np.all(np.diff(curve["forward"]) >= 0) and np.all(np.diff(curve["reversed"]) <= 0)
    assert res["tasks"]["t"]["vroc"] > 0.9
    assert math.isnan(res["tasks"]["t"]["mse"])  # no rollouts: NaN, not 0


def test_curves_are_bounded_and_streaming_iterables_work():
    rollouts = (_walk(1.0 if i % 2 else 0.2, success=bool(i % 2), name=f"r{i}") for i in range(10))
    res = evaluate(MeanProgressModel(), iter([]), rollouts, max_curves=2)
    groups = res["curves"]["rollouts"]["reach the goal"]
    assert len(groups["success"]) == 2 and len(groups["failure"]) == 2
    assert len(groups["success"][0]) == 21
    assert res["tasks"]["reach the goal"]["n_rollouts"] == 10
    assert math.isnan(res["average"]["voc"])


def test_bad_model_output_and_empty_input_are_errors():
    with pytest.raises(RuntimeError, match="'a-s'.*NaN"):
        evaluate(MeanProgressModel(corrupt=True), [], [_walk(1.0, name="a-s")])
    with pytest.raises(ValueError, match="no demonstrations and no rollouts"):
        evaluate(MeanProgressModel(), [], [])


def _check_outputs(out_dir, method):
    data = json.loads((out_dir / "results.json").read_text())
    assert set(data) == {method}
    assert set(data[method]["average"]) >= set(report.METRIC_KEYS)
    md = (out_dir / "results.md").read_text()
    assert f"| {method} |" in md and "VOC" in md and "Per task" in md
    with open(out_dir / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["method"] == method and rows[0]["scope"] == "average"
    for name in (f"rollouts_{method}.png", f"demos_{method}.png", "reliability.png"):
        blob = (out_dir / name).read_bytes()
        assert blob[:8] == b"\x89PNG\r\n\x1a\n" and len(blob) > 5000
    return data[method]


def _write_stores(tmp_path, demos, rollouts):
    demo_store, rollout_store = EpisodeStore(tmp_path / "demos"), EpisodeStore(tmp_path / "rollouts")
    demo_store.extend(demos, source="test")
    rollout_store.extend(rollouts, source="test")


def test_cli_writes_results_tables_and_plots(tmp_path, monkeypatch, capsys):
    demos, rollouts = _data()
    _write_stores(tmp_path, demos, rollouts)
    (tmp_path / "suites.json").write_text(json.dumps({"A": "easy", "B": "hard"}))
    monkeypatch.setattr(eval_cli, "load_model", lambda path: MeanProgressModel())
    (tmp_path / "model").mkdir()
    code = cli_main(["eval", "--model", str(tmp_path / "model"), "--demos", str(tmp_path / "demos"),
                     "--rollouts", str(tmp_path / "rollouts"), "--out", str(tmp_path / "out"),
                     "--every", "5", "--name", "progress", "--suites", str(tmp_path / "suites.json")])
    assert code == 0
    res = _check_outputs(tmp_path / "out", "progress")
    assert res["tasks"]["A"]["voc"] == pytest.approx(1.0)
    assert res["suites"]["hard"]["n_rollouts"] == 1
    assert "voc=1.000" in capsys.readouterr().out
    bad = cli_main(["eval", "--model", str(tmp_path / "model"), "--demos", str(tmp_path / "nope"),
                    "--rollouts", str(tmp_path / "rollouts"), "--out", str(tmp_path / "out2")])
    assert bad == 1


def test_real_reward_model_end_to_end(tmp_path):
    """Train the real RewardModel briefly on the synthetic random walk; evaluate through the CLI."""
    pytest.importorskip("evta.models.reward_model")
    synthetic = pytest.importorskip("evta.envs.synthetic")
    from evta.training.config import TrainConfig
    from evta.training.trainer import train

    torch.set_num_threads(1)
    episodes, _ = synthetic.make_dataset(60, seed=0)
    train_eps, held_out = episodes[:40], episodes[40:]
    model = train(train_eps, TrainConfig(method="td", epochs=2, batch_size=32, text_encoder="hash", d_model=32,
                                         n_layers=1, seed=0, progress_bar=False,
                                         obs_set="privileged"))  # the walk's state holds its clock
    demos = [ep for ep in held_out if ep.success]
    res = evaluate(model, demos, held_out, every=2)
    task = synthetic.TASK
    assert set(res["tasks"]) == {task}
    summary = res["tasks"][task]
    assert summary["n_rollouts"] == 20 and summary["n_demos"] == len(demos)
    for key in ("mse", "brier", "ece", "residual"):
        assert np.isfinite(summary[key]), key
    assert 0.0 <= summary["mse"] <= 1.0 and -1.0 <= summary["tau_a"] <= 1.0

    model.save_pretrained(tmp_path / "model")
    _write_stores(tmp_path, demos, held_out)
    code = cli_main(["eval", "--model", str(tmp_path / "model"), "--demos", str(tmp_path / "demos"),
                     "--rollouts", str(tmp_path / "rollouts"), "--out", str(tmp_path / "out"), "--every", "2"])
    assert code == 0
    from_cli = _check_outputs(tmp_path / "out", "model")
    assert from_cli["average"]["mse"] == pytest.approx(res["average"]["mse"], abs=1e-5)


def _fake_result(voc, mse, tau, task_voc):
    """A results dict in evaluate()'s format with chosen numbers (for the report helpers)."""
    tasks = {"A": {"voc": task_voc, "vroc": 0.5, "mse": mse, "tau_a": tau, "brier": 0.1, "ece": 0.05,
                   "residual": 0.0, "n_demos": 3, "n_rollouts": 4, "n_success": 2, "n_failure": 2, "suite": "easy"}}
    return {"average": {"voc": voc, "vroc": 0.5, "mse": mse, "tau_a": tau, "brier": 0.1, "ece": 0.05,
                        "residual": 0.0, "n_demos": 3},
            "tasks": tasks, "suites": {"easy": {**tasks["A"], "tasks": ["A"]}},
            "reliability": {"edges": [0, 0.5, 1], "count": [2, 2], "mean_pred": [0.25, 0.75],
                            "frac_pos": [0.0, 1.0]}}


def test_aggregate_seeds_mean_std_and_tables(tmp_path):
    seeds = [_fake_result(0.8, 0.04, 0.9, 0.8), _fake_result(0.6, 0.06, float("nan"), 0.6),
             _fake_result(0.7, 0.05, 0.95, float("nan"))]
    agg = report.aggregate_seeds(seeds)
    assert agg["n_seeds"] == 3
    assert agg["average"]["voc"] == pytest.approx(0.7)
    assert agg["std"]["average"]["voc"] == pytest.approx(0.1)  # sample std of 0.8, 0.6, 0.7
    assert agg["average"]["tau_a"] == pytest.approx(0.925)  # the NaN seed is skipped
    assert agg["tasks"]["A"]["voc"] == pytest.approx(0.7) and agg["tasks"]["A"]["suite"] == "easy"
    assert math.isnan(report.aggregate_seeds(seeds[:1])["std"]["average"]["voc"])
    assert agg["reliability"]["count"] == [6, 6] and agg["reliability"]["frac_pos"] == [0.0, 1.0]

    table = report.results_table_markdown({"td": agg, "mc": seeds[1]})
    assert "| td (3 seeds) | 0.70 ± 0.10 |" in table
    assert "| mc | 0.60 |" in table and "n/a" in table  # mc's tau_a is NaN
    assert "Per suite" in table and "| easy | td |" in table

    report.write_csv({"td": agg}, tmp_path / "r.csv")
    with open(tmp_path / "r.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["scope"], r["name"]) for r in rows] == [("average", "all"), ("suite", "easy"), ("task", "A")]
    assert float(rows[0]["voc_std"]) == pytest.approx(0.1) and rows[2]["suite"] == "easy"

    with pytest.raises(ValueError, match="no results"):
        report.aggregate_seeds([])


def test_method_comparison_and_json_round_trip(tmp_path):
    measured = {"td": _fake_result(0.9, 0.03, 0.97, 0.9), "mc": _fake_result(0.5, 0.13, 0.7, 0.5)}
    text = report.method_comparison_markdown(measured)
    assert "| td | **0.90** |" in text and "| mc | 0.50 |" in text
    assert "*eVTA₀ — paper" in text and "*0.44*" in text and "not directly comparable" in text
    custom = report.method_comparison_markdown(measured, paper_row={"label": "ref", "voc": 0.1}, note=None)
    assert "| *ref* | *0.10* | — |" in custom and "comparable" not in custom

    measured["mc"]["average"]["vroc"] = float("nan")
    path = report.write_json(tmp_path / "results.json", measured)
    assert "NaN" not in path.read_text()  # strict JSON: NaN becomes null
    back = report.load_results(path)
    assert back["mc"]["average"]["vroc"] is None
    assert "n/a" in report.results_table_markdown(back)
    (tmp_path / "bad.json").write_text("[1]")
    with pytest.raises(ValueError, match="expected"):
        report.load_results(tmp_path / "bad.json")


def test_terminal_predictions_and_mse_parts_are_reported(tmp_path):
    # terminal windows are frames 12..20 of a linear walk: p = final * 16/20
    rollouts = [_walk(1.0, name="s-hi"), _walk(0.5, name="s-lo"), _walk(0.3, success=False, name="f-lo"),
                _walk(0.9, success=False, name="f-hi")]
    res = evaluate(MeanProgressModel(), [], rollouts)
    rows = res["terminal"]["reach the goal"]
    assert [r["episode"] for r in rows] == ["s-hi", "s-lo", "f-lo", "f-hi"]
    assert [r["success"] for r in rows] == [True, True, False, False]
    assert [r["p"] for r in rows] == pytest.approx([0.8, 0.4, 0.24, 0.72])
    task = res["tasks"]["reach the goal"]
    assert task["mse_success_low"] == pytest.approx(0.6 ** 2 / 4)
    assert task["mse_failure_high"] == pytest.approx(0.72 ** 2 / 4)
    assert task["n_success_low"] == task["n_failure_high"] == 1
    parts = sum(task[k] for k in ("mse_success_high", "mse_success_low", "mse_failure_low", "mse_failure_high"))
    assert parts == pytest.approx(task["mse"])
    assert res["average"]["n_failure_high"] == 1
    written = report.write_all({"walk": res}, tmp_path)
    with open(written["terminal_csv"]) as fh:
        table = list(csv.DictReader(fh))
    assert [(r["episode"], r["success"]) for r in table][-1] == ("f-hi", "0")
    assert float(table[-1]["p_terminal"]) == pytest.approx(0.72)
    md = (tmp_path / "results.md").read_text()
    line = next(x for x in md.splitlines() if x.startswith("| walk |") and "ep.)" in x)
    assert f"{0.72 ** 2 / 4:.3f} (1 ep.)" in line


def test_distinct_layouts_are_counted_per_task_and_unknown_where_unreadable():
    """Episodes on a layout already scored do not add one (a deterministic demonstrator repeats itself on a
    repeated layout); the average sums the tasks' counts; a task whose episodes carry no layout says so."""
    demos, rollouts = _data()
    for ep, layout in zip(demos, (0, 1, 0, 5, 5)):
        ep.meta["layout"] = layout
    for ep, layout in zip(rollouts, (0, 0, 7)):
        ep.meta["layout"] = [layout, "goal"]  # as a store's JSON header gives a tuple back
    res = evaluate(MeanProgressModel(), demos, rollouts)
    tasks = res["tasks"]
    assert (tasks["A"]["n_demos"], tasks["A"]["n_demo_layouts"]) == (3, 2)
    assert (tasks["B"]["n_demos"], tasks["B"]["n_demo_layouts"]) == (1, 1)  # the failed demo is skipped
    assert (tasks["A"]["n_rollout_layouts"], tasks["B"]["n_rollout_layouts"]) == (1, 1)
    assert (res["average"]["n_demo_layouts"], res["average"]["n_rollout_layouts"]) == (3, 2)
    table = report.results_table_markdown({"m": res})
    assert "layouts (demos/rollouts)" in table and "| A | m |" in table and "| 3 | 1/1 | 2/1 |" in table
    del rollouts[2].meta["layout"]  # a 2-d state is not MetaWorld's: B's rollout layouts are unknown
    res = evaluate(MeanProgressModel(), demos, rollouts)
    assert res["tasks"]["B"]["n_rollout_layouts"] is None and res["tasks"]["A"]["n_rollout_layouts"] == 1
    assert res["average"]["n_rollout_layouts"] is None
    assert "| 1 | 1/0 | 1/n/a |" in report.results_table_markdown({"m": res})
