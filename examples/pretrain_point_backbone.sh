#!/usr/bin/env bash
# Reproduce the point-robot backbone that ships in conquer_rl/pretrained/ (the CPU demo's theta): base training on
# the point-mini mix of 1, 2 and 3 robots with the CPU point settings (24-step rollouts, lr 1e-3), evaluated every
# 50 iterations; re-running the same command resumes. Then copy it in with its provenance:
#   bash examples/pretrain_point_backbone.sh [ITERATIONS] [OUT] && python3 examples/ship_backbone.py OUT
set -euo pipefail
ITERS=${1:-400}; OUT=${2:-runs/point-mini-base}
RESUME=(); [ -f "$OUT/config.json" ] && RESUME=(--resume)
conquer train --mode base --task 1d-cube-flat-point-mini --task 2d-cuboid-flat-point-mini \
  --task 3d-cuboid-flat-point-mini --num-envs 64 --rollout 24 --lr 1e-3 --iterations "$ITERS" --eval-every 50 \
  --eval-episodes 32 --save-interval 50 --seed 0 --out "$OUT" "${RESUME[@]}"
