#!/usr/bin/env bash
# collect -> train -> score on MetaWorld images, each step timed: bash scripts/e2e.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-runs/e2e}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
/usr/bin/time -f "collect %e s" .venv/bin/evta collect --tasks push-v3 drawer-close-v3 --policy noisy \
  --episodes 20 --workers 2 --seed 0 --frame-skip 2 --out "$OUT/store" --no-progress
/usr/bin/time -f "train %e s" .venv/bin/evta train --store "$OUT/store" --out "$OUT/train" --epochs 3 \
  --threads 1 --no-progress-bar
/usr/bin/time -f "score %e s" .venv/bin/evta score --model "$OUT/train/model" --store "$OUT/store" \
  --out "$OUT/scores.jsonl" --threads 1 --no-progress
