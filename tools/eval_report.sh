#!/usr/bin/env bash
# Closed-loop evaluation table of weights/tiny/REPORT.md: every policy on the
# same episodes (seed 1000+, disjoint from training's 0..=99 and held-out seeds),
# then held-out VQA accuracy, then a markdown table (OUT_DIR/table.md).
# Usage: tools/eval_report.sh [MODEL_DIR] [EPISODES] [OUT_DIR]
# (POLICIES="model baseline" to run a subset; expert-anticipating is k2's teacher,
#  expert-reactive d4–k1's, standstill the floor; VQA_EPISODES=0 skips the VQA check.)
set -euo pipefail
model=${1:-weights/tiny}
episodes=${2:-100}
out=${3:-runs/report}
bin=${TRACKVLA_BIN:-target/release/trackvla}
vqa_episodes=${VQA_EPISODES:-10}
mkdir -p "$out"
for task in stt dt at; do
  for policy in ${POLICIES:-model expert expert-anticipating expert-reactive baseline standstill}; do
    "$bin" eval --task "$task" --episodes "$episodes" --seed 1000 --policy "$policy" \
      --model "$model" --jobs 2 --json --jsonl "$out/$task-$policy.jsonl" \
      > "$out/$task-$policy.json"
    echo "$task $policy: $(cat "$out/$task-$policy.json")"
  done
done
if [ "$vqa_episodes" -gt 0 ]; then
  # Questions over the last 32 frames (a session's history) and over one frame.
  for n in 32 1; do
    "$bin" vqa-eval --model "$model" --episodes "$vqa_episodes" --seed 1000 --vqa-frames "$n" \
      --json > "$out/vqa$n.json"
    echo "vqa over $n frames: $(cat "$out/vqa$n.json")"
  done
fi
{
  echo "| task | policy | episodes | SR | TR | CR | mean steps |"
  echo "|---|---|---:|---:|---:|---:|---:|"
  for f in "$out"/*-*.json; do
    jq -r '"| \(.task) | \(.policy) | \(.episodes) | \(.sr*100|round)% | \(.tr*1000|round/1000) | \(.cr*100|round)% | \(.mean_steps*10|round/10) |"' "$f"
  done
  for n in 32 1; do
    if [ -f "$out/vqa$n.json" ]; then
      echo
      jq -r --arg n "$n" '"Held-out VQA over \($n) frame(s) (seed 1000, \(.questions) questions): accuracy \(.accuracy*1000|round/10)%"' "$out/vqa$n.json"
    fi
  done
} > "$out/table.md"
cat "$out/table.md"
