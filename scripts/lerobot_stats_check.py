"""meta/stats.json of an evta LeRobot export against lerobot 0.6.1's own ``aggregate_stats``.

lerobot pins a torch this project cannot sit beside, so its side runs in a separate environment::

    python3.12 -m venv /tmp/lerobot-venv
    /tmp/lerobot-venv/bin/pip install "numpy<2.3" pyarrow
    /tmp/lerobot-venv/bin/pip install --no-deps lerobot==0.6.1
    .venv/bin/python scripts/lerobot_stats_check.py --lerobot-python /tmp/lerobot-venv/bin/python

This exports uneven synthetic episodes (1 to 40 frames, two cameras, a state vector, actions) with evta,
then runs itself under ``--lerobot-python`` with ``--compare``: there it reads the export's per-episode
``stats/<feature>/<stat>`` columns as lerobot's ``delete_episodes`` does, aggregates them with lerobot's
``aggregate_stats`` and compares every statistic of every feature with evta's ``meta/stats.json``. It also
reports how far evta's per-episode quantiles (exact, linear interpolation) lie from lerobot's
``get_feature_stats`` (a 5000-bin histogram estimate) on the same frames: information, not a requirement.
Prints a table and writes JSON (``--json``). Exit status 1 when an aggregate differs by more than 1e-6.

Only ``lerobot/datasets/compute_stats.py`` is loaded, from the installed lerobot: its module-level imports
of ``lerobot.processor``, ``lerobot.utils.constants`` and ``.io_utils`` (torch, torchvision, datasets) serve
other functions of that file (relative-action stats, image loading) and are given empty stand-ins.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TOLERANCE = 1e-6


def load_lerobot_compute_stats():
    """lerobot's compute_stats module, without the package imports (torch) it needs only for other functions."""
    import importlib.util
    import types

    spec = importlib.util.find_spec("lerobot")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("lerobot is not installed in this environment (see this script's docstring)")
    package_dir = Path(next(iter(spec.submodule_search_locations)))
    for name in ("lerobot", "lerobot.datasets", "lerobot.utils"):
        module = types.ModuleType(name)
        module.__path__ = [str(package_dir / Path(*name.split(".")[1:]))]
        sys.modules[name] = module
    sys.modules["lerobot.processor"] = types.SimpleNamespace(RelativeActionsProcessorStep=None)
    sys.modules["lerobot.utils.constants"] = types.SimpleNamespace(ACTION="action", OBS_STATE="observation.state")
    sys.modules["lerobot.datasets.io_utils"] = types.SimpleNamespace(load_image_as_numpy=None)
    path = package_dir / "datasets" / "compute_stats.py"
    loader = importlib.util.spec_from_file_location("lerobot.datasets.compute_stats", path)
    module = importlib.util.module_from_spec(loader)
    loader.loader.exec_module(module)
    from importlib.metadata import version

    return module, version("lerobot")


def compare(root: Path) -> dict:
    """Run inside lerobot's environment: lerobot's aggregate of the export's episode stats vs its stats.json."""
    import pyarrow.parquet as pq

    compute_stats, lerobot_version = load_lerobot_compute_stats()
    info = json.loads((root / "meta" / "info.json").read_text())
    features = info["features"]
    rows = []
    for path in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        rows.extend(pq.read_table(path).to_pylist())
    per_episode = []
    for row in rows:
        stats: dict[str, dict[str, np.ndarray]] = {}
        for key, value in row.items():
            if key.startswith("stats/"):
                feature, stat = key[len("stats/"):].rsplit("/", 1)
                array = np.asarray(value, dtype=np.float64 if stat != "count" else np.int64)
                if features[feature]["dtype"] == "video" and stat != "count":
                    array = array.reshape(-1, 1, 1)
                stats.setdefault(feature, {})[stat] = array
        per_episode.append(stats)
    theirs = compute_stats.aggregate_stats(per_episode)
    ours = json.loads((root / "meta" / "stats.json").read_text())
    table = []
    for feature in sorted(ours):
        for stat in sorted(ours[feature]):
            diff = float(np.max(np.abs(np.asarray(ours[feature][stat], np.float64)
                                       - np.asarray(theirs[feature][stat], np.float64))))
            table.append({"feature": feature, "stat": stat, "max_abs_diff": diff})
    # Per-episode quantiles: evta's exact ones vs lerobot's histogram estimate on the same vector frames.
    data = pq.read_table(sorted((root / "data").glob("chunk-*/file-*.parquet"))[0]).to_pydict()
    episode_index = np.asarray(data["episode_index"])
    estimate_gap: dict[str, float] = {}
    for feature, ft in features.items():
        if ft["dtype"] != "float32" or feature not in data:
            continue
        values = np.asarray(data[feature], dtype=np.float32).reshape(len(episode_index), -1)
        gap = 0.0
        for row, stats in zip(rows, per_episode):
            frames = values[episode_index == row["episode_index"]]
            lerobot_stats = compute_stats.get_feature_stats(frames, axis=0, keepdims=frames.ndim == 1)
            for q in ("q01", "q10", "q50", "q90", "q99"):
                gap = max(gap, float(np.max(np.abs(stats[feature][q] - lerobot_stats[q]))))
        estimate_gap[feature] = gap
    return {"lerobot_version": lerobot_version, "episodes": len(rows),
            "lengths": [int(r["length"]) for r in rows], "aggregate": table,
            "per_episode_quantile_estimate_gap": estimate_gap}


def export(root: Path) -> None:
    """Uneven synthetic episodes written as a LeRobot dataset by evta."""
    from evta.data.episode import Episode
    from evta.data.io.lerobot_export import write_lerobot

    rng = np.random.default_rng(0)
    episodes = []
    for i, n in enumerate((40, 3, 17, 1, 29, 8)):
        images = rng.integers(0, 256, size=(n, 16, 16, 3), dtype=np.uint8)
        images[..., 0] //= 1 + i                       # per-episode colour shifts: uneven channel quantiles
        state = (rng.standard_normal((n, 4)) * (1 + i) + i).astype(np.float32)
        episodes.append(Episode(task="push the puck" if i % 2 else "open the drawer", success=i % 2 == 0,
                                observations={"corner": images, "wrist": images[:, ::-1].copy(), "state": state},
                                actions=rng.uniform(-1, 1, size=(n - 1, 4)).astype(np.float32),
                                name=f"episode{i}"))
    write_lerobot(episodes, root)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--lerobot-python", default="/tmp/lerobot-venv/bin/python",
                        help="python of the environment lerobot 0.6.1 is installed in")
    parser.add_argument("--json", default="lerobot_stats_check.json", help="where to write the results")
    parser.add_argument("--compare", metavar="ROOT", help=argparse.SUPPRESS)  # the lerobot-side half
    args = parser.parse_args()
    if args.compare:
        print(json.dumps(compare(Path(args.compare))))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "dataset"
        export(root)
        done = subprocess.run([args.lerobot_python, __file__, "--compare", str(root)], capture_output=True,
                              text=True)
        if done.returncode:
            sys.stderr.write(done.stderr)
            return done.returncode
        result = json.loads(done.stdout.strip().splitlines()[-1])
    worst = max(r["max_abs_diff"] for r in result["aggregate"])
    result["tolerance"], result["within_tolerance"] = TOLERANCE, worst <= TOLERANCE
    print(f"evta meta/stats.json vs lerobot {result['lerobot_version']} aggregate_stats, {result['episodes']} "
          f"episodes of {result['lengths']} frames")
    print(f"{'feature':32s} {'stat':6s} {'max |diff|':>11s}")
    for row in result["aggregate"]:
        print(f"{row['feature']:32s} {row['stat']:6s} {row['max_abs_diff']:11.2e}")
    print(f"worst {worst:.2e} (tolerance {TOLERANCE:g}): {'equal' if result['within_tolerance'] else 'DIFFERENT'}")
    for feature, gap in result["per_episode_quantile_estimate_gap"].items():
        print(f"per-episode quantiles of {feature}: evta's exact values lie within {gap:.2e} of lerobot's "
              "histogram estimate")
    Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["within_tolerance"] else 1


if __name__ == "__main__":
    sys.exit(main())
