#!/usr/bin/env bash
# Issue #50's sweep of the bundled chair model on the held-out benchmark (docs/generation.md,
# "Few steps"): each sampler setting samples N chairs (raw meshes), md eval scores them against
# the 101 held-out test chairs with intervals, and the clean-ups are scored on the DDIM 100
# and few-step samples. Writes $OUT/<name>.json per setting, $OUT/sweep.tsv, and prints the
# table last. A machine with torch (CUDA or not) and no network; trimesh from .whl/.
# Usage: bash tools/benchmarks/sampler_sweep.sh [sections...]
#   sections: data samples evals paired table (default: all, in that order; evals scores the
#   oracle and every sample folder not yet scored; paired compares each setting's samples with
#   DDIM 100's of the same seeds)
#   N=101 samples a setting; DEVICE=cuda; BATCH=64; SETTINGS="ddim:100 dpm-solver-pp:15:norefine ..."
#   (sampler:steps, :norefine for one pass without the refinement); EVAL_DEVICE=cuda EVAL="--emd
#   exact" puts CD on the GPU and the EMD matchings on EVAL_JOBS CPU processes. The JSONs and
#   seconds.txt of an earlier call, copied into .sweep/ (carried), are not scored again.
set -uo pipefail
source tools/benchmarks/gpu_env.sh
N=${N:-101}
DEVICE=${DEVICE:-cuda}
BATCH=${BATCH:-64}
OUT=${OUT:-/tmp/sweep-out}
W=/tmp/sweep
SETTINGS=${SETTINGS:-"ddim:100 ddim:50 ddim:20 ddim:10 dpm-solver-pp:25 dpm-solver-pp:20 dpm-solver-pp:15 dpm-solver-pp:10 dpm-solver-pp:15:norefine dpm-solver-pp:10:norefine"}
CLEANED=${CLEANED-"ddim:100 dpm-solver-pp:15"}
EVAL_DEVICE=${EVAL_DEVICE:-cpu}
EVAL_JOBS=${EVAL_JOBS:-4}
EVAL=${EVAL:-}  # extra md eval options (a quick check: --points 256 --draws 1 --bootstrap 100)
mkdir -p "$OUT" "$W"
[[ -d .sweep ]] && cp -n .sweep/* "$OUT"/ 2>/dev/null
sections=${*:-"data samples evals paired table"}

data() {
  # the benchmark: 101 held-out chairs (the test split of the first 1050 instances; the
  # bundled model trained on the train split of the first 330), and an oracle of 101 other
  # chairs from the same factory (dataset seed 1)
  md shapes --family chair --n 1050 --seed 0 --split test --out "$W/test" >/dev/null
  md shapes --family chair --n 101 --seed 1 --out "$W/oracle" >/dev/null
}

sample_setting() {  # sampler:steps[:norefine] into $W/<name>, its seconds a shape noted
  local sampler steps refine name start end
  IFS=: read -r sampler steps refine <<<"$1"
  name=${1//:/-}
  # sampled by an earlier call of this script: the same seeds give the same samples
  grep -q "^$name " "$OUT/seconds.txt" 2>/dev/null && [[ -d $W/$name ]] && return 0
  start=$(date +%s.%N)
  md sample --n "$N" --sampler "$sampler" --steps "$steps" --raw --batch "$BATCH" \
      $([[ $refine == norefine ]] && echo --no-refine) \
      --device "$DEVICE" --no-preview --overwrite --out "$W/$name" >/dev/null || return 1
  end=$(date +%s.%N)
  echo "$name $(python3 -c "print(f'{($end - $start) / $N:.3f}')")" >>"$OUT/seconds.txt"
}

samples() {  # every setting sampled, and the clean-ups of CLEANED applied to their samples
  for setting in $SETTINGS; do
    sample_setting "$setting"
  done
  for setting in $CLEANED; do
    name=${setting//:/-}
    [[ -d $W/$name ]] || sample_setting "$setting" || continue
    for smooth in none taubin laplacian; do
      [[ $(ls "$W/$name-$smooth" 2>/dev/null | wc -l) -ge $N ]] && continue
      python3 - "$W/$name" "$W/$name-$smooth" "$smooth" <<'PY'
import sys
from pathlib import Path

from mdcore.geometry.cleanup import CLEANUPS, postprocess
from mdcore.geometry.mesh_io import load_mesh, save_mesh

src, dst, smooth = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
dst.mkdir(parents=True, exist_ok=True)
for path in sorted(src.glob("sample_*.obj")):
    save_mesh(postprocess(load_mesh(path, normalize=False), CLEANUPS[smooth]), dst / path.name)
PY
    done
  done
}

evals() {  # md eval of every sample folder without its JSON yet, EVAL_JOBS at a time on
           # EVAL_DEVICE (the CPU: its exact EMD; on a 16-core host faster than the GPU's auction)
  local threads=$(( $(nproc) / EVAL_JOBS ))
  local names="oracle"
  for setting in $SETTINGS $CLEANED; do names+=" ${setting//:/-}"; done
  for setting in $CLEANED; do names+=" ${setting//:/-}-none ${setting//:/-}-taubin"; done
  for setting in $CLEANED; do names+=" ${setting//:/-}-laplacian"; done
  for name in $names; do
    [[ -d $W/$name && ! -s $OUT/$name.json ]] && echo "$name"
  done | awk '!seen[$0]++' | OMP_NUM_THREADS=$threads xargs -P "$EVAL_JOBS" -I{} bash -c \
      "python3 -m md_cli.main eval '$W/{}' '$W/test' --device $EVAL_DEVICE --json $EVAL \
          >'$OUT/{}.json.part' 2>/dev/null && mv '$OUT/{}.json.part' '$OUT/{}.json'"
}

paired() {  # each setting's sample i against DDIM 100's sample i (same seed): the solver's
            # error, beside the CD between different samples; $OUT/paired.json
  python3 - "$W" "$OUT" $SETTINGS <<'PY'
import json, sys
from pathlib import Path

import torch

from mdcore.eval.generative import chamfer_distances, pairwise_chamfer
from mdcore.eval.shapes import find_shapes, load_shapes

work, out, names = Path(sys.argv[1]), Path(sys.argv[2]), [n.replace(":", "-") for n in sys.argv[3:]]
clouds = {n: load_shapes(find_shapes(work / n), 2048) for n in names if (work / n).is_dir()}
reference = clouds.pop("ddim-100")
between = pairwise_chamfer(reference)
others = between[~torch.eye(len(reference), dtype=torch.bool)]
paired = {"between samples (DDIM 100)": others.median().item()}
for name, cloud in clouds.items():
    paired[name] = chamfer_distances(cloud, reference).median().item()
(out / "paired.json").write_text(json.dumps(paired, indent=1))
for name, value in paired.items():
    print(f"{name:<28} median CD x10^3 {value * 1e3:.3f}")
PY
}

table() {
  python3 - "$OUT" <<'PY'
import json, sys
from pathlib import Path

out = Path(sys.argv[1])
seconds = {}
if (out / "seconds.txt").exists():
    for line in (out / "seconds.txt").read_text().split("\n"):
        if line:
            name, s = line.split()
            seconds[name] = s
keys = ["mmd_cd", "cov_cd", "nna_cd", "mmd_emd", "cov_emd", "nna_emd", "jsd"]
rows = ["name\ts/shape\t" + "\t".join(keys) + "\tvalid%\topen\tfragmented\toutside"]
for path in sorted(out.glob("*.json"), key=lambda p: p.stat().st_mtime):
    d = json.loads(path.read_text())
    if "metrics" not in d:  # paired.json
        continue
    m = d["metrics"]
    cells = [f"{m[k]['value']:.2f} [{m[k]['low']:.2f}, {m[k]['high']:.2f}]" for k in keys]
    v = d.get("valid")
    valid = [f"{v['share']['value']:.0f} [{v['share']['low']:.0f}, {v['share']['high']:.0f}]",
             *(str(v["failures"][k]) for k in ("open", "fragmented", "outside"))] if v else [""] * 4
    rows.append("\t".join([path.stem, seconds.get(path.stem, ""), *cells, *valid]))
(out / "sweep.tsv").write_text("\n".join(rows) + "\n")
for row in rows:
    c = row.split("\t")
    print(f"{c[0]:<24} {c[1]:>7} | CD: {c[2]:<20} {c[3]:<21} {c[4]:<21} | EMD-1NNA {c[7]:<21} | valid {c[9]} ({c[10]}/{c[11]}/{c[12]})")
PY
}

for section in $sections; do
  echo "## $section ($(date +%T))"
  $section
done
