#!/usr/bin/env bash
# The CPU's evaluation episodes on the GPU: for each 2-robot skill of the restarted stream, how each of 128 episodes
# ends on CUDA from exactly the starts a CPU run with seed 10000 draws (`fall_causes.py --host-draws`), for a
# world-by-world comparison with the committed CPU runs of the same script
# (benchmarks/results/fall_causes/<task>_std03-stream-s000N_cpu.json). At stop 47 the three skills succeeded 113,
# 75 and 115 times of 128 on CPU, and 98, 66 and 109 times in the GPU's R, from CUDA's own draws of the seed.
# Also runs the CUDA case of tests/test_env.py::test_host_draws_give_the_cpu_episodes_of_a_seed.
# Stage first (benchmarks/device_parts.sh's calls), then one call:  bash benchmarks/gpu_host_draws.sh
# Writes $OUT/host_draws_test.txt and $OUT/<task>_std03-stream-s000N_cuda_host.json; compare each with its CPU run:
#   python benchmarks/paired_ends.py benchmarks/results/fall_causes/<task>_..._cpu.json <files_at>/<task>_..._cuda_host.json
# DEVICE=cpu WORLDS=4 checks the script itself locally (about 100 s on 2 cores). NUDGE=1e-6 adds fall_causes.py's
# --nudge (files *_nudge1e-6.json) and TAG=rerun a suffix (a second run of the same starts: CUDA's run-to-run spread);
# SKIP_TEST=1 leaves out the pytest case. Each such chaos run is the yardstick for the CPU/CUDA discordance.
set -uo pipefail
[ -f /tmp/gw/env.sh ] && source /tmp/gw/env.sh
python3 -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 || python3 -m pip install -q --no-deps -e .
S=results/gpu/canonical14-conquer-std03-s0
if [ -z "${SKIP_TEST:-}" ]; then
  python3 -m pytest -q -p no:cacheprovider tests/test_env.py -k host_draws > "$OUT/host_draws_test.txt" 2>&1
  tail -3 "$OUT/host_draws_test.txt"
fi
suffix=${NUDGE:+_nudge$NUDGE}${TAG:+_$TAG}
for run in 06-2d-cuboid-flat:s0007 07-2d-cuboid-rough:s0008 08-2d-tri-flat:s0009; do
  stage=${run%%:*}; entry=${run##*:}; task=${stage#*-}
  python3 benchmarks/fall_causes.py --task "$task" --worlds "${WORLDS:-128}" --device "${DEVICE:-cuda}" --host-draws \
    --skill "$S/stages/$stage/train/skill.safetensors" --backbone "$S/stages/base/backbone.safetensors" \
    ${NUDGE:+--nudge "$NUDGE"} --json "$OUT/${task}_std03-stream-${entry}_${DEVICE:-cuda}_host${suffix}.json" \
    2>/dev/null | cut -c1-300
done
