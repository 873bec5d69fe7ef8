"""Tables (markdown, CSV, JSON) and plots (PNG) of reward-quality results.

A *results* dict is what :func:`evta.eval.evaluate.evaluate` returns::

    {"average": {voc, vroc, mse, tau_a, brier, ece, residual, ...},
     "tasks":   {task: {voc, ..., n_demos, n_rollouts, n_success, n_failure, n_demo_layouts,
                         n_rollout_layouts, suite}},
     "suites":  {suite: {voc, ..., "tasks": [...]}},
     "reliability": {edges, count, mean_pred, frac_pos},          # pooled over tasks
     "curves": {"rollouts": {task: {"success": [[p̂...]], "failure": [...]}},
                "demos": {task: [{"forward": [...], "reversed": [...]}]}},
     "terminal": {task: [{"episode", "success", "p"}]},              # every rollout's terminal p̂
     "config": {...}}

and *results_by_method* maps a method name to one of those. Multi-seed runs go through
:func:`aggregate_seeds`, which adds ``"std"`` (same shape as the means) and ``"n_seeds"``; the tables
then show ``mean ± std``. Missing values (NaN, or ``None`` after a JSON round trip) print as ``n/a``.

Plots use matplotlib's Agg canvas directly (no pyplot), so importing this module never changes the
backend of an interactive session.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from evta import results as results_io
from evta.eval.metrics import MSE_PARTS
from evta.results import jsonable

# (key, column header, better): the order of every table
METRICS: tuple[tuple[str, str, str], ...] = (
    ("voc", "VOC ↑", "high"),
    ("vroc", "VROC ↑", "high"),
    ("mse", "MSE ↓", "low"),
    ("tau_a", "τ_a ↑", "high"),
    ("brier", "Brier ↓", "low"),
    ("ece", "ECE ↓", "low"),
    ("residual", "residual →0", "zero"),
    # VOC / VROC on a second demonstrator's successes (evta demo --cross-demos): in a table only when measured
    ("voc_cross", "VOC, other demonstrator ↑", "high"),
    ("vroc_cross", "VROC, other demonstrator ↑", "high"),
)
CROSS_KEYS = ("voc_cross", "vroc_cross")
METRIC_KEYS = tuple(k for k, _, _ in METRICS if k not in CROSS_KEYS)
COUNT_KEYS = ("n_demos", "n_rollouts", "n_success", "n_failure", "n_demo_layouts", "n_rollout_layouts")

#: The paper's MetaWorld average for eVTA₀ (Qwen3-VL-4B; tables "VOC/VROC" and "MSE/τ_a").
PAPER_METAWORLD: dict[str, Any] = {
    "label": "eVTA₀ — paper (Qwen3-VL-4B, MetaWorld average)",
    "voc": 0.80, "vroc": 0.44, "mse": 0.04, "tau_a": 0.94,
}
PAPER_NOTE = ("The paper's row is quoted for orientation only: its tasks, backbone (Qwen3-VL-4B) and "
              "training data differ from the rows measured here, so the numbers are not directly comparable.")


# ---------------------------------------------------------------------------------------------- values
def _num(value: Any) -> float:
    if value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def format_value(value: Any, std: Any = None, digits: int = 2) -> str:
    """``0.81``, ``0.81 ± 0.02`` or ``n/a``."""
    v = _num(value)
    if math.isnan(v):
        return "n/a"
    text = f"{v:.{digits}f}"
    s = _num(std)
    if not math.isnan(s):
        text += f" ± {s:.{digits}f}"
    return text


def _digits(key: str, digits: int) -> int:
    return max(digits, 3) if key == "residual" else digits  # the residual lives near zero


def write_json(path: str | os.PathLike, results_by_method: Mapping[str, Any]) -> Path:
    """``results.json`` (method -> results) as strict JSON, written atomically."""
    return results_io.write_json(path, jsonable(results_by_method))


def load_results(path: str | os.PathLike) -> dict[str, Any]:
    """Read a ``results.json`` (method -> results)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such results file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or not all(isinstance(v, dict) and "average" in v for v in data.values()):
        raise ValueError(f"{path}: expected {{method: {{'average': ..., 'tasks': ...}}}}")
    return data


# ---------------------------------------------------------------------------------------------- seeds
def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    kept = [v for v in (_num(x) for x in values) if not math.isnan(v)]
    if not kept:
        return math.nan, math.nan
    mean = float(np.mean(kept))
    std = float(np.std(kept, ddof=1)) if len(kept) > 1 else math.nan
    return mean, std


def _aggregate_level(dicts: Sequence[Mapping[str, Any]]) -> tuple[dict[str, Any], dict[str, float]]:
    means: dict[str, Any] = {}
    stds: dict[str, float] = {}
    keys = dict.fromkeys(k for d in dicts for k in d)
    for key in keys:
        values = [d.get(key) for d in dicts]
        if all(v is None or isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in values):
            means[key], stds[key] = _mean_std(values)
        else:  # labels such as "suite" or task lists: keep the first seed's
            means[key] = next((v for v in values if v is not None), None)
    return means, stds


def _pool_reliability(curves: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    curves = [c for c in curves if c]
    if not curves:
        return None
    bins = len(curves[0]["count"])
    count = np.zeros(bins)
    sum_p = np.zeros(bins)
    sum_o = np.zeros(bins)
    for c in curves:
        n = np.asarray(c["count"], dtype=float)
        count += n
        sum_p += n * np.array([_num(v) if v is not None else 0.0 for v in c["mean_pred"]])
        sum_o += n * np.array([_num(v) if v is not None else 0.0 for v in c["frac_pos"]])
    return {"edges": list(curves[0]["edges"]), "count": count.astype(int).tolist(),
            "mean_pred": [float(p / n) if n else None for p, n in zip(sum_p, count)],
            "frac_pos": [float(o / n) if n else None for o, n in zip(sum_o, count)]}


def aggregate_seeds(list_of_results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean and sample std (ddof=1; NaN for one seed) of every metric over seeds, NaN-skipping.

    Returns a results dict (means) plus ``"std"`` with the same ``average/tasks/suites`` shape,
    ``"n_seeds"``, ``"per_seed"`` (each seed's average) and the pooled reliability curve. Curves for
    plots are the first seed's.
    """
    if not list_of_results:
        raise ValueError("aggregate_seeds: no results given")
    out: dict[str, Any] = {"n_seeds": len(list_of_results), "std": {}}
    out["average"], out["std"]["average"] = _aggregate_level([r.get("average", {}) for r in list_of_results])
    for level in ("tasks", "suites"):
        names = dict.fromkeys(n for r in list_of_results for n in r.get(level, {}))
        out[level], out["std"][level] = {}, {}
        for name in names:
            out[level][name], out["std"][level][name] = _aggregate_level(
                [r[level][name] for r in list_of_results if name in r.get(level, {})])
    out["per_seed"] = [dict(r.get("average", {})) for r in list_of_results]
    out["reliability"] = _pool_reliability([r.get("reliability") for r in list_of_results])
    if "curves" in list_of_results[0]:
        out["curves"] = list_of_results[0]["curves"]
    if "config" in list_of_results[0]:
        out["config"] = list_of_results[0]["config"]
    return out


# ---------------------------------------------------------------------------------------------- tables
def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _metric_cells(values: Mapping[str, Any], stds: Mapping[str, Any] | None, digits: int,
                  keys: Sequence[str]) -> list[str]:
    stds = stds or {}
    return [format_value(values.get(k), stds.get(k), _digits(k, digits)) for k in keys]


def _headers(keys: Sequence[str]) -> list[str]:
    names = {k: h for k, h, _ in METRICS}
    return [names.get(k, k) for k in keys]


def results_table_markdown(results_by_method: Mapping[str, Mapping[str, Any]], per_suite: bool = True,
                           per_task: bool = True, digits: int = 2,
                           metrics: Sequence[str] = METRIC_KEYS) -> str:
    """Markdown: the averages (one row per method), then per suite and per task (task × method rows)."""
    lines = ["| method | " + " | ".join(_headers(metrics)) + " |",
             "|---|" + "---:|" * len(metrics)]
    for method, res in results_by_method.items():
        label = method + (f" ({res['n_seeds']} seeds)" if res.get("n_seeds", 1) > 1 else "")
        lines.append(_row([label, *_metric_cells(res.get("average", {}), res.get("std", {}).get("average"),
                                                  digits, metrics)]))
    sections = [("suites", "suite", per_suite), ("tasks", "task", per_task)]
    for level, title, wanted in sections:
        names = dict.fromkeys(n for res in results_by_method.values() for n in res.get(level, {}))
        if not wanted or not names:
            continue
        extra = ["demos", "rollouts (succ/fail)", "layouts (demos/rollouts)"] if level == "tasks" else []
        lines += ["", f"Per {title}:", "",
                  f"| {title} | method | " + " | ".join(_headers(metrics) + extra) + " |",
                  "|---|---|" + "---:|" * (len(metrics) + len(extra))]
        for name in names:
            for method, res in results_by_method.items():
                if name not in res.get(level, {}):
                    continue
                values = res[level][name]
                cells = [str(name), method, *_metric_cells(
                    values, res.get("std", {}).get(level, {}).get(name), digits, metrics)]
                if level == "tasks":
                    cells += [format_value(values.get("n_demos"), digits=0),
                              f"{format_value(values.get('n_success'), digits=0)}/"
                              f"{format_value(values.get('n_failure'), digits=0)}",
                              f"{format_value(values.get('n_demo_layouts'), digits=0)}/"
                              f"{format_value(values.get('n_rollout_layouts'), digits=0)}"]
                lines.append(_row(cells))
    return "\n".join(lines) + "\n"


def method_comparison_markdown(results_by_method: Mapping[str, Mapping[str, Any]],
                               paper_row: Mapping[str, Any] | None = PAPER_METAWORLD,
                               note: str | None = PAPER_NOTE, digits: int = 2,
                               metrics: Sequence[str] = ("voc", "vroc", "mse", "tau_a", "brier", "ece")) -> str:
    """Average of each measured method beside a reference row (the paper's, by default), best in bold.

    The bold marks the best *measured* value per column; the reference row never takes it.
    """
    better = {k: b for k, _, b in METRICS}
    best: dict[str, float] = {}
    for key in metrics:
        values = [_num(r.get("average", {}).get(key)) for r in results_by_method.values()]
        values = [v for v in values if not math.isnan(v)]
        if values and key in better:
            pick = {"high": max, "low": min, "zero": lambda vs: min(vs, key=abs)}[better[key]]
            best[key] = pick(values)
    lines = ["| method | " + " | ".join(_headers(metrics)) + " |", "|---|" + "---:|" * len(metrics)]
    for method, res in results_by_method.items():
        avg = res.get("average", {})
        cells = _metric_cells(avg, res.get("std", {}).get("average"), digits, metrics)
        for i, key in enumerate(metrics):
            if key in best and _num(avg.get(key)) == best[key]:
                cells[i] = f"**{cells[i]}**"
        label = method + (f" ({res['n_seeds']} seeds)" if res.get("n_seeds", 1) > 1 else "")
        lines.append(_row([label, *cells]))
    if paper_row is not None:
        label = str(paper_row.get("label", "reference"))
        lines.append(_row([f"*{label}*", *[f"*{c}*" if c != "n/a" else "—" for c in
                                            _metric_cells(paper_row, None, digits, metrics)]]))
    text = "\n".join(lines) + "\n"
    if note and paper_row is not None:
        text += f"\n{note}\n"
    return text


_PART_COUNT = {key: count_key for key, count_key, *_ in MSE_PARTS}


def _part_cell(avg: Mapping[str, Any], key: str, digits: int) -> str:
    count = avg.get(_PART_COUNT[key])
    return f"{format_value(avg.get(key), digits=digits)} ({format_value(count, digits=0)} ep.)"


def terminal_breakdown_markdown(results_by_method: Mapping[str, Mapping[str, Any]], digits: int = 3) -> str:
    """Where each method's average terminal MSE comes from (:func:`evta.eval.metrics.terminal_mse_parts`):
    wrong-side calls (a success below 0.5, a failure at or above it) against the shortfall of right-side
    calls from the exact 0 or 1. The parts are macro averages over tasks, so they add up to the MSE."""
    lines = ["| method | MSE | successes called failures | failures called successes | "
             "right calls short of 0/1 |", "|---|---:|---:|---:|---:|"]
    for method, res in results_by_method.items():
        avg = res.get("average", {})
        if any(avg.get(k) is None for k in ("mse_success_low", "mse_failure_high")):
            continue  # results written before the split existed
        label = method + (f" ({res['n_seeds']} seeds)" if res.get("n_seeds", 1) > 1 else "")
        right = _num(avg.get("mse_success_high")) + _num(avg.get("mse_failure_low"))
        lines.append(_row([label, format_value(avg.get("mse"), digits=digits),
                           _part_cell(avg, "mse_success_low", digits), _part_cell(avg, "mse_failure_high", digits),
                           format_value(right, digits=digits)]))
    if len(lines) == 2:
        return ""
    return ("\n".join(lines) + "\n\nEach part is that group's squared terminal errors over all rollouts "
            "(macro-averaged over tasks, so the parts add up to the MSE); episode counts are totals over tasks"
            " (per seed, averaged over seeds).\n")


def write_terminal_csv(results_by_method: Mapping[str, Mapping[str, Any]],
                       path: str | os.PathLike) -> Path | None:
    """One row per (method, task, held-out rollout): its outcome and terminal ``p̂``."""
    rows = [(m, t, r) for m, res in results_by_method.items() for t, rs in res.get("terminal", {}).items()
            for r in rs]
    if not rows:
        return None
    path = Path(path)
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["method", "task", "episode", "success", "p_terminal"])
        for m, t, r in rows:
            writer.writerow([m, t, r.get("episode") or "", int(bool(r["success"])), f"{float(r['p']):.6g}"])
    return path


def write_csv(results_by_method: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Long-form CSV: one row per (method, scope in average/suite/task, name) with every metric and count,
    and ``<metric>_std`` columns for multi-seed results. Missing values are empty cells."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = ["method", "scope", "name", *METRIC_KEYS, *(f"{k}_std" for k in METRIC_KEYS), *COUNT_KEYS, "suite"]
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for method, res in results_by_method.items():
            std = res.get("std", {})
            scopes = [("average", "all", res.get("average", {}), std.get("average", {}))]
            scopes += [("suite", n, v, std.get("suites", {}).get(n, {})) for n, v in res.get("suites", {}).items()]
            scopes += [("task", n, v, std.get("tasks", {}).get(n, {})) for n, v in res.get("tasks", {}).items()]
            for scope, name, values, stds in scopes:
                row: dict[str, Any] = {"method": method, "scope": scope, "name": name,
                                       "suite": values.get("suite") or ""}
                for key in (*METRIC_KEYS, *COUNT_KEYS):
                    v = _num(values.get(key))
                    row[key] = "" if math.isnan(v) else (int(v) if key in COUNT_KEYS else f"{v:.6g}")
                for key in METRIC_KEYS:
                    v = _num(stds.get(key))
                    row[f"{key}_std"] = "" if math.isnan(v) else f"{v:.6g}"
                writer.writerow(row)
    return path


# ---------------------------------------------------------------------------------------------- plots
SUCCESS_COLOR = "#1a9850"
FAILURE_COLOR = "#d73027"
FORWARD_COLOR = "#2166ac"
REVERSED_COLOR = "#e08214"


def _figure(n_panels: int, panel_size: tuple[float, float] = (3.6, 2.7), max_cols: int = 4):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = max(1, min(max_cols, n_panels))
    rows = max(1, math.ceil(n_panels / cols))
    # a floor on the width keeps the title readable above a single panel
    fig = Figure(figsize=(max(6.0, panel_size[0] * cols), panel_size[1] * rows + 0.6), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax in axes.flat[n_panels:]:
        ax.set_visible(False)
    return fig, list(axes.flat[:n_panels])


def _save(fig, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


def _short(name: str, limit: int = 38) -> str:
    return name if len(name) <= limit else name[: limit - 1] + "…"


def _empty_plot(path: str | os.PathLike, title: str, message: str) -> Path:
    fig, (ax,) = _figure(1, (5.0, 2.5))
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes)
    ax.set_axis_off()
    fig.suptitle(title)
    return _save(fig, path)


def _style_probability_panel(ax, task: str, xlabel: str) -> None:
    """One task's panel of p̂ curves: the [0, 1] range, the task as title, small labels."""
    ax.set_ylim(-0.03, 1.03)
    ax.set_title(_short(task), fontsize=9)
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel("p̂", fontsize=8)
    ax.grid(alpha=0.3)
    ax.tick_params(labelsize=7)


def plot_rollout_curves(results: Mapping[str, Any], path: str | os.PathLike, method: str = "") -> Path:
    """p̂ over time on successful (green) vs failed (red) held-out rollouts, one panel per task."""
    curves = results.get("curves", {}).get("rollouts", {})
    title = f"{method}: p̂ on held-out rollouts" if method else "p̂ on held-out rollouts"
    if not curves:
        return _empty_plot(path, title, "no rollouts evaluated")
    fig, axes = _figure(len(curves))
    for ax, (task, groups) in zip(axes, curves.items()):
        for kind, color in (("success", SUCCESS_COLOR), ("failure", FAILURE_COLOR)):
            for i, curve in enumerate(groups.get(kind, [])):
                y = np.asarray([_num(v) for v in curve])
                ax.plot(np.arange(len(y)), y, color=color, alpha=0.8, lw=1.3,
                        label=("succeeded" if kind == "success" else "failed") if i == 0 else None)
        _style_probability_panel(ax, task, "stored frame")
    handles, labels = axes[0].get_legend_handles_labels()
    for ax in axes[1:]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h)
                labels.append(lab)
    if handles:  # inside the first panel: a figure legend would sit on the title
        axes[0].legend(handles, labels, loc="best", fontsize=7, framealpha=0.8)
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def plot_demo_curves(results: Mapping[str, Any], path: str | os.PathLike, method: str = "") -> Path:
    """Forward vs reversed p̂ on expert demonstrations (presentation order), one panel per task.

    A good model rises on the forward presentation (VOC) and falls on the reversed one (VROC).
    """
    curves = results.get("curves", {}).get("demos", {})
    title = (f"{method}: " if method else "") + "p̂ on demonstrations, forward vs reversed"
    if not curves:
        return _empty_plot(path, title, "no demonstrations evaluated")
    fig, axes = _figure(len(curves))
    for ax, (task, demos) in zip(axes, curves.items()):
        for i, demo in enumerate(demos):
            for kind, color, label in (("forward", FORWARD_COLOR, "forward"),
                                       ("reversed", REVERSED_COLOR, "reversed")):
                y = np.asarray([_num(v) for v in demo.get(kind, [])])
                if len(y):
                    ax.plot(np.arange(len(y)), y, color=color, alpha=0.8, lw=1.3, marker=".", ms=3,
                            label=label if i == 0 else None)
        _style_probability_panel(ax, task, "anchor (presentation order)")
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        axes[0].legend(handles, labels, loc="best", fontsize=7, framealpha=0.8)
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def plot_reliability(results_by_method: Mapping[str, Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Reliability diagram: observed success rate vs mean p̂ per bin, one line per method, with the
    share of predictions per bin underneath."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2, 6.0), dpi=110)
    FigureCanvasAgg(fig)
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    top.plot([0, 1], [0, 1], color="grey", ls="--", lw=1, label="calibrated")
    methods = [(m, r.get("reliability")) for m, r in results_by_method.items() if r.get("reliability")]
    width = 1.0 / max(1, len(methods))
    for j, (method, curve) in enumerate(methods):
        edges = np.asarray(curve["edges"], dtype=float)
        mean_pred = np.array([_num(v) for v in curve["mean_pred"]])
        frac = np.array([_num(v) for v in curve["frac_pos"]])
        ok = ~np.isnan(mean_pred) & ~np.isnan(frac)
        counts = np.asarray(curve["count"], dtype=float)
        # ECE of the pooled anchors drawn here (the tables' ECE is the mean over tasks)
        ece = float(np.nansum(counts[ok] * np.abs(mean_pred[ok] - frac[ok])) / counts.sum()) if counts.sum() else math.nan
        label = method + ("" if math.isnan(ece) else f" (pooled ECE {ece:.3f})")
        line = top.plot(mean_pred[ok], frac[ok], marker="o", lw=1.5, label=label)[0]
        share = counts / counts.sum() if counts.sum() else counts
        bin_width = edges[1:] - edges[:-1]
        bottom.bar(edges[:-1] + bin_width * width * j, share, width=bin_width * width, align="edge",
                   color=line.get_color(), alpha=0.8)
    top.set_xlim(0, 1)
    top.set_ylim(0, 1)
    top.set_ylabel("observed success rate")
    top.set_title("reliability of p̂ at every anchor (held-out rollouts)", fontsize=10)
    top.grid(alpha=0.3)
    top.legend(fontsize=8, loc="upper left")
    bottom.set_xlabel("predicted success probability p̂")
    bottom.set_ylabel("share")
    bottom.grid(alpha=0.3)
    if not methods:
        top.text(0.5, 0.5, "no rollouts evaluated", ha="center", va="center")
    return _save(fig, path)


def write_plots(results_by_method: Mapping[str, Mapping[str, Any]], out_dir: str | os.PathLike) -> list[Path]:
    """``rollouts_<method>.png`` and ``demos_<method>.png`` per method and one ``reliability.png``."""
    out_dir = Path(out_dir)
    paths = []
    for method, res in results_by_method.items():
        safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in method) or "method"
        paths.append(plot_rollout_curves(res, out_dir / f"rollouts_{safe}.png", method))
        paths.append(plot_demo_curves(res, out_dir / f"demos_{safe}.png", method))
    paths.append(plot_reliability(results_by_method, out_dir / "reliability.png"))
    return paths


def write_all(results_by_method: Mapping[str, Mapping[str, Any]], out_dir: str | os.PathLike) -> dict[str, Any]:
    """``results.json``, ``results.md``, ``results.csv``, ``terminal.csv`` (every held-out rollout's terminal
    ``p̂``) and the PNG plots in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {"json": write_json(out_dir / "results.json", results_by_method)}
    md = out_dir / "results.md"
    breakdown = terminal_breakdown_markdown(results_by_method)
    md.write_text("# Reward quality\n\n" + results_table_markdown(results_by_method)
                  + (f"\n## Where the terminal MSE comes from\n\n{breakdown}" if breakdown else ""))
    written["markdown"] = md
    written["csv"] = write_csv(results_by_method, out_dir / "results.csv")
    written["terminal_csv"] = write_terminal_csv(results_by_method, out_dir / "terminal.csv")
    written["plots"] = write_plots(results_by_method, out_dir)
    return written
