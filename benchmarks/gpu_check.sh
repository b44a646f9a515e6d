#!/usr/bin/env bash
# hrjax on a machine with a GPU, in one run of about 13 minutes:
#   1. the warp kernels on the GPU against the same kernels on the CPU (benchmarks.gpu_check),
#   2. the train step at the paper's 256x832, batch 4, M = 2 and M = 4 (benchmarks.bench_train_step),
#   3. the step with augmentation, once with the Telea filler (a host round trip per step) and
#      once with the diffuse filler (all on the GPU).
# Uses the machine's Python (jax with CUDA, flax, optax, orbax, opencv); hrjax from this checkout.
#
#   bash benchmarks/gpu_check.sh [OUTPUT_DIR]        (JSON rows and logs go there)
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-/tmp/hrjax_gpu_check}}"
mkdir -p "$out"
python="${PYTHON:-python3}"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
# Allocate GPU memory as needed rather than 75 % up front (two processes run in turn).
export XLA_PYTHON_CLIENT_PREALLOCATE=false

status=0
"$python" - <<'PY' || exit 2
import jax
print("jax", jax.__version__, "devices:", jax.devices())
assert jax.devices()[0].platform != "cpu", "no GPU visible to JAX"
PY
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

echo "== 1. kernels: GPU against CPU (4x256x832)"
timeout 240 "$python" -m benchmarks.gpu_check --shape 256x832 --json "$out/kernels.json" 2>&1 | tee "$out/kernels.log"
[ "${PIPESTATUS[0]}" -eq 0 ] || status=1

echo "== 2. train step, 256x832, batch 4, M = 2 and 4 (first call = compile + run)"
timeout 300 "$python" -m benchmarks.bench_train_step --shapes 256x832 --rows M2 M4 --repeats 10 \
    --no-reference --json "$out/train_step.json" 2>&1 | tee "$out/train_step.log"
[ "${PIPESTATUS[0]}" -eq 0 ] || status=1

echo "== 3. the step with 6-DoF augmentation, 256x832, M = 2: Telea on the host against the diffuse filler"
for filler in telea diffuse; do
    timeout 200 "$python" -m benchmarks.bench_train_step --shapes 256x832 --rows M2+aug --repeats 5 \
        --no-reference --set augment.filler=$filler --json "$out/train_step_$filler.json" 2>&1 \
        | tee "$out/train_step_$filler.log"
    [ "${PIPESTATUS[0]}" -eq 0 ] || status=1
done

echo "gpu_check: $([ $status -eq 0 ] && echo passed || echo FAILED); rows in $out"
exit $status
