#!/usr/bin/env bash
# One device call of the Go2 baseline pair (issue 6): the committed `ewc` and `finetune` streams of seed 0 continued
# as two processes on one GPU, each for LIMIT seconds (gpu_stream.sh with RUNS, so back-to-back calls continue on the
# warm machine), both archives written under $OUT. The run tool's timeout: LIMIT + 55.
#   LIMIT=530 bash benchmarks/gpu_baseline_pair.sh
# KCACHE=save returns the machine's kernel cache once, after both runs (each run saving it would race on $OUT/kcache.*).
# Both take the settings of the finished `conquer` stream (canonical14-conquer-std03-s0), so they share its theta and
# b (`--base-from`); `ewc` keeps the lambda both sweeps chose (benchmarks/results/ewc_lambda*/).
set -uo pipefail
SHARED="--stream canonical14 --seed 0 --save-interval 25 --base-init results/gpu/1d-cube-flat-base-s0/backbone.safetensors --base-iterations 300 --stage-init-std 0.3 --base-from results/gpu/canonical14-conquer-s0"
EWC="canonical14-ewc-lam0.01-std03-s0 --method ewc --ewc-lambda 0.01"
FINETUNE="canonical14-finetune-std03-s0 --method finetune"
export RUNS=${RUNS:-/tmp/gw/runs} LIMIT=${LIMIT:-530}
kcache=${KCACHE:-}; unset KCACHE
quiet() { grep -v "^Module \|solver iterations limit\|warn_overflow" || true; }  # Warp's and MuJoCo-Warp's chatter
log=$(mktemp)
# shellcheck disable=SC2086  # the argument strings split into words on purpose
bash benchmarks/gpu_stream.sh $EWC $SHARED > "$log" 2>&1 & pid=$!
# shellcheck disable=SC2086
bash benchmarks/gpu_stream.sh $FINETUNE $SHARED 2>&1 | quiet
wait $pid
quiet < "$log"
rm -f "$log"
if [ "$kcache" = save ]; then bash benchmarks/device_cache.sh save; fi
