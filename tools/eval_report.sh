#!/usr/bin/env bash
# Closed-loop evaluation table of weights/tiny/REPORT.md: every policy on the
# same episodes (seed 1000+, disjoint from training's 0..=99 and held-out seeds).
# Usage: tools/eval_report.sh [MODEL_DIR] [EPISODES] [OUT_DIR]
# (POLICIES="model baseline" to run a subset; expert-reactive is the teacher.)
set -euo pipefail
model=${1:-weights/tiny}
episodes=${2:-100}
out=${3:-runs/report}
bin=${TRACKVLA_BIN:-target/release/trackvla}
mkdir -p "$out"
for task in stt dt at; do
  for policy in ${POLICIES:-model expert expert-reactive baseline}; do
    "$bin" eval --task "$task" --episodes "$episodes" --seed 1000 --policy "$policy" \
      --model "$model" --jobs 2 --json --jsonl "$out/$task-$policy.jsonl" \
      > "$out/$task-$policy.json"
    echo "$task $policy: $(cat "$out/$task-$policy.json")"
  done
done
