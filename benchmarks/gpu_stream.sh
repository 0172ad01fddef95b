#!/usr/bin/env bash
# Resumable GPU call of `conquer stream` for the device tool (like gpu_train.sh): the stream directory lives in the
# repository under results/gpu/<NAME>; the call copies it under $OUT, continues the stream (an interrupted stage
# resumes from its last checkpoint), stops itself after LIMIT seconds and returns one archive (the SIGTERM of
# `timeout` ends a training stage after the iteration in flight, checkpointed: no finished iteration is lost; a
# process still running 45 s later is killed, so the archive is always written inside the call).
# Commit the extracted archive to results/gpu/<NAME> and call again until the stream is finished.
#   LIMIT=480 bash benchmarks/gpu_stream.sh NAME [conquer stream args...]
# The GPU image has sentence-transformers but not the MiniLM weights: stage with benchmarks/device_stage.sh and make
# every staging call (q1..qN, benchmarks/device_parts.sh, which also carries an earlier machine's kernel cache from
# .device-wheels/kc) before this one. KCACHE=save saves this machine's kernel cache after the stream (parts
# $OUT/kcache.*: put them in .device-wheels/kc and rerun device_parts.sh).
# RUNS=/tmp/gw/runs keeps the stream directory on the device machine between calls (while it stays warm, i.e. calls
# back to back): a later call continues from there instead of the repository's copy, so the work can be cut into
# short calls (LIMIT=150) that each return an archive, and a machine taken back mid-call loses only that call.
# What comes back is what the committed results need: stream.log holds one line per learning iteration
# (benchmarks/compact_log.py folds rsl-rl's console block; TensorBoard has every value) and only the unfinished stage
# keeps a checkpoint (a finished stage's skill is its output).
set -euo pipefail
# the staged packages (benchmarks/device_unpack.py writes env.sh; a call without them fails on `No module named rsl_rl`)
[ -f /tmp/gw/env.sh ] && source /tmp/gw/env.sh
NAME=$1; shift
# (under a lock: two streams may share one GPU, each started by this script at the same time)
$(command -v flock >/dev/null && echo flock /tmp/conquer-pip.lock) sh -c 'python3 -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 \
  || python3 -m pip install -q --no-deps -e .'
RUN="${RUNS:-$OUT}/$NAME"
LIMIT=${LIMIT:-480}
if [ -d "$RUN" ] && [ -n "${RUNS:-}" ]; then echo "continuing $RUN (kept on this machine by an earlier call)"
else mkdir -p "$RUN"; [ -d "results/gpu/$NAME" ] && cp -r "results/gpu/$NAME/." "$RUN/"; fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
before=$( ([ -f "$RUN/stream.log" ] && wc -l < "$RUN/stream.log") || echo 0)  # the log holds every earlier call's lines: show this call's only
# --time-limit: a stage trained too late for its evaluations to finish in this call leaves them to the next call
# (15 s less than LIMIT: the process starts and imports before the stream's clock starts)
timeout -k 45 "$LIMIT" python3 -m conquer_rl.cli stream --device cuda --out "$RUN" --time-limit "$((LIMIT - 15))" "$@" 2>&1 \
  | grep -v "^\s*(\|^\s*)$\|^Actor Model\|^Critic Model" | python3 benchmarks/compact_log.py >> "$RUN/stream.log" || true
tail -n +"$((before + 1))" "$RUN/stream.log" | grep -E "^\[(stream|eval|train)\]|^resuming|Error|error" | tail -30 \
  || true  # no match must not end the call before its archive is written
# what a resumed stream needs and the results keep, no more (the device tool returns a limited size, and the results
# are carried with every later call): benchmarks/compact_stream.py
python3 benchmarks/compact_stream.py "$RUN"
# one file from $OUT comes back only up to 16 MiB: the archive comes back in 15 MiB parts $NAME.tar.0, .1, ... (with
# KCACHE=save's parts at most 8 files and 64 MiB in all); here: cat <files_at>/$NAME.tar.* | tar xf - -C results/gpu/
tar cf - -C "$(dirname "$RUN")" "$NAME" | split -b 15M -d -a 1 - "$OUT/$NAME.tar."
[ -n "${RUNS:-}" ] || rm -rf "$RUN"
if [ "${KCACHE:-}" = save ]; then bash benchmarks/device_cache.sh save; fi
