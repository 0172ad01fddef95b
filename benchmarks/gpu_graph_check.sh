#!/usr/bin/env bash
# One device call for the CUDA-graphed PPO step (issue 4): its CUDA tests, then 1d-cube-flat end to end (4096
# worlds, base mode, 30 iterations in two 15-iteration chunks; the second chunk is the steady state) with the graphed
# step and, as the baseline on the same machine, without it; then the update alone (learner_throughput.py) and a
# profile of the collection's rollout step (env_profile.py --policy: act, env step, storage, bookkeeping). A fresh
# machine compiles Warp and Inductor kernels for the first run (~2-3 min; the second reuses them).
#   bash benchmarks/gpu_graph_check.sh        (after staging: source /tmp/gw/env.sh first)
set -uo pipefail
python3 -m pip install -q --no-deps -e . >/dev/null 2>&1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/card.txt"
python3 -m pytest -q -p no:cacheprovider tests/test_train.py -k "cuda_graph or buffer_pins" 2>&1 | tail -4 \
  | tee "$OUT/graph_test.txt"
for G in cuda-graph no-cuda-graph; do
  LIMIT=${TRAIN_LIMIT:-240} bash benchmarks/gpu_train.sh "1d-cube-flat-throughput-s11-$G" 30 --task 1d-cube-flat \
    --mode base --num-envs 4096 --eval-every 15 --eval-episodes 0 --save-interval 15 "--$G" | tail -3
done
timeout "${LEARN_LIMIT:-120}" python3 benchmarks/learner_throughput.py --device cuda --worlds 4096 --robots 1 3 \
  --algos conquer --compile on --graph both --updates 5 --out "$OUT/learn_graph.json" 2>&1 | grep RESULT
timeout "${PROFILE_LIMIT:-120}" python3 benchmarks/env_profile.py --device cuda --worlds 4096 --robots 1 --policy \
  --out "$OUT/rollout_profile_r1.txt" 2>&1 | tail -5
