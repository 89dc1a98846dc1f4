#!/usr/bin/env bash
# Compile-check CUDA sources on a machine without a CUDA build of torch (no GPU needed): nvcc -c
# against the CPU wheel's headers plus a stub for the one generated header they lack. Catches
# syntax/type errors before spending GPU time; the real build happens through CMake on the GPU box.
# Usage: scripts/check_cuda_syntax.sh csrc/voxel/voxel_cuda.cu [more.cu ...]
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-$here/.venv/bin/python}
inc=$("$py" -c 'import torch, os; print(os.path.join(os.path.dirname(torch.__file__), "include"))')
out=$(mktemp -d)
for src in "$@"; do
  echo "nvcc -c $src"
  nvcc -c -std=c++20 -arch=sm_90 --expt-relaxed-constexpr -DM3NET_WITH_CUDA=1 \
    -I"$here/cmake/cuda_check_stubs" -I"$here/csrc/include" -I"$inc" -I"$inc/torch/csrc/api/include" \
    "$src" -o "$out/$(basename "$src").o"
done
rm -rf "$out"
echo "CUDA syntax check passed"
