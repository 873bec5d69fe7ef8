"""What every benchmark and experiment script shares: its options from a typed config, its result file (the
schema, the writer, the table printer) and the machine it ran on.

A result is a JSON object::

    {"schema": "evta-result/1",
     "kind": "benchmark" | "experiment",
     "name": "bench_scoring",                  # the script's name
     "machine": {"cpu_count", "threads", "processor", "python", "torch", "cpu_capability",
                 "load_average_at_start", "load_average_at_end"},
     "config": {...},                          # the settings it ran with
     "columns": [{"key": "window", "header": "w"}, ...],   # the table's columns, in order
     "rows": [{...}, ...],                     # one object per table row
     "summary": {...},                         # the figures derived from the rows
     "goal": "..." | null, "goal_met": true | false | null,
     "headline": "..."}                        # one line: what it measured

``run_all`` and the tests read any result through :func:`read_result`; nothing else knows a script's field
names. A timing is only as good as the machine was idle: the load average at the start and at the end is in
``machine`` and printed beside every table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any


def config_parser(cls: type, doc: str | None, full_doc: bool = False) -> argparse.ArgumentParser:
    """The command line of a script whose options are the dataclass ``cls`` (fields made with
    :func:`evta.config.opt`), by the machinery of the ``evta`` commands; the first line of ``doc`` is the
    ``--help`` description (``full_doc``: the rest of it follows the options, as written)."""
    from evta.config import add_dataclass_arguments

    doc = doc or ""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0], epilog=doc if full_doc else None,
                                     formatter_class=argparse.RawDescriptionHelpFormatter if full_doc
                                     else argparse.HelpFormatter)
    add_dataclass_arguments(parser, cls)
    return parser


def parse_config(cls: type, doc: str | None, argv: Sequence[str] | None = None, full_doc: bool = False) -> Any:
    """A script's options: ``cls`` parsed from ``argv`` (default: the command line) by :func:`config_parser`."""
    from evta.config import dataclass_from_args

    return dataclass_from_args(cls, config_parser(cls, doc, full_doc).parse_args(argv))


SCHEMA = "evta-result/1"
KINDS = ("benchmark", "experiment")
FIELDS: dict[str, type | tuple[type, ...]] = {
    "schema": str, "kind": str, "name": str, "machine": dict, "config": dict, "columns": list, "rows": list,
    "summary": dict, "goal": (str, type(None)), "goal_met": (bool, type(None)), "headline": str}


def load_average() -> float:
    """The 1-minute load average."""
    return round(os.getloadavg()[0], 2)


def machine(load_at_start: float | None = None, threads: int | None = None) -> dict[str, Any]:
    """What a figure was measured on: cores, processor, library versions, threads and the load it started at
    (now, unless given)."""
    info: dict[str, Any] = {"cpu_count": os.cpu_count(), "threads": threads, "processor": _cpu_name(),
                            "python": platform.python_version()}
    try:
        import torch

        info.update(torch=torch.__version__, cpu_capability=torch.backends.cpu.get_cpu_capability())
        if threads is None:
            info["threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    info["load_average_at_start"] = load_average() if load_at_start is None else load_at_start
    return info


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def write_json(path: str | os.PathLike, obj: Any, indent: int = 1, sort_keys: bool = False,
               default: Any = float) -> Path:
    """Write ``obj`` as indented JSON with a final newline to ``path`` (its folder made), atomically: a crash
    leaves the old file or the new one. ``default`` converts what JSON has no type for (NumPy scalars: float)."""
    from evta.data.store import write_atomic

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, (json.dumps(obj, indent=indent, sort_keys=sort_keys, default=default) + "\n").encode())
    return path


@dataclasses.dataclass(frozen=True)
class Column:
    """One column of a result table: the row key, its header and how a value is printed."""

    key: str
    header: str = ""
    """printed above the column (default: the key)"""
    spec: str = ""
    """the format spec of a value (``".2f"``); a value it cannot format is printed with ``str``"""
    suffix: str = ""
    """printed after each value (``"x"`` for a ratio)"""

    @property
    def title(self) -> str:
        return self.header or self.key

    def cell(self, value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, int) and not isinstance(value, bool) and self.spec[-1:] in ("f", "e", "g", "%"):
            return str(value) + self.suffix  # a count keeps no decimals
        try:
            return fmt(value, self.spec) + self.suffix
        except (TypeError, ValueError):
            return str(value)


def fmt(value: Any, spec: str = ".1f", missing: str = "-") -> str:
    """A table cell: ``value`` in ``spec``, or ``missing`` where there is no value."""
    return missing if value is None else format(value, spec)


def columns_of(rows: Sequence[Mapping[str, Any]]) -> list[Column]:
    """A column per key of ``rows``, in the order they first appear."""
    keys = dict.fromkeys(k for row in rows for k in row)
    return [Column(k) for k in keys]


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column] | None = None,
                 markdown: bool = False) -> str:
    """``rows`` as a right-aligned text table, one line per row under a header line (``markdown``: a
    markdown table, to paste into the docs)."""
    columns = list(columns) if columns is not None else columns_of(rows)
    cells = [[c.cell(row.get(c.key)) for c in columns] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(c.title for c in columns) + " |", "|" + "---|" * len(columns)]
        return "\n".join(lines + ["| " + " | ".join(line) + " |" for line in cells])
    widths = [max([len(c.title), *(len(line[i]) for line in cells)]) for i, c in enumerate(columns)]
    lines = [" ".join(c.title.rjust(w) for c, w in zip(columns, widths))]
    lines += [" ".join(cell.rjust(w) for cell, w in zip(line, widths)) for line in cells]
    return "\n".join(lines)


def print_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[Column] | None = None,
                title: str | None = None, markdown: bool = False) -> None:
    """Print :func:`format_table` (after ``title``, when given)."""
    if title:
        print(f"\n{title}")
    print(format_table(rows, columns, markdown), flush=True)


def jsonable(value: Any) -> Any:
    """``value`` as strict JSON types: dataclasses, mappings, sequences, sets and NumPy arrays and scalars made
    Python values, NaN and infinities ``None``, paths their string, anything else its ``str`` (a torch dtype,
    a device: their names)."""
    import math

    import numpy as np

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        number = float(value)
        return number if math.isfinite(number) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if value is None or isinstance(value, str):
        return value
    return str(value)


def make_result(name: str, *, kind: str = "benchmark", config: Any = None,
                rows: Iterable[Mapping[str, Any]] = (), columns: Sequence[Column] | None = None,
                summary: Mapping[str, Any] | None = None, goal: str | None = None, goal_met: bool | None = None,
                headline: str = "", machine_info: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A result object in the schema above; ``config`` may be a dataclass, a namespace's ``vars`` or a dict.
    The load average at the end is taken now."""
    rows = [dict(r) for r in rows]
    columns = list(columns) if columns is not None else columns_of(rows)
    info = dict(machine_info) if machine_info is not None else machine()
    info["load_average_at_end"] = load_average()
    result = {"schema": SCHEMA, "kind": kind, "name": name, "machine": info, "config": jsonable(config or {}),
              "columns": [{"key": c.key, "header": c.title} for c in columns], "rows": rows,
              "summary": dict(summary or {}), "goal": goal, "goal_met": None if goal_met is None else bool(goal_met),
              "headline": headline}
    problems = validate(result)
    if problems:
        raise ValueError(f"{name}: not a valid result: " + "; ".join(problems))
    return result


def write_result(path: str | os.PathLike, name: str, **parts: Any) -> Path:
    """Write :func:`make_result` ``(name, **parts)`` to ``path``; prints where, with the load at the start and
    at the end beside it."""
    result = make_result(name, **parts)
    written = write_json(path, result)
    info = result["machine"]
    print(f"{name}: load average {info['load_average_at_start']} at the start, {info['load_average_at_end']} at "
          f"the end; wrote {written}", flush=True)
    return written


def validate(result: Any) -> list[str]:
    """What is wrong with ``result`` as a result object (empty when nothing is)."""
    if not isinstance(result, dict):
        return [f"a result is a JSON object, not {type(result).__name__}"]
    problems = [f"missing {key!r}" for key in FIELDS if key not in result]
    problems += [f"{key!r} is {type(result[key]).__name__}" for key, kind in FIELDS.items()
                 if key in result and not isinstance(result[key], kind)]
    if problems:
        return problems
    if result["schema"] != SCHEMA:
        problems.append(f"schema {result['schema']!r}, expected {SCHEMA!r}")
    if result["kind"] not in KINDS:
        problems.append(f"kind {result['kind']!r} is not one of {', '.join(KINDS)}")
    if not all(isinstance(row, dict) for row in result["rows"]):
        problems.append("every row is an object")
    keys = [c.get("key") if isinstance(c, dict) else None for c in result["columns"]]
    if not all(isinstance(k, str) for k in keys):
        problems.append("every column is an object with a 'key'")
    for key in ("load_average_at_start", "load_average_at_end"):
        if key not in result["machine"]:
            problems.append(f"machine has no {key!r}")
    return problems


def read_result(path: str | os.PathLike) -> dict[str, Any]:
    """A result file, refused with what is wrong when it is not in the schema."""
    result = json.loads(Path(path).read_text())
    problems = validate(result)
    if problems:
        raise ValueError(f"{path}: not a result file ({SCHEMA}): " + "; ".join(problems))
    return result
