#!/usr/bin/env bash
# One device call for the env step on CUDA: compiled-vs-eager check, then the full env step (eager and compiled)
# next to the physics-only rate of the same scene, for each robot count.
#   bash benchmarks/gpu_env.sh "<robots>" TAG [terrain]     e.g.  bash benchmarks/gpu_env.sh "1 3" h100_flat4096
# COMPILE=on|off|both (default both) and CHECK="deferred raise" (default deferred, the training configuration: no
# host sync per step; raise: PushEnv's default per-step NaN check) pick the env configurations timed.
# Writes $OUT/env_check_TAG.json and $OUT/env_TAG.json; commit them under benchmarks/results/.
set -u
R=${1:-"1 2 3"}; TAG=${2:-run}; T=${3:-flat}
export PYTHONUNBUFFERED=1
python3 -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 || echo "editable install failed"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python3 benchmarks/env_compile_check.py --device cuda --task 2d-cuboid-flat --worlds 64 --steps 60 2>&1 | grep "^{" \
  | tee "$OUT/env_check_$TAG.json"
python3 benchmarks/env_throughput.py --device cuda --worlds 4096 --robots $R --terrain "$T" --steps 200 \
  --compile "${COMPILE:-both}" --check-actions ${CHECK:-deferred} --out "$OUT/env_$TAG.json" 2>&1 | grep -E "RESULT|Error|error|warn" | cut -c1-700
