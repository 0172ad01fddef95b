#!/usr/bin/env bash
# Resumable GPU training call for the device tool: trains (or resumes) a run kept under results/gpu/<NAME> in the
# repository, writing the live run directory under $OUT so a call cut off at its time limit still returns its last
# checkpoint and summary. Commit what comes back to results/gpu/<NAME>, then call again to continue.
#   bash benchmarks/gpu_train.sh NAME TOTAL_ITERATIONS [extra `conquer train` args...]
set -euo pipefail
# the staged packages (benchmarks/device_unpack.py writes env.sh; a call without them fails on `No module named rsl_rl`)
[ -f /tmp/gw/env.sh ] && source /tmp/gw/env.sh
NAME=$1; ITERS=$2; shift 2
python3 -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 || python3 -m pip install -q --no-deps -e .
RUN="$OUT/$NAME"
mkdir -p "$RUN"
LIMIT=${LIMIT:-400}  # seconds of training before the call stops itself and archives what it has
RESUME=""
if [ -f "results/gpu/$NAME/config.json" ]; then
  mkdir -p "$RUN" && cp -r "results/gpu/$NAME/." "$RUN/"
  RESUME="--resume"
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
before=$( ([ -f "$RUN/train.log" ] && wc -l < "$RUN/train.log") || echo 0)  # earlier calls' lines are not this call's
timeout "$LIMIT" python3 -m conquer_rl.cli train --device cuda --iterations "$ITERS" --out "$RUN" $RESUME "$@" 2>&1 \
  | grep -v "^\s*(\|^\s*)$\|^Actor Model\|^Critic Model" >> "$RUN/train.log" || true
tail -n +"$((before + 1))" "$RUN/train.log" | grep -E "^\[(eval|train)\]|resuming|Error|error" | tail -20 \
  || true  # no match (no evaluation) must not end the call before its archive
tail -n +"$((before + 1))" "$RUN/train.log" | tail -c 600
# one archive: the device tool returns a limited number of files per call
tar cf "$OUT/$NAME.tar" -C "$OUT" "$NAME" && rm -rf "$RUN"
