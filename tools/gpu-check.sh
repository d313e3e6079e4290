#!/usr/bin/env bash
# The prepared check of the CUDA binary on a GPU machine: one command, ≤ 5 minutes, JSON results.
#
#   tools/gpu-check.sh [--cpu] [BIN]
#
# BIN is the CUDA build of trackvla (tools/build-cuda.sh); default: $TRACKVLA_BIN, else
# target/cuda/release/trackvla, else target/cuda/release/trackvla.xz (decompressed to a temp dir:
# carry that file to a GPU machine, not the raw 94 MB binary). Run from anywhere; it works in the
# repository root (the committed fixtures and weights/tiny are read from there).
#
# Results go to $OUT when set (else a temp dir), at most 8 files:
#   machine.json  GPU model, driver, compute capability, where the CUDA 13 libraries were found
#   parity.json   `trackvla parity` per device and dtype (the CPU tests' bounds; one JSON line each)
#   profile.json  `trackvla profile` (wide1 = full widths with 1 vision + 1 LLM layer; the whole 7B)
#   bench.json    `trackvla bench` with 8 and 32 emulated robots at 10 FPS through `trackvla serve`
#   train.json    the tiny model's training step (`trackvla train`, which runs on the CPU)
#   summary.json  what passed, with the log of any step that failed in log.txt
#
# Steps: (1) check the machine and stop with a message if the binary cannot run (missing driver or
# CUDA 13 libraries, wrong GPU architecture); (2) parity; (3) profile; (4) bench; (5) train.
#
# --cpu runs every step on the CPU with small configs (`--device cpu`; the tiny model instead of the
# 7B): CI runs it after the CUDA build, on the CUDA binary with the stub driver, so the script and
# the binary's CPU path are checked on every change. On a GPU machine run it without --cpu.
#
# Environment: OUT (results), TRACKVLA_BIN, TRACKVLA_CUDA_LIBS (a folder holding libcublas.so.13
# etc., searched first), GPU_CHECK_BENCH_SECS (seconds per bench run; 20, --cpu 4),
# GPU_CHECK_BUILT_CAP (the CUDA_COMPUTE_CAP of the build, default 90; only for the error hint).
set -uo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
cd "$repo" || exit 1
mode=gpu
bin=${TRACKVLA_BIN:-}
for a in "$@"; do
  case $a in
    --cpu) mode=cpu ;;
    -h|--help) sed -n '2,28p' "$0"; exit 0 ;;
    -*) echo "gpu-check.sh: unknown flag $a" >&2; exit 2 ;;
    *) bin=$a ;;
  esac
done
out=${OUT:-$(mktemp -d /tmp/gpu-check.XXXXXX)}
mkdir -p "$out"
log="$out/log.txt"
: >"$log"
t_start=$(date +%s)
say() { echo "gpu-check: $*" >&2; }
fail() { say "$*"; printf '{"mode":"%s","passed":false,"stopped":%s}\n' "$mode" "$(json_str "$*")" >"$out/summary.json"; exit 1; }
json_str() { python3 -c 'import json,sys; print(json.dumps(sys.argv[1]))' "$1" 2>/dev/null || printf '"%s"' "${1//\"/\'}"; }

# ---- the binary -------------------------------------------------------------------------------
tmp=$(mktemp -d /tmp/gpu-check-bin.XXXXXX)
server_pid=""
cleanup() {
  if [ -n "$server_pid" ]; then kill "$server_pid" 2>/dev/null; wait "$server_pid" 2>/dev/null; fi
  rm -rf "$tmp"
}
trap cleanup EXIT
if [ -z "$bin" ]; then
  if [ -x target/cuda/release/trackvla ]; then bin=target/cuda/release/trackvla
  elif [ -f target/cuda/release/trackvla.xz ]; then bin=target/cuda/release/trackvla.xz
  else fail "no binary: pass BIN, set TRACKVLA_BIN, or build with tools/build-cuda.sh [--xz]"; fi
fi
case $bin in
  # xz where present, else Python's lzma (a bare image may lack xz; python3 is needed anyway).
  *.xz) { if command -v xz >/dev/null 2>&1; then xz -dc "$bin" >"$tmp/trackvla"
          else python3 -c 'import lzma,shutil,sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$bin" "$tmp/trackvla"; fi; } \
          || fail "cannot decompress $bin"; chmod +x "$tmp/trackvla"; bin=$tmp/trackvla ;;
esac
[ -x "$bin" ] || fail "$bin is not an executable"

# ---- (1) the machine --------------------------------------------------------------------------
# The CUDA libraries the binary links (the driver's libcuda.so.1 comes with the driver).
libs=(libcudart.so.13 libcublas.so.13 libcublasLt.so.13 libcurand.so.10 libnvrtc.so.13)
lib_dirs=()
find_lib() {  # prints the first folder holding $1
  local cands=() d
  [ -n "${TRACKVLA_CUDA_LIBS:-}" ] && cands+=("$TRACKVLA_CUDA_LIBS")
  IFS=: read -ra ld <<<"${LD_LIBRARY_PATH:-}"; cands+=("${ld[@]}")
  cands+=(/usr/local/cuda/lib64 /usr/local/cuda-13*/lib64 /usr/local/cuda/targets/x86_64-linux/lib
    /usr/lib/x86_64-linux-gnu)
  # PyTorch's and NVIDIA's pip wheels (nvidia/cu13/lib, nvidia/<lib>/lib).
  for d in $(python3 -c 'import site,sys; print(" ".join(site.getsitepackages()+[site.getusersitepackages()]))' 2>/dev/null) \
           /usr/local/lib/python3*/dist-packages /usr/lib/python3/dist-packages /opt/conda/lib/python3*/site-packages; do
    cands+=("$d"/nvidia/cu13/lib "$d"/nvidia/*/lib "$d"/torch/lib)
  done
  for d in "${cands[@]}"; do
    [ -n "$d" ] && [ -e "$d/$1" ] && { echo "$d"; return 0; }
  done
  # Last resort: one search of the whole file system for all of them (bounded in time).
  if [ ! -f "$tmp/found" ]; then
    timeout 60 find / -xdev \( -name 'libcudart.so.13*' -o -name 'libcublas.so.13*' -o -name 'libcublasLt.so.13*' \
      -o -name 'libcurand.so.10*' -o -name 'libnvrtc.so.13*' \) 2>/dev/null >"$tmp/found"
  fi
  d=$(grep -m1 "/$1" "$tmp/found")
  [ -n "$d" ] && { dirname "$d"; return 0; }
  return 1
}
missing=()
if [ $mode = gpu ]; then
  for l in "${libs[@]}"; do
    if d=$(find_lib "$l"); then
      case ":$(IFS=:; echo "${lib_dirs[*]-}"):" in *":$d:"*) ;; *) lib_dirs+=("$d") ;; esac
    else missing+=("$l"); fi
  done
  if [ ${#lib_dirs[@]} -gt 0 ]; then
    export LD_LIBRARY_PATH=$(IFS=:; echo "${lib_dirs[*]}")${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
  fi
fi
gpu_name="" driver="" cap="" mem=""
if command -v nvidia-smi >/dev/null; then
  IFS=, read -r gpu_name driver cap mem < <(nvidia-smi --query-gpu=name,driver_version,compute_cap,memory.total \
    --format=csv,noheader 2>/dev/null | head -n1)
  driver=${driver# } cap=${cap# } mem=${mem# }
fi
not_found=$(ldd "$bin" 2>/dev/null | awk '/not found/ {print $1}' | tr '\n' ' ')
version=$("$bin" --version 2>>"$log")
python3 - "$out/machine.json" "$mode" "$gpu_name" "$driver" "$cap" "$mem" "${LD_LIBRARY_PATH:-}" \
  "${missing[*]-}" "$not_found" "$version" "$(nproc)" <<'PY' || true
import json, sys
f, mode, name, driver, cap, mem, ldp, missing, nf, ver, cores = sys.argv[1:]
json.dump({"mode": mode, "gpu": name.strip(), "driver": driver.strip(), "compute_cap": cap.strip(),
           "memory": mem.strip(), "ld_library_path": ldp, "missing_libs": missing.split(),
           "unresolved_by_ldd": nf.split(), "binary": ver, "cpu_cores": int(cores)}, open(f, "w"))
PY
say "machine: ${gpu_name:-no GPU} driver ${driver:-none} sm_${cap:-?}; $version; libraries ${LD_LIBRARY_PATH:-(system)}"
if [ $mode = gpu ]; then
  [ -n "$gpu_name" ] || fail "no GPU: nvidia-smi is missing or sees no device (run with --cpu for the CPU path)"
  [ ${#missing[@]} -eq 0 ] || fail "CUDA 13 libraries not found: ${missing[*]}; install them (pip install nvidia-cublas nvidia-cuda-runtime nvidia-curand nvidia-cuda-nvrtc, CUDA 13.x) or set TRACKVLA_CUDA_LIBS to their folder"
fi
[ -z "$not_found" ] || fail "the binary cannot load: $not_found (ldd: not found)"
[ -n "$version" ] || fail "the binary does not run: $(tail -n3 "$log")"
if [ $mode = gpu ]; then
  # A device the binary cannot use stops here with its message (no driver, wrong architecture).
  built=${GPU_CHECK_BUILT_CAP:-90}  # the CUDA_COMPUTE_CAP the binary was built with
  hint=""
  [ "${cap//[. ]/}" = "$built" ] || hint=" (the binary's kernels are for sm_$built, this GPU is sm_${cap// /}: rebuild with CUDA_COMPUTE_CAP=${cap//[. ]/} tools/build-cuda.sh)"
  "$bin" profile --model tiny --device cuda --repeat 1 --json >>"$log" 2>&1 \
    || fail "trackvla cannot run on the GPU: $(grep -m1 -E 'error|Error' "$log")$hint"
fi

# ---- the steps --------------------------------------------------------------------------------
failed=()
run_step() {  # NAME FILE CMD…: appends the command's JSON lines to FILE, its stderr to log.txt
  local name=$1 file=$2; shift 2
  local t0; t0=$(date +%s)
  echo "== $name: $*" >>"$log"
  if "$@" >>"$out/$file" 2>>"$log"; then
    say "$name ok ($(($(date +%s) - t0)) s)"
  else
    say "$name FAILED ($(($(date +%s) - t0)) s; see $out/log.txt)"; failed+=("$name")
  fi
}
P=(env RUST_LOG=warn "$bin")

# (2) parity on the committed fixtures: CUDA f32 / bf16 / f16 and the same binary's CPU path.
: >"$out/parity.json"
if [ $mode = gpu ]; then
  for dt in f32 bf16 f16; do run_step "parity cuda $dt" parity.json "${P[@]}" parity --device cuda --dtype $dt --json; done
  run_step "parity cpu f32" parity.json "${P[@]}" parity --device cpu --dtype f32 --json
else
  for dt in f32 bf16; do run_step "parity cpu $dt" parity.json "${P[@]}" parity --device cpu --dtype $dt --json; done
fi

# (3) per-stage times.
: >"$out/profile.json"
if [ $mode = gpu ]; then
  w1=(--model trackvla-7b --vision-layers 1 --llm-layers 1 --device cuda --repeat 10 --json)
  run_step "profile wide1 bf16" profile.json "${P[@]}" profile "${w1[@]}" --dtype bf16 --batch 1,8
  run_step "profile wide1 f16" profile.json "${P[@]}" profile "${w1[@]}" --dtype f16 --batch 1
  run_step "profile wide1 f32" profile.json "${P[@]}" profile "${w1[@]}" --dtype f32 --batch 1
  run_step "profile wide1 bf16 q8_0" profile.json "${P[@]}" profile "${w1[@]}" --dtype bf16 --quantize q8_0 --batch 1
  run_step "profile 7B bf16" profile.json "${P[@]}" profile --model trackvla-7b --device cuda --dtype bf16 --repeat 10 --batch 1,8 --json
else
  run_step "profile tiny f32" profile.json "${P[@]}" profile --model tiny --device cpu --dtype f32 --repeat 2 --batch 1,2 --json
  # The defaults (--device auto --dtype auto) on the shipped checkpoint: with no GPU (the stub
  # driver answers "no device") the binary must fall back to the CPU in f32.
  run_step "profile weights/tiny auto" profile.json "${P[@]}" profile --model weights/tiny --repeat 1 --json
fi

# (4) emulated robots through a server.
: >"$out/bench.json"
secs=${GPU_CHECK_BENCH_SECS:-$([ $mode = gpu ] && echo 20 || echo 4)}
port=$((18000 + RANDOM % 2000))
if [ $mode = gpu ]; then
  serve=(--model trackvla-7b --device cuda --dtype bf16 --max-batch 32)
  loads=("8 10" "32 10")
else
  serve=(--device cpu --dtype f32)
  loads=("2 2")
fi
RUST_LOG=warn "$bin" serve "${serve[@]}" --addr 127.0.0.1:$port --session-burst 64 --queue-capacity 64 >>"$log" 2>&1 &
server_pid=$!
up=""
for _ in $(seq 1 180); do
  if python3 -c 'import sys, urllib.request; sys.stdout.write(urllib.request.urlopen(sys.argv[1], timeout=2).read().decode())' \
       "http://127.0.0.1:$port/healthz" >>"$log" 2>&1; then up=1; echo >>"$log"; break; fi
  kill -0 "$server_pid" 2>/dev/null || break
  sleep 1
done
if [ -n "$up" ]; then
  for l in "${loads[@]}"; do
    set -- $l
    run_step "bench $1 robots × $2 FPS" bench.json "${P[@]}" bench --server "http://127.0.0.1:$port" \
      --sessions "$1" --fps "$2" --duration "$secs" --json
  done
else
  say "bench FAILED: the server did not answer /healthz (see $out/log.txt)"; failed+=("bench")
fi
kill "$server_pid" 2>/dev/null; wait "$server_pid" 2>/dev/null; server_pid=""

# (5) the tiny model's training step (training runs on the CPU; its step time on this machine's cores).
tr=$tmp/train
if [ $mode = gpu ]; then tb=(--batch 32 --steps 4); else tb=(--batch 8 --steps 2); fi
echo "== train: ${tb[*]}" >>"$log"
if RUST_LOG=warn "$bin" train --out "$tr" --episodes 1 --tasks stt --max-steps 60 "${tb[@]}" --pretrain-steps 0 \
     --val-episodes 0 --loop-check 0 --minutes 4 >>"$log" 2>&1; then
  python3 - "$tr/train_log.jsonl" "${tb[1]}" >"$out/train.json" <<'PY' && say "train ok" || { say "train FAILED"; failed+=("train"); }
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
c = [r["secs"] for r in rows]
s = [b - a for a, b in zip(c, c[1:])] or c
print(json.dumps({"batch": int(sys.argv[2]), "steps": len(rows), "median_step_s": statistics.median(s),
                  "first_step_s": c[0], "device": "cpu"}))
PY
else
  say "train FAILED (see $out/log.txt)"; failed+=("train")
fi

# ---- summary ----------------------------------------------------------------------------------
python3 - "$out" "$mode" "$(($(date +%s) - t_start))" "${failed[*]-}" <<'PY'
import json, os, sys
out, mode, secs, failed = sys.argv[1:]
def lines(name):  # the JSON documents of a file, one a line or pretty-printed one after another
    p = os.path.join(out, name)
    text = open(p).read() if os.path.exists(p) else ""
    rows, i, dec = [], 0, json.JSONDecoder()
    while True:
        while i < len(text) and text[i].isspace():
            i += 1
        if i >= len(text):
            return rows
        try:
            doc, i = dec.raw_decode(text, i)
        except ValueError:
            return rows
        rows.append(doc)
parity = [{"device": r["device"], "dtype": r["dtype"], "bound": r["bound"], "passed": r["passed"],
           "worst": max((e for c in r["cases"] for e in c["rel_err"]), key=lambda e: e[1], default=None)}
          for r in lines("parity.json")]
profile = [{k: r[k] for k in ("model", "dtype", "quantize", "vision_layers", "llm_layers", "batch",
                               "vision_per_frame_ms", "llm_prefill_ms", "head_ms", "track_step_ms",
                               "vqa_token_ms", "peak_rss_mib")} for r in lines("profile.json")]
bench = [{k: r.get(k) for k in ("sessions", "fps_per_session", "throughput_fps", "latency_ms",
                                 "dropped_frames", "errors", "refused", "server_ms")}
         for r in lines("bench.json")]
s = {"mode": mode, "seconds": int(secs), "failed": failed.split(), "passed": not failed.split(),
     "parity": parity, "profile": profile, "bench": bench, "train": lines("train.json")}
json.dump(s, open(os.path.join(out, "summary.json"), "w"), indent=1)
print(json.dumps({"passed": s["passed"], "failed": s["failed"], "seconds": s["seconds"], "out": out}))
PY
[ ${#failed[@]} -eq 0 ]
