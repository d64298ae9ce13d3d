#!/usr/bin/env bash
# granjax's GPU checks and benchmarks, for a session lent a GPU machine: one command, under
# 10 minutes (each stage capped by `timeout`; what a stage wrote stays under $OUT if it is cut).
#
#   1. device: nvidia-smi, jax.devices(); stops here (exit 2) if JAX sees no GPU
#   2. reproducibility: benchmarks.repro_check twice, float32, with
#      XLA_FLAGS=--xla_gpu_deterministic_ops=true, fingerprints compared (bit-identical?)
#   3. bench_dem at the sizes of docs/benchmarks.md (2D N = 900, 3D N = 200, float32, 100 steps)
#   4. bench_yade, granjax side (no YADE there): N = 400 spheres and ellipsoids, point law and
#      YADE's master–slave rule, float32, 500 steps, median of 3 (docs/benchmarks_yade.md)
#   5. bench_batch: B = 1, 4, 16, 64 packings of 200 grains batched vs one after another, 2D,
#      float32, 200 steps (docs/benchmarks.md "Batched packings")
#
# Prepare first on this machine: bash benchmarks/gpu_prepare.sh (wheels and the YADE states in
# .cache/gpu/), then call the device tool with
#   run(command="bash benchmarks/gpu_check.sh", carry=[".cache/gpu"], timeout_s=600)
# Files under $OUT (at most 8 come back): summary.txt, device.txt, repro.txt, bench_dem.log,
# bench_yade.log, bench_yade.jsonl, bench_batch.log. A stage's status is in summary.txt (0 = ok, 124 = cut by
# its time cap). Timings come with the machine report (MACHINE_JSON lines) of their process.
#
# GPU_CHECK_DRY=1 bash benchmarks/gpu_check.sh: a dry run of the script's plumbing on a CPU
# (no wheels installed, no GPU required, the smallest sizes); its numbers mean nothing.
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-$PWD/out/gpu_check}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
G=.cache/gpu
PY=${PYTHON:-python3}
DRY=${GPU_CHECK_DRY:-0}
if [ "$DRY" = 1 ]; then
  export PYTHONPATH=$PWD
elif ls "$G"/whl/*.whl >/dev/null 2>&1; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site "$G"/whl/*.whl || exit 1
  export PYTHONPATH=/tmp/site:$PWD
else
  export PYTHONPATH=$PWD
fi
[ -d "$G/peer/states" ] && export GRANJAX_YADE_PEER=$PWD/$G/peer
S=$OUT/summary.txt
: > "$S"
stage() {  # stage NAME CAP_SECONDS LOG COMMAND...
  local name=$1 cap=$2 log=$3; shift 3
  local t0=$SECONDS
  timeout "$cap" "$@" >> "$log" 2>&1
  local rc=$?
  echo "$name: status $rc, $((SECONDS - t0)) s (cap $cap s)" | tee -a "$S"
  return $rc
}

# 1. device
{
  date -u +%FT%TZ; git log --oneline -1 2>/dev/null; nvidia-smi 2>&1 | head -20
  "$PY" -c "import jax, jaxlib; print('jax', jax.__version__, 'jaxlib', jaxlib.__version__); print(jax.devices())"
} > "$OUT/device.txt" 2>&1
stage device 40 "$OUT/device.txt" env DRY="$DRY" "$PY" -c "
import os, jax
assert jax.default_backend() == 'gpu' or os.environ['DRY'] == '1', \
    f'JAX backend is {jax.default_backend()}, not gpu'
print('gpu visible:', jax.devices())
import granjax.dem; print('granjax imports:', granjax.dem.__file__)" || {
  echo "no GPU visible to JAX: stopping" | tee -a "$S"; exit 2; }

# 2. bit reproducibility, float32, deterministic GPU ops
R=$OUT/repro.txt
if [ "$DRY" = 1 ]; then  # the smallest sizes
  RSTEPS=50; N2=100; N3=27; DSTEPS=20; YN=50; YSHAPES=sphere; YCASES=point:float32; YSTEPS=50; YREP=1
else
  RSTEPS=500; N2=900; N3=200; DSTEPS=100; YN=400; YSHAPES="ellipsoid sphere"
  YCASES="master_slave:float32 point:float32"; YSTEPS=500; YREP=3
fi
DET="${XLA_FLAGS:-} --xla_gpu_deterministic_ops=true"
for k in a b; do
  stage repro_$k 70 "$R" env XLA_FLAGS="$DET" "$PY" -m benchmarks.repro_check --steps $RSTEPS \
    --out /tmp/gpu_check_repro_$k.json
done
stage repro_compare 15 "$R" "$PY" -m benchmarks.repro_check --compare /tmp/gpu_check_repro_a.json \
  /tmp/gpu_check_repro_b.json

# 3. bench_dem at the sizes of docs/benchmarks.md
D=$OUT/bench_dem.log
stage bench_dem_2d 80 "$D" "$PY" -m benchmarks.bench_dem --dim 2 --n $N2 --dtype float32 --steps $DSTEPS
stage bench_dem_3d 80 "$D" "$PY" -m benchmarks.bench_dem --dim 3 --n $N3 --dtype float32 --steps $DSTEPS --no-header

# 4. bench_yade, granjax side
# shellcheck disable=SC2086
stage bench_yade 110 "$OUT/bench_yade.log" "$PY" -m benchmarks.bench_yade --skip-yade --settle \
  --n $YN --shapes $YSHAPES --cases $YCASES --steps $YSTEPS --repeat $YREP \
  --out "$OUT/bench_yade.jsonl"
# 5. bench_batch (the batch sizes of docs/benchmarks.md; B = 64 last: cut first by the cap)
if [ "$DRY" = 1 ]; then BARGS="--quick"; else BARGS="--dim 2 --n 200 --batches 1 4 16 64 --steps 200 --dtype float32 --repeat 1"; fi
# shellcheck disable=SC2086
stage bench_batch 120 "$OUT/bench_batch.log" "$PY" -m benchmarks.bench_batch $BARGS
echo "done; files under $OUT" | tee -a "$S"
