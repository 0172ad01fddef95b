#!/usr/bin/env bash
# Resumable GPU call of `conquer stream` for the device tool (like gpu_train.sh): the stream directory lives in the
# repository under results/gpu/<NAME>; the call copies it under $OUT, continues the stream (an interrupted stage
# resumes from its last checkpoint), stops itself after LIMIT seconds and returns one archive. Commit the extracted
# archive to results/gpu/<NAME> and call again until the stream is finished.
#   LIMIT=480 bash benchmarks/gpu_stream.sh NAME [conquer stream args...]
# The GPU image has sentence-transformers but not the MiniLM weights: stage with benchmarks/device_stage.sh and make
# all five staging calls (q1..q5, benchmarks/device_parts.sh) before this one. A carried .device-wheels/kc (kernel
# cache of an earlier machine, benchmarks/device_cache.sh) is restored first; KCACHE=save saves this machine's after
# the stream (parts $OUT/kcache.*).
set -euo pipefail
NAME=$1; shift
python3 -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 || python3 -m pip install -q --no-deps -e .
RUN="$OUT/$NAME"
[ -d .device-wheels/kc ] && bash benchmarks/device_cache.sh restore .device-wheels/kc
mkdir -p "$RUN"
LIMIT=${LIMIT:-480}
[ -d "results/gpu/$NAME" ] && cp -r "results/gpu/$NAME/." "$RUN/"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
timeout "$LIMIT" python3 -m conquer_rl.cli stream --device cuda --out "$RUN" "$@" 2>&1 \
  | grep -v "^\s*(\|^\s*)$\|^Actor Model\|^Critic Model" >> "$RUN/stream.log" || true
grep -E "^\[stream\]|Error|error" "$RUN/stream.log" | tail -20 || true  # no match must not end the call before its archive is written
# keep the newest checkpoint of each run (the device tool returns a limited size and number of files)
python3 - "$RUN" <<'PY'
import pathlib, re, sys
for d in {p.parent for p in pathlib.Path(sys.argv[1]).rglob("model_*.pt")}:
    cks = sorted(d.glob("model_*.pt"), key=lambda p: int(re.findall(r"\d+", p.name)[0]))
    for p in cks[:-1]:
        p.unlink()
PY
tar cf "$OUT/$NAME.tar" -C "$OUT" "$NAME" && rm -rf "$RUN"
if [ "${KCACHE:-}" = save ]; then bash benchmarks/device_cache.sh save; fi
