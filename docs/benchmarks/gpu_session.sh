#!/usr/bin/env bash
# The GPU measurements of docs/benchmarks.md in one run on a machine that has torch with CUDA
# (no network needed): installs md (no dependencies) into /tmp, runs the CUDA tests and the
# benchmarks, and ends with the tables. trimesh, if missing, is taken from wheels in .whl/.
set -uo pipefail
export PYTHONUNBUFFERED=1
python3 -c "import trimesh" 2>/dev/null || python3 -m pip install -q --no-index --no-deps \
    --no-compile --target /tmp/site .whl/trimesh-*.whl
python3 -m pip install -q --no-index --no-deps --no-build-isolation --no-compile \
    --target /tmp/mdsite . || exit 1
export PYTHONPATH=/tmp/mdsite:/tmp/site:${PYTHONPATH:-}
md() { python3 -m md_cli.main "$@"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 -m pytest -q -p no:cacheprovider tests/md_plugins/test_marching_tets.py \
    tests/md_plugins/test_raster.py -k "cuda or gpu" 2>&1 | tail -3
{
  echo "## extract"; md bench extract --res 32 64 128 --backend marching-tets --device cuda
  md bench extract --res 64 128 --backend marching-tets --device cuda --batch 8
  echo "## render"; md bench render --tris 10k 100k --size 256 512 --backend torch --device cuda
  echo "## fit, single"; md bench fit --res 64 --n 4 --batch 1 --device cuda
  echo "## fit, batched, 20 and 32 chairs"; md bench fit --res 64 --n 20 --batch 20 --device cuda
  md bench fit --res 64 --n 32 --batch 32 --device cuda
} 2>/dev/null | tee "${OUT:-/tmp}/tables.txt"
