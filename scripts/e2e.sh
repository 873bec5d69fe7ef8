#!/usr/bin/env bash
# collect -> train -> score on MetaWorld images, each step timed: bash scripts/e2e.sh [OUT_DIR]
# Prints the load average before each step (time on an idle machine: below 0.5 when it starts) and, at
# the end, what was trained (collect and score print their own counts). OUT_DIR must not hold an earlier run: collection resumes and
# training continues, so the times would not be of the full steps.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/e2e}"
if [ -e "$OUT/store" ] || [ -e "$OUT/train" ]; then
  echo "e2e: $OUT already holds a run; give another directory (bash scripts/e2e.sh OUT_DIR)" >&2
  exit 2
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
load() { echo "load average before $1: $(cut -d' ' -f1-3 /proc/loadavg) (1 / 5 / 15 min, $(nproc) cores)"; }
load collect
/usr/bin/time -f "collect %e s" .venv/bin/evta collect --tasks push-v3 drawer-close-v3 --policy noisy \
  --episodes 20 --workers 2 --seed 0 --frame-skip 2 --out "$OUT/store" --no-progress
load train
/usr/bin/time -f "train %e s" .venv/bin/evta train --store "$OUT/store" --out "$OUT/train" --epochs 3 \
  --threads 1 --no-progress-bar
load score
/usr/bin/time -f "score %e s" .venv/bin/evta score --model "$OUT/train/model" --store "$OUT/store" \
  --out "$OUT/scores.jsonl" --threads 1 --no-progress
.venv/bin/python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
log = json.loads((out / "train" / "train_log.json").read_text())
best = "" if log["best_epoch"] is None else f" (best epoch {log['best_epoch'] + 1} on validation)"
print(f"trained {log['epoch']} epochs, {log['step']} optimizer steps of up to {log['config']['batch_size']} "
      f"windows{best}")
PY
