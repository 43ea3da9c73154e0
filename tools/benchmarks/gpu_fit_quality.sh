#!/usr/bin/env bash
# #14's quality check on a GPU: 20 procedural chairs at R=64, the default preset batched, then
# the paper preset (random init, 1000 + 1000 steps, 256 px) on 4 of them. Ends with the tables.
set -uo pipefail
source tools/benchmarks/gpu_env.sh
nvidia-smi --query-gpu=name --format=csv,noheader
{
  echo "## default preset, 20 chairs, batch 20"
  md bench fit --res 64 --n 20 --batch 20 --points 10000 --device cuda
  echo "## paper preset (random init), 4 chairs, batch 4"
  timeout 300 python3 -m md_cli.main bench fit --res 64 --n 4 --batch 4 --preset paper \
      --points 10000 --device cuda
} 2>/dev/null | tee "${OUT:-/tmp}/fit_quality.txt"
