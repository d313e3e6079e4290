#!/usr/bin/env bash
# Training step time of one trackvla binary, for comparing builds side by side (docs/PERFORMANCE.md,
# "Training step"): STEPS optimiser steps of m2 (tools/restore_runs.sh) continued on a small cached
# aggregate, the steps after the first summed, with the CPU seconds and the host's steal seconds
# meanwhile (runs with steal are not comparable). The first run writes the cache (≈ 6 min).
# Usage: tools/step_time.sh BIN [STEPS=8] [RUNS=/tmp/runs]   (run from the repository root)
set -euo pipefail
bin=$1; steps=${2:-8}; runs=${3:-/tmp/runs}
out=$(mktemp -d)
steal() { awk '/^cpu /{print $9}' /proc/stat; }
s0=$(steal); t0=$(date +%s.%N)
RAYON_NUM_THREADS=2 /usr/bin/time -f "%U %S" -o "$out/time" "$bin" train --out "$out/run" \
  --seed 7 --sample-seed 15 --teacher anticipating --episodes 6 \
  --tower "$runs/m2" --init "$runs/m2" --keep-anchors --vqa-frames 32 --batch 32 --lambda 1 \
  --plan-probe 100 --lr 5e-4 --steps "$steps" --val-every 100000 --loop-check 0 --minutes 57 \
  --data-cache "$runs/agg-small" > "$out/log" 2>&1
t1=$(date +%s.%N); s1=$(steal)
python3 - "$out" "$bin" "$t0" "$t1" "$s0" "$s1" <<'PY'
import json, statistics, sys
out, bin, t0, t1, s0, s1 = sys.argv[1:]
rows = [json.loads(l) for l in open(f"{out}/run/train_log.jsonl")]
c = [r["secs"] for r in rows]  # seconds from the optimiser's start
s = [b - a for a, b in zip(c, c[1:])]
u, k = map(float, open(f"{out}/time").read().split()[-2:])
print(f"{bin}: {len(s)} steps after the first {sum(s):.1f} s, median {statistics.median(s):.2f} s, "
      f"min {min(s):.2f} s; cpu {u + k:.1f} s, wall {float(t1) - float(t0):.1f} s, "
      f"steal {(int(s1) - int(s0)) / 100:.1f} s; first losses {[round(r['loss'], 7) for r in rows[:4]]}")
PY
rm -rf "$out"
