#!/usr/bin/env bash
# The CPU demo stream (point-mini: 4 tasks, 40 adapter iterations each, 64 worlds, 32 evaluation episodes per entry,
# the shipped backbone) for Conquer and every baseline over seeds 0-2, in the same harness and budget, then one
# report over all runs (docs/cpu_streams.md, "CPU baselines"). About 5-11 min per run on 2 cores (scratch and multihead ~5 min),
# ~2.6 h for the 21 runs (stop 19); a run already finished is read back, an interrupted one resumes.
#   bash examples/point_mini_baselines.sh [RUNS_DIR] [REPORT_DIR]
# BUDGET=120 sets the adapter iterations per task (docs/cpu_streams.md, "CPU budget study": ~11 min per conquer run), METHODS and
# SEEDS choose a subset, e.g. BUDGET=120 METHODS="conquer scratch" bash examples/point_mini_baselines.sh runs/b120;
# STREAM picks another stream, e.g. the 14-task routing pair of docs/cpu_streams.md (~24-48 min per run on 2 cores):
#   STREAM=canonical14-point-mini METHODS="conquer random" SEEDS="0 1 2 3 4 5 6 7 8 9 10 11 12 13" bash examples/point_mini_baselines.sh runs/c14
set -euo pipefail
RUNS=${1:-runs/point-mini}; REPORT=${2:-$RUNS/report}
for s in ${SEEDS:-0 1 2}; do  # seed by seed: a cut-short sweep still has every method on its finished seeds
  for m in ${METHODS:-conquer finetune ewc scratch multihead random multitask}; do
    conquer stream --method "$m" --seed "$s" --device cpu ${BUDGET:+--budget "$BUDGET"} ${STREAM:+--stream "$STREAM"} \
      --out "$RUNS/$m-s$s" | tail -n 24
  done
done
conquer report "$RUNS" --out "$REPORT"
