#!/usr/bin/env bash
# Issue #52's measurements on this CPU, in one sitting (docs/deploy.md, "Speed on a 2-core
# CPU"): md bench onnx (every installed provider against torch, per call at batch 1 and 8,
# and 8 shapes end to end) for the bundled model and the small U-Net at R=32, then the
# runtime's meshes on each provider against md sample's for the same seeds.
# Usage: PY=/path/to/venv/bin/python bash tools/benchmarks/runtime_providers.sh [sections]
#   sections: bench meshes (default: both). PY is a venv with md and the providers to time
#   (onnxruntime-openvino replaces onnxruntime: docs/deploy.md); W=/tmp/providers
set -uo pipefail
PY=${PY:-python3}
W=${W:-/tmp/providers}
THREADS=${THREADS:-2}
mkdir -p "$W"
md() { "$PY" -m md_cli.main "$@"; }
sections=${*:-"bench meshes"}

small_run() {  # the small U-Net at R=32: two steps on synthetic records (weights do not change the time)
  [[ -f $W/small-r32/config.json ]] && return
  "$PY" - "$W" <<'PY'
import sys
from pathlib import Path

from mdcore.train.data import GridDataset
from mdcore.train.session import train
from tests.runs import synthetic_dataset

work = Path(sys.argv[1])
data = synthetic_dataset(work / "data-r32", resolution=32)
options = {"steps": 2, "batch": 2, "checkpoint_every": 2}
train(GridDataset.load(data), work / "small-r32", denoiser="unet3d", preset="small", options=options)
PY
}

bench() {
  small_run
  for run in models/chair-r24 "$W/small-r32"; do
    echo "### $run"
    md bench onnx "$run" --batch 1 8 --threads "$THREADS" --n 8 2>&1 | grep -v "^bench onnx\|^exporting"
  done
}

meshes() {  # faces equal and vertices within 1e-3 of md sample's, per provider
  md export models/chair-r24 -o "$W/chair/model.onnx" >/dev/null
  md sample models/chair-r24 --n 8 --device cpu --overwrite --no-preview --out "$W/torch" >/dev/null
  for provider in $("$PY" -c "from md_exporters.providers import installed; print(*installed())"); do
    "$PY" -m md_exporters.runtime "$W/chair/model.onnx" --n 8 --provider "$provider" \
        --threads "$THREADS" --overwrite --out "$W/ort-$provider" >/dev/null 2>&1
    "$PY" - "$W/torch" "$W/ort-$provider" "$provider" <<'PY'
import sys
from pathlib import Path

import numpy as np
import trimesh

torch_dir, ort_dir, provider = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
worst, same = 0.0, 0
names = sorted(p.name for p in torch_dir.glob("sample_*.obj"))
for name in names:
    a = trimesh.load(torch_dir / name, process=False)
    b = trimesh.load(ort_dir / name, process=False)
    if a.faces.shape == b.faces.shape and (a.faces == b.faces).all():
        same += 1
        worst = max(worst, float(np.abs(a.vertices - b.vertices).max()))
print(f"{provider}: {same} of {len(names)} meshes with md sample's faces; vertices within {worst:.1e}")
PY
  done
}

for section in $sections; do
  echo "## $section ($(date +%T))"
  $section
done
