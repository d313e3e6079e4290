#!/usr/bin/env bash
# Restores the shipped chain's checkpoints from git history into OUT_DIR (default /tmp/runs),
# one directory each (model.safetensors + config.json + tokenizer.json), so that the next
# `trackvla train --init/--tower/--dagger` stage or an evaluation can start without
# replaying tools/train_tiny.sh (≈ 4 h on 2 cores). Each is the commit that made it weights/tiny.
# Usage: tools/restore_runs.sh [OUT_DIR]   (run from the repository root)
set -euo pipefail
out=${1:-/tmp/runs}
# name:commit — d7 (session 6), e1 (7), k1 (8), k2 (9).
chain=(d7:1bad6bd e1:fc5c4c3 k1:136c432 k2:71baa34)
for spec in "${chain[@]}"; do
  name=${spec%%:*}
  commit=${spec##*:}
  mkdir -p "$out/$name"
  for f in model.safetensors config.json tokenizer.json; do
    git show "$commit:weights/tiny/$f" > "$out/$name/$f"
  done
  echo "$name <- $commit $(sha1sum < "$out/$name/model.safetensors" | cut -c1-12)"
done
# Checkpoints trained but not yet evaluated on 100 episodes (weights/candidates/NAME), as checked in.
for dir in weights/candidates/*/; do
  [ -f "$dir/model.safetensors" ] || continue
  name=$(basename "$dir")
  mkdir -p "$out/$name"
  cp "$dir"/{model.safetensors,config.json,tokenizer.json} "$out/$name/"
  echo "$name <- $dir $(sha1sum < "$out/$name/model.safetensors" | cut -c1-12)"
done
