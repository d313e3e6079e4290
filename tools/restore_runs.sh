#!/usr/bin/env bash
# Restores trained checkpoints from git history into OUT_DIR (default /tmp/runs), one directory
# each (model.safetensors + config.json + tokenizer.json), so that a `trackvla train
# --init/--tower/--dagger` command of docs/TRAINING.md, tools/step_time.sh or an evaluation can
# start without replaying tools/train_tiny.sh (≈ 4 h on 2 cores): the chain behind weights/tiny
# (d7, e1, k1, k2) and the candidates that kept a checkpoint (docs/TRAINING.md, "Candidates").
# Drives and aggregate caches are not restored: the commands that need them regenerate them.
# Usage: tools/restore_runs.sh [OUT_DIR]   (run from the repository root)
set -euo pipefail
out=${1:-/tmp/runs}
restore() { # NAME COMMIT PATH: the checkpoint folder PATH as commit COMMIT holds it
  mkdir -p "$out/$1"
  for f in model.safetensors config.json tokenizer.json; do
    git show "$2:$3/$f" > "$out/$1/$f"
  done
  echo "$1 <- $2:$3 $(sha1sum < "$out/$1/model.safetensors" | cut -c1-12)"
}
# The chain, name:commit, each as weights/tiny held it.
for spec in d7:1bad6bd e1:fc5c4c3 k1:136c432 k2:71baa34; do
  restore "${spec%%:*}" "${spec##*:}" weights/tiny
done
# The candidates with a checkpoint (tw8: a tower with m6's LLM; m14's tower is tw8b's).
for name in k3 k4 m1 m2 m3 m4 m5 m6 m7 m8 m9 m10 m11 m13 m14 m15 m16 tw8; do
  restore "$name" 113cae2 "weights/candidates/$name"
done
