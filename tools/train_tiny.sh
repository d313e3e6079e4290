#!/usr/bin/env bash
# The chain of `trackvla train` runs that produced weights/tiny (REPORT.md there).
# Each stage is the command that was run, with `--stop-after` set to the step at
# which its `--minutes` budget stopped it (the schedule still spans `--steps`)
# and `--vqa-frames 1` where it was trained before recognition questions saw
# the history window. About 4 h 10 min on 2 cores (stage 1 ≈ 25 min without
# its unused LLM stage, then 28 + 29 + 20 + 48 + ≈ 38 + 59 min).
# Usage: tools/train_tiny.sh [OUT_DIR]   (the result is OUT_DIR/k2)
set -euo pipefail
out=${1:-runs/tiny}
bin=${TRACKVLA_BIN:-target/release/trackvla}
mkdir -p "$out"
common=(--seed 7 --teacher reactive --batch 32 --lambda 1 --plan-probe 100 --minutes 90)

# 1. f1 (session 4): collection + vision-tower pre-training; only its frozen tower is used
#    (it ran with --pretrain-minutes 21 and finished all 2400 steps in 17 min).
"$bin" train --out "$out/f1" --seed 7 --episodes 30 --pretrain-steps 2400 --pretrain-batch 8 \
  --pretrain-lr 3e-3 --pretrain-minutes 60 --steps 3300 --stop-after 0 --lr 2e-3 \
  --val-every 500 --vqa-frames 1 --minutes 90
# 2. d4 (session 5): projector + LLM + head on f1's tower.
"$bin" train --out "$out/d4" "${common[@]}" --episodes 10 --tower "$out/f1" --lr 2e-3 \
  --steps 500 --stop-after 453 --val-every 100 --loop-check 8 --vqa-frames 1
# 3. d5 (session 5): d4 continued on 20 episodes per task.
"$bin" train --out "$out/d5" "${common[@]}" --episodes 20 --tower "$out/f1" --init "$out/d4" \
  --lr 1e-3 --steps 550 --stop-after 450 --val-every 150 --loop-check 8 --vqa-frames 1
# 4. d7 (session 6): d5 continued with its anchors, recognition questions over the history window;
#    session 6's weights/tiny was its step 200 (its best closed-loop check; the run went on to 300).
"$bin" train --out "$out/d7" "${common[@]}" --episodes 20 --tower "$out/d5" --init "$out/d5" \
  --keep-anchors --lr 5e-4 --steps 300 --stop-after 200 --val-every 100 --loop-check 8 \
  --vqa-frames 32
# 5. e1 (session 7): DAgger — d7 drives 20 more episodes per task (the expert takes 10-step
#    blocks at rate 0.3), the reactive teacher labels every state; weights/tiny is its step 450.
"$bin" train --out "$out/e1" "${common[@]}" --episodes 20 --tower "$out/d7" --init "$out/d7" \
  --keep-anchors --dagger "$out/d7" --dagger-episodes 20 --dagger-beta 0.3 --lr 5e-4 \
  --steps 450 --val-every 150 --loop-check 8 --vqa-frames 32
# 6. k1 (session 8): DAgger's second iteration, aggregated — d7 drives the same episodes as in e1
#    (same seeds: the same 8,179 samples), e1 drives 20 more per task on seeds of its own; e1
#    continued on the union; weights/tiny is its step 200 (its best closed-loop check; the run
#    went on to 600).
"$bin" train --out "$out/k1" "${common[@]}" --episodes 20 --tower "$out/e1" --init "$out/e1" \
  --keep-anchors --dagger "$out/d7,$out/e1" --dagger-episodes 20 --dagger-beta 0.3 --lr 5e-4 \
  --steps 600 --stop-after 200 --val-every 200 --loop-check 8 --vqa-frames 32
# 7. k2 (session 9): DAgger's third iteration, aggregated, relabelled by the anticipating teacher
#    (camera-limited, dead-reckons an unseen target): d7 and e1 drive their episodes again, k1
#    20 more per task; k1 continued on the union; weights/tiny is its step 400 (its last and
#    best closed-loop check).
"$bin" train --out "$out/k2" --seed 7 --teacher anticipating --batch 32 --lambda 1 \
  --plan-probe 100 --minutes 120 --episodes 20 --tower "$out/e1" --init "$out/k1" \
  --keep-anchors --dagger "$out/d7,$out/e1,$out/k1" --dagger-episodes 20 \
  --dagger-beta 0.3 --lr 5e-4 --steps 400 --val-every 200 --loop-check 8 --vqa-frames 32
