"""The Qwen3-VL memory estimate against a measurement, on CPU (no timing: safe on a busy machine).

    .venv/bin/python bench/bench_vlm_memory.py [--sizes tiny small] [--windows 4]

For each size (the tiny test model and a small one, random weights, built locally) and activation
checkpointing off and on: the activation bytes per token that :func:`evta.models.memory.activation_bytes_per_token`
estimates against those that ``torch.autograd.graph.saved_tensors_hooks`` records in one online pass over
``--windows`` full windows (every tensor saved for backward, each storage once, parameters excluded), and
the exact weight / LoRA / AdamW bytes. The goal is a ratio within 0.75-1.25. Prints a table, writes
bench/out/bench_vlm_memory.json.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from _common import out_option  # noqa: E402
from evta.config import opt
from evta.results import Column, machine, parse_config, print_table, write_result  # noqa: E402


@dataclasses.dataclass
class VlmMemoryConfig:
    """The options of ``bench_vlm_memory.py``."""

    sizes: list[str] = opt(["tiny", "small"], "model sizes measured", nargs="+", choices=["tiny", "small"])
    windows: int = opt(4, "full windows in the measured online pass")
    out: str = out_option("bench_vlm_memory")


def main() -> None:
    args = parse_config(VlmMemoryConfig, __doc__)

    import torch

    from evta.models.memory import SMALL_TEXT, SMALL_VISION, compare_activations, estimate_memory
    from evta.models.qwen3vl import Qwen3VLRewardConfig, Qwen3VLRewardModel
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    torch.set_num_threads(2)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            kw = {} if size == "tiny" else {"text": SMALL_TEXT, "vision": SMALL_VISION}
            base = build_tiny_qwen3vl(Path(tmp) / size, **kw)
            for checkpointing in (False, True):
                torch.manual_seed(0)
                model = Qwen3VLRewardModel(Qwen3VLRewardConfig(
                    base_model=str(base), local_files_only=True, cameras=("corner", "gripperPOV"),
                    image_size=(64, 64), gradient_checkpointing=checkpointing))
                est = estimate_memory(model, task="open the drawer")
                cmp = compare_activations(model, windows=args.windows)
                rows.append({"size": size, **cmp, "weights_bytes": est.weights, "trainable_bytes": est.trainable,
                             "optimizer_bytes": est.optimizer, "within_25_percent": 0.75 <= cmp["ratio"] <= 1.25})
    columns = [Column("size"), Column("checkpointing", "ckpt"), Column("tokens"),
               Column("measured_per_token", "measured B/tok", ".0f"), Column("estimated_per_token", "estimated B/tok", ".0f"),
               Column("ratio", "ratio", ".2f"), Column("weights_bytes", "weights B"), Column("trainable_bytes", "LoRA B"),
               Column("optimizer_bytes", "AdamW B")]
    print_table(rows, columns)
    met = all(r["within_25_percent"] for r in rows)
    write_result(args.out, "bench_vlm_memory", config=vars(args), rows=rows, columns=columns,
                 goal="estimated / measured activation bytes per token within 0.75-1.25", goal_met=met,
                 headline="ratios " + ", ".join(f"{r['ratio']:.2f}" for r in rows), machine_info=machine(threads=2))

if __name__ == "__main__":
    main()
