#!/usr/bin/env bash
# The GPU measurements of docs/benchmarks.md in one run on a machine that has torch with CUDA
# (no network needed): installs md (no dependencies) into /tmp, runs the CUDA tests and the
# benchmarks, and ends with the tables. trimesh, if missing, is taken from wheels in .whl/.
# Usage: bash tools/benchmarks/gpu_session.sh [sections...]  (not through `| tail`: a call cut
# at its time limit then returns nothing, while $OUT/tables.txt keeps every finished table)
# Sections run in the order given (put first what matters most: a lease may end mid-run);
# default: tests peak fit quality sample train compile probe probe_train paper (compile is
# compile_train then compile_sample, which a short lease can take alone; train is train_paper
# then train_small).
set -uo pipefail
source tools/benchmarks/gpu_env.sh
sections=${*:-"tests peak fit quality sample train compile probe probe_train paper"}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader

tests() {
  python3 -m pytest -q -p no:cacheprovider tests/md_plugins/extractors tests/md_plugins/renderers \
      tests/md_plugins/denoisers tests/mdcore/render tests/mdcore/diffusion -k "cuda or gpu" \
      2>&1 | tail -3
}
peak() {
  echo "## bf16 matrix rate (8192^3, median of 10)"
  python3 - <<'PY'
import torch
a, b = (torch.randn(8192, 8192, device="cuda", dtype=torch.bfloat16) for _ in range(2))
for _ in range(3):
    a @ b
start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
times = []
for _ in range(10):
    start.record(); a @ b; end.record(); torch.cuda.synchronize()
    times.append(start.elapsed_time(end))
times.sort()
rate = 2 * 8192**3 / (times[5] * 1e-3) / 1e12
print(f"bf16 matmul: {rate:.0f} TFLOP/s")
open("/tmp/bf16_tflops", "w").write(f"{rate:.0f}")
PY
}
measured_peak() {  # --peak-tflops of the measured bf16 rate once `peak` has run: MFU then reads
                   # as the share of it that #10 asks for
  [[ -s /tmp/bf16_tflops ]] && echo "--peak-tflops $(cat /tmp/bf16_tflops)"
}
probe() {
  python3 tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda --only conv fwd
}
probe_train() {
  python3 tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda --only "train compiled"
}
tuned_train() {  # the compiled step with every cuDNN algorithm timed, then with inductor's
                 # coordinate-descent tuning of its own kernels
  python3 tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda \
      --only "train compiled NCDHW" --cudnn-limit 0
  python3 tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda \
      --only "train compiled NCDHW" --inductor coordinate_descent_tuning=True
}
blocks() {  # one residual stage and one attention stage of the paper U-Net, compiled forward
            # and backward: channels-first, channels-last with nn.GroupNorm, and channels-last
            # with md's (plugins/denoisers/channels_last.py); then where the channels-last
            # residual stage's GPU time goes, either way
  python3 tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda \
      --only block "profile block"
}
ndhwc_code() {  # the generated kernels of the channels-last residual stage with nn.GroupNorm
                # (its fused kernel that copies channels-first, docs/benchmarks.md), gzipped
                # into $OUT
  TORCH_LOGS=output_code python3 tools/benchmarks/speed_probe.py --res 64 --preset paper \
      --device cuda --only "block res NDHWC torch norm" 2>&1 | gzip > "${OUT:-/tmp}/ndhwc_output_code.txt.gz"
  zcat "${OUT:-/tmp}/ndhwc_output_code.txt.gz" | grep -E '^block res' || true
}
baseline_train() {  # the compiled step channels-first, as md trained on CUDA until 2026-12-21
  python3 tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda \
      --only "train compiled NCDHW"
}
profile() {  # where the GPU time of a compiled training step (either layout) and forward goes
  python3 tools/benchmarks/speed_probe.py --res 64 --preset paper --device cuda --only profile
}
train_paper() {
  echo "## train, paper"
  md bench train --denoiser unet3d --preset paper --res 64 --batch 4 --precision fp32 bf16 \
      --steps 10 --warmup 3 --device cuda
}
train_small() {
  echo "## train, small"
  md bench train --denoiser unet3d --preset small --res 32 64 --batch 16 --precision bf16 \
      --steps 10 --device cuda
}
train() {
  train_paper
  train_small
}
sample() {
  echo "## sample"
  md bench sample --res 64 --preset paper --sampler ddim --steps 100 --batch 16 \
      --precision bf16 --device cuda
}
sample_refine() {  # both passes, as md sample runs them: the second draws its replacement
                   # noise on the host, one numpy stream a sample
  echo "## sample, with refinement"
  md bench sample --res 64 --preset paper --sampler ddim --steps 100 --batch 16 \
      --precision bf16 --refine --device cuda
}
compiled() {  # md bench VERB ARGS... --compile, its recompilations logged to $OUT/compile.log
  TORCH_LOGS=recompiles md bench "$@" --compile 2>>"${OUT:-/tmp}/compile.log"
  echo "recompilations so far: $(grep -c -i recompil "${OUT:-/tmp}/compile.log")"
}
compile_train() {
  echo "## compiled training"
  compiled train --denoiser unet3d --preset paper --res 64 --batch 4 --precision bf16 \
      --steps 10 --warmup 8 --device cuda $(measured_peak)
}
compile_sample() {
  echo "## compiled sampling"
  compiled sample --res 64 --preset paper --sampler ddim --steps 100 --batch 16 \
      --precision bf16 --device cuda
}
compile_small() {
  echo "## compiled training, small"
  compiled train --denoiser unet3d --preset small --res 32 64 --batch 16 --precision bf16 \
      --steps 10 --warmup 8 --device cuda
}
compile() {
  compile_train
  compile_sample
}
fit() {
  echo "## fit, single and batched"
  md bench fit --res 64 --n 4 --batch 1 --points 10000 --device cuda
  md bench fit --res 64 --n 32 --batch 32 --points 10000 --device cuda
}
quality() {
  echo "## fit quality (#14): default preset, 20 chairs, batch 20; --iters sweep"
  md bench fit --res 64 --n 20 --batch 20 --iters 160 640 --points 10000 --device cuda
}
paper() {
  echo "## paper preset (random init), 4 chairs, batch 4"
  timeout 240 python3 -m md_cli.main bench fit --res 64 --n 4 --batch 4 --preset paper \
      --points 10000 --device cuda
}

for section in $sections; do
  began=$SECONDS
  if [[ $(type -t "$section") != function ]]; then echo "unknown section: $section"; continue; fi
  "$section" 2>/dev/null
  echo "($section: $((SECONDS - began)) s)"
done | tee "${OUT:-/tmp}/tables.txt"
