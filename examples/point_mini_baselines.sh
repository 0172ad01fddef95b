#!/usr/bin/env bash
# The CPU demo stream (point-mini: 4 tasks, 40 adapter iterations each, 64 worlds, 32 evaluation episodes per entry,
# the shipped backbone) for Conquer over seeds 0-2, fine-tune and EWC over seeds 0-1 and the other baselines over
# seed 0, in the same harness and budget, then one report over all runs (README "CPU baselines"). About 7 min per
# run on 2 cores (scratch and multihead ~5 min), ~75 min in all; a run already finished is read back, an
# interrupted one resumes.
#   bash examples/point_mini_baselines.sh [RUNS_DIR] [REPORT_DIR]
set -euo pipefail
RUNS=${1:-runs/point-mini}; REPORT=${2:-$RUNS/report}
for ms in conquer:0 conquer:1 conquer:2 finetune:0 finetune:1 ewc:0 ewc:1 scratch:0 multihead:0 random:0 multitask:0; do
  m=${ms%:*}; s=${ms#*:}
  conquer stream --method "$m" --seed "$s" --device cpu --out "$RUNS/$m-s$s" | tail -12
done
conquer report "$RUNS" --out "$REPORT"
