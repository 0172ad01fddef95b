#!/usr/bin/env bash
# One device call: the product's physics benchmark and the reference probe in the same configuration, same card.
#   bash benchmarks/device_physics.sh "<worlds>" "<robots>" "<terrains>" TAG
# Writes $OUT/physics_TAG.json (product) and $OUT/probe_TAG.log (probe RESULT lines). The probe runs at the largest
# world count only (PROBE_WORLDS overrides), where the goals are set, so one terrain fits one call; PROBE=0
# skips it (a short device lease: the product's figures only). GAP=0.04 sets the pair contact gap (m) of both (the
# probe gives each of its robot and object shapes half, as the product does).
# KERNELS=TASK (a canonical id, e.g. 1d-cube-rough) first profiles that task's physics step kernel by kernel at the
# largest world count ($OUT/kernels_TAG.json, benchmarks/contact_gap_profile.py --kernels 25).
set -u
W=${1:-4096}; R=${2:-"1 2 3"}; T=${3:-flat}; TAG=${4:-run}
export PYTHONUNBUFFERED=1
python3 -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 || echo "editable install failed"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu_$TAG.txt"
WMAX=$(printf '%s\n' $W | sort -n | tail -1)
if [ -n "${KERNELS:-}" ]; then
  python3 benchmarks/contact_gap_profile.py --device cuda --task "$KERNELS" --worlds $WMAX \
    --gaps ${GAP:-0.02} --kernels 25 --out "$OUT/kernels_$TAG.json" 2>&1 | grep -v -i "warn\|^Module" | cut -c1-300
fi
PW=${PROBE_WORLDS:-$WMAX}
for t in $T; do  # terrain by terrain, so a call cut off at its limit still returns whole terrains
  python3 benchmarks/physics_throughput.py --device cuda --worlds $W --robots $R --terrain $t ${GAP:+--gap $GAP} --out "$OUT/physics_$TAG.json" 2>&1 | grep -E "PROGRESS|RESULT|Error|error|exceeded|overflow" | cut -c1-600
  [ "${PROBE:-1}" = 0 ] && continue
  for r in $R; do for w in $PW; do
    (cd benchmarks/reference_probe && PROBE_R=$r PROBE_TERRAIN=$t PROBE_GAP=$(python3 -c "print(${GAP:-0.02} / 2)") timeout 200 python3 gpu_probe.py mjwarp_nc_il:$w:$r:$t 2>&1 | grep -E "RESULT|FAILED" | tee -a "$OUT/probe_$TAG.log")
  done; done
done
if [ -n "${ENV_BENCH:-}" ]; then
  python3 benchmarks/env_throughput.py --device cuda --worlds 4096 --robots $R --terrain flat --out "$OUT/env_$TAG.json" 2>&1 | grep -E "RESULT|Error|error" | cut -c1-600
fi
