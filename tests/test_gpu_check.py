"""bench/gpu_check.py on CPU with the tiny Qwen3-VL and the smallest settings: every row is measured and finite,
and ``--max-seconds`` stops cleanly with the rows it skipped named."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

pytest.importorskip("transformers")
pytest.importorskip("peft")
torch = pytest.importorskip("torch")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import gpu_check  # noqa: E402
from evta.results import read_result  # noqa: E402

pytestmark = pytest.mark.vlm
SMALLEST = ["--tiny", "--device", "cpu", "--busy-ok", "--image-size", "32", "--batch", "2", "--warmup", "0",
            "--steps", "1", "--memory-batches", "1", "2", "--memory-steps", "1", "--score-frames", "4",
            "--episode-frames", "9", "--threads", "1"]
STEP_PARTS = [f"{p}_s" for p in gpu_check.PARTS]


def finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def run(tmp_path: Path, *extra: str) -> dict:
    out = tmp_path / "gpu_check.json"
    assert gpu_check.main([*SMALLEST, *extra, "--out", str(out)]) == 0
    result = read_result(out)  # in the one result schema: the table's rows, the rest in the summary
    rows = result["rows"]
    return {**result["summary"], "load_at_start": result["machine"]["load_average_at_start"],
            "timing": [r for r in rows if r["row"] in (gpu_check.EVTA, gpu_check.REFERENCE)],
            "ratio": next(r for r in rows if r["row"] == gpu_check.RATIO),
            "scoring": next(r for r in rows if r["row"] == gpu_check.SCORING),
            "memory": [r for r in rows if r["row"] == gpu_check.MEMORY]}


def test_every_row_is_measured_on_cpu(tmp_path):
    result = run(tmp_path)
    assert result["skipped"] == [] and result["device"] == "cpu" and result["shape"] == "tiny Qwen3-VL"
    evta, reference = result["timing"]
    assert (evta["row"], reference["row"]) == (gpu_check.EVTA, gpu_check.REFERENCE)
    for row in (evta, reference):
        assert row["batch"] == 2 and row["steps"] == 1 and row["peak_memory_mb"] == "n/a"
        assert all(finite(row[k]) and row[k] >= 0 for k in [*STEP_PARTS, "total_s", "windows_per_s"]), row
        assert row["total_s"] == pytest.approx(sum(row[k] for k in STEP_PARTS))
        assert row["forward_s"] > 0 and row["backward_s"] > 0 and row["preprocess_s"] > 0
    assert evta["target_s"] > 0 and reference["target_s"] == 0.0  # the plain fine-tune has no target pass
    ratio = result["ratio"]
    assert finite(ratio["total_s"]) and ratio["total_s"] == pytest.approx(evta["total_s"] / reference["total_s"])
    assert all(finite(ratio[k]) for k in STEP_PARTS if k != "target_s") and "target_s" not in ratio
    # the FLOP-count ceiling: evta's step does the HF step's work on the same windows plus a no-grad target pass
    assert evta["flops"] > reference["flops"] > 0 and ratio["flops"] == pytest.approx(evta["flops"] / reference["flops"])
    assert result["throughput_ceiling"] == pytest.approx(1 / ratio["flops"]) and result["throughput_ceiling"] < 1
    assert result["efficiency_vs_ceiling"] == pytest.approx(ratio["flops"] / ratio["total_s"])
    scoring = result["scoring"]
    assert scoring["windows"] == 4 and finite(scoring["windows_per_s"]) and scoring["windows_per_s"] > 0
    memory = result["memory"]
    assert [(r["batch"], r["gradient_checkpointing"]) for r in memory] == [(1, False), (2, False), (1, True),
                                                                           (2, True)]
    for row in memory:
        assert "status" not in row and row["peak_memory_mb"] == "n/a", row
        assert finite(row["estimate_mb"]) and row["estimate_mb"] > 0 and "estimate_over_measured" not in row
        assert finite(row["total_s"]) and finite(row["windows_per_s"]) and row["windows_per_s"] > 0
    by = {(r["batch"], r["gradient_checkpointing"]): r["estimate_mb"] for r in memory}
    assert by[(2, False)] > by[(1, False)] > by[(1, True)]  # activations grow with the batch; checkpointing cuts them
    assert result["parameters"] > result["trainable_parameters"] > 0 and finite(result["load_at_start"])


def test_max_seconds_skips_what_does_not_fit_and_still_writes(tmp_path, capsys):
    result = run(tmp_path, "--max-seconds", "0")
    names = ["evta TD step batch 2", "HF LoRA step batch 2", "evta / HF LoRA", "scoring",
             "memory batch 1", "memory batch 2", "memory batch 1", "memory batch 2"]
    assert result["skipped"] == names
    assert all(r["status"] == gpu_check.SKIPPED for r in [*result["timing"], *result["memory"]])
    out = capsys.readouterr().out
    assert "skipped to stay within --max-seconds 0" in out and "wrote" in out


def test_nested_parts_are_taken_out_of_the_outer_part(monkeypatch):
    clock = iter([0.0, 1.0, 3.0, 10.0])  # outer starts, inner starts, inner ends, outer ends
    monkeypatch.setattr(gpu_check.time, "perf_counter", lambda: next(clock))
    timer = gpu_check.PartTimer(sync=lambda: None)
    with timer.part("forward"), timer.part("target"):
        pass
    assert timer.totals == {"forward": 8.0, "target": 2.0}


def test_a_step_out_of_device_memory_is_reported_not_raised():
    def step():
        raise torch.OutOfMemoryError("CUDA out of memory")

    timer = gpu_check.PartTimer(sync=lambda: None)
    assert gpu_check.run_steps(step, timer, warmup=0, steps=2, deadline=gpu_check.Deadline(60)) is None


def test_release_prompt_style_runs(tmp_path):
    result = run(tmp_path, "--prompt-style", "release", "--no-flops", "--memory-batches", "1")
    assert result["prompt_style"] == "release" and result["skipped"] == []
    evta, reference = result["timing"]
    assert finite(evta["total_s"]) and finite(reference["total_s"]) and finite(result["memory"][0]["estimate_mb"])
