#!/usr/bin/env bash
# Builds `cargo build --release --features cuda` on any x86-64 Linux machine, GPU or not, with the
# CUDA 13.0 toolkit from NVIDIA's PyPI wheels (no system CUDA needed):
#   1. installs the wheels once into a cache folder (≈ 1.2 GB; a second run reuses it),
#   2. adds the link names the build expects (unversioned .so names, targets/x86_64-linux,
#      lib64) and a stub libcuda.so so that linking and `--device cpu` work without a driver,
#   3. builds into its own target dir, so the CPU build's artefacts are left alone.
#
# Usage (from anywhere):
#   tools/build-cuda.sh                 # toolkit + build; prints the binary's path last
#   tools/build-cuda.sh --env           # toolkit only; prints `export …` lines for this toolkit
#                                       #   (eval "$(tools/build-cuda.sh --env)"; then e.g.
#                                       #   cargo clippy --features cuda, or run the binary here)
#   tools/build-cuda.sh --xz            # also writes a stripped, xz-compressed copy (BIN.xz)
#   tools/build-cuda.sh -- ARGS…        # extra cargo arguments (e.g. --bin trackvla)
#
# Environment:
#   TRACKVLA_CUDA_CACHE   toolkit cache (default ${XDG_CACHE_HOME:-$HOME/.cache}/trackvla-cuda)
#   TRACKVLA_CUDA_TARGET  cargo target dir of the CUDA build (default <repo>/target/cuda)
#   CUDA_COMPUTE_CAP      GPU architecture the kernels are compiled for (default 90: H100/H200;
#                         89: RTX 4090 / L4 / L40S, 86: RTX 3090 / A10, 80: A100)
#   PYTHON                python ≥ 3.8 with venv (default python3)
#
# The toolkit is pinned to CUDA 13.0: driver 580 (CUDA 13.0) loads its PTX; a newer nvcc's PTX
# may not load on it. cudarc is told the version (CUDARC_CUDA_VERSION) instead of probing.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
cache=${TRACKVLA_CUDA_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/trackvla-cuda}
target=${TRACKVLA_CUDA_TARGET:-$repo/target/cuda}
python=${PYTHON:-python3}
mode=build; xz=""; cargo_args=()
while [ $# -gt 0 ]; do
  case $1 in
    --env) mode=env ;;
    --xz) xz=1 ;;
    --) shift; cargo_args=("$@"); break ;;
    -h|--help) sed -n '2,27p' "$0"; exit 0 ;;
    *) echo "build-cuda.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
  shift
done

# The wheels: nvcc and its helpers (crt, nvvm's cicc), headers (runtime, cccl), and the
# libraries candle links (cudart, cuBLAS/cuBLASLt, cuRAND, NVRTC).
wheels=(nvidia-cuda-nvcc==13.0.88 nvidia-cuda-crt==13.0.88 nvidia-nvvm==13.0.88
  nvidia-cuda-runtime==13.0.96 nvidia-cuda-cccl==13.0.85 nvidia-cuda-nvrtc==13.0.88
  nvidia-curand==10.4.0.35 nvidia-cublas==13.0.2.14)
stamp="$cache/complete-$(printf '%s\n' "${wheels[@]}" | cksum | cut -d' ' -f1)"

log() { echo "build-cuda.sh: $*" >&2; }

if [ ! -f "$stamp" ]; then
  log "installing the CUDA 13.0 wheels into $cache (once, ≈ 1.2 GB)"
  mkdir -p "$cache"
  if [ ! -x "$cache/venv/bin/pip" ] && ! "$python" -m venv "$cache/venv"; then
    log "'$python -m venv' failed: install python3 with venv (Debian: apt-get install python3-venv), or set PYTHON"
    exit 1
  fi
  "$cache/venv/bin/pip" install --quiet --disable-pip-version-check --no-cache-dir \
    --retries 5 --timeout 60 "${wheels[@]}"
fi
cu=$(ls -d "$cache"/venv/lib/python3*/site-packages/nvidia/cu13 2>/dev/null | head -n1 || true)
if [ -z "$cu" ] || [ ! -x "$cu/bin/nvcc" ]; then
  log "no nvcc under $cache/venv (…/site-packages/nvidia/cu13/bin); remove $cache and rerun"
  exit 1
fi

if [ ! -f "$stamp" ]; then
  # nvcc.profile looks for $(TOP)/targets/x86_64-linux/{include,lib64}; the linker wants
  # unversioned names; the wheels ship only versioned ones and no libcuda.
  (cd "$cu" && mkdir -p targets && ln -sfn .. targets/x86_64-linux && ln -sfn lib lib64)
  (cd "$cu/lib" && for l in cudart cublas cublasLt nvrtc; do ln -sf "lib$l.so.13" "lib$l.so"; done \
    && ln -sf libcurand.so.10 libcurand.so)
  # A stub driver: every cu* entry point of cuda.h answers CUDA_ERROR_NO_DEVICE (100). It
  # satisfies the link (and the loader when the binary runs without a GPU, e.g. in CI), and
  # `--device auto` then finds no device and falls back to the CPU. A GPU machine's real
  # libcuda.so.1 takes its place there.
  mkdir -p "$cu/lib/stubs"
  grep -ohE '\bcu[A-Z][A-Za-z0-9_]*' "$cu/include/cuda.h" | sort -u | sed 's/.*/int &(void){return 100;}/' >"$cu/lib/stubs/stub.c"
  cc -shared -fPIC -Wl,-soname,libcuda.so.1 -o "$cu/lib/stubs/libcuda.so" "$cu/lib/stubs/stub.c"
  ln -sf libcuda.so "$cu/lib/stubs/libcuda.so.1"
  touch "$stamp"
fi
if ! "$cu/bin/nvcc" --version | grep -q 'release 13\.0'; then
  log "nvcc under $cu is not CUDA 13.0: $("$cu/bin/nvcc" --version | tail -n1)"
  exit 1
fi

cap=${CUDA_COMPUTE_CAP:-90}
env_lines=(
  "export PATH=$cu/bin:\$PATH"
  "export CUDA_HOME=$cu CUDA_ROOT=$cu CUDA_PATH=$cu"
  "export CUDA_COMPUTE_CAP=$cap"
  "export CUDARC_CUDA_VERSION=13000"
  "export LIBRARY_PATH=$cu/lib:$cu/lib/stubs\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
  # Only for running the binary on this machine (the stub stands in for the driver).
  "export LD_LIBRARY_PATH=$cu/lib:$cu/lib/stubs\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
)
if [ $mode = env ]; then
  printf '%s\n' "${env_lines[@]}"
  exit 0
fi
eval "$(printf '%s\n' "${env_lines[@]}")"

log "cargo build --release --features cuda (sm_$cap) into $target"
t0=$(date +%s)
(cd "$repo" && CARGO_TARGET_DIR="$target" cargo build --release --features cuda ${cargo_args[@]+"${cargo_args[@]}"})
bin="$target/release/trackvla"
log "built in $(($(date +%s) - t0)) s: $bin ($(du -m "$bin" | cut -f1) MB)"
if [ -n "$xz" ]; then
  strip -o "$bin.stripped" "$bin"
  xz -6 -T2 -c "$bin.stripped" >"$bin.xz"
  rm -f "$bin.stripped"
  log "compressed: $bin.xz ($(du -m "$bin.xz" | cut -f1) MB)"
fi
echo "$bin"
