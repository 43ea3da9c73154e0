#!/usr/bin/env bash
# Issue #51's comparison of the U-Net's two layouts on this CPU (docs/training.md, "The BCC
# U-Net"): each denoiser:preset of RUNS trained at once on one set of fitted grids for the
# same wall-clock budget (one thread each, so all see the same machine), then N samples of
# each with md sample's defaults, scored against the 101 held-out chairs with intervals.
# Prints a table; $W/samples-<denoiser>-<preset>/preview.png are the pictures.
# Usage: GRIDS=folder bash tools/benchmarks/layout_compare.sh [sections...]
#   sections: data train samples evals table (default: all; data makes the test chairs)
#   W=/work/exp BUDGET=2400 (seconds of training) BATCH=8 N=101
#   RUNS="unet3d:compact unet3d-bcc:compact" (2026-12-25: those two at once, then
#   unet3d-bcc:compact-wide alone)
set -uo pipefail
W=${W:-/work/exp}
GRIDS=${GRIDS:-$W/grids}
BUDGET=${BUDGET:-2400}
BATCH=${BATCH:-8}
N=${N:-101}
RUNS=${RUNS:-"unet3d:compact unet3d-bcc:compact"}
NAMES=${RUNS//:/-}
md() { python3 -m md_cli.main "$@"; }
sections=${*:-"data train samples evals table"}

data() {  # the benchmark's 101 held-out chairs (as tools/benchmarks/sampler_sweep.sh)
  [[ -d $W/test ]] || md shapes --family chair --n 1050 --seed 0 --split test --out "$W/test" >/dev/null
}

train() {  # both layouts at once, each stopped (checkpointed) by SIGTERM at the budget; the
           # CPU recipe of the bundled model's first version (models/recipe.sh)
  for run in $RUNS; do
    OMP_NUM_THREADS=1 timeout -s TERM "$BUDGET" python3 -m md_cli.main train "$GRIDS" \
        --out "$W/run-${run/:/-}" --denoiser "${run%%:*}" --preset "${run#*:}" \
        --steps 1000000 --batch "$BATCH" --lr 5e-4 --warmup 200 --ema-decay 0.998 \
        --checkpoint-every 250 --device cpu >"$W/train-${run/:/-}.log" 2>&1 &
  done
  wait
  for name in $NAMES; do tail -n 1 "$W/train-$name.log"; done
}

samples() {
  for name in $NAMES; do
    md sample "$W/run-$name" --n "$N" --device cpu --overwrite --out "$W/samples-$name" \
        2>/dev/null | tail -n 1
  done
}

evals() {
  for name in $NAMES; do
    [[ -s $W/eval-$name.json ]] || md eval "$W/samples-$name" "$W/test" --device cpu --json \
        >"$W/eval-$name.json" 2>/dev/null
  done
}

table() {
  python3 - "$W" $NAMES <<'PY'
import json, sys
from pathlib import Path

work = Path(sys.argv[1])
keys = ["mmd_cd", "cov_cd", "nna_cd", "mmd_emd", "nna_emd"]
print("run".ljust(24), *(k.ljust(22) for k in keys), "valid %")
for name in sys.argv[2:]:
    d = json.loads((work / f"eval-{name}.json").read_text())
    m, v = d["metrics"], d["valid"]["share"]
    cells = [f"{m[k]['value']:.2f} [{m[k]['low']:.2f}, {m[k]['high']:.2f}]".ljust(22) for k in keys]
    print(name.ljust(24), *cells, f"{v['value']:.0f} [{v['low']:.0f}, {v['high']:.0f}]")
PY
}

for section in $sections; do
  echo "## $section ($(date +%T))"
  $section
done
