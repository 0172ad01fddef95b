#!/usr/bin/env bash
# Learn one skill on the CPU: a LoRA + LocHead adapter for a point-robot task on the frozen backbone that ships with
# the package, then its held-out success rate next to the backbone's zero-shot one, and a TorchScript/ONNX export.
#   bash examples/skill_on_shipped_backbone.sh [TASK] [ITERATIONS] [OUT]      (defaults: 1d-tri-flat-point-mini 30)
set -euo pipefail
TASK=${1:-1d-tri-flat-point-mini}; ITERS=${2:-30}; OUT=${3:-runs/example-skill}
THETA=$(python3 -c "from conquer_rl.pretrained import POINT_MINI_BACKBONE as p; print(p)")
EPISODES=${EPISODES:-32}; ENVS=${ENVS:-64}
rm -rf "$OUT"
mkdir -p "$OUT"
# the backbone's own LocHead is the zero-shot policy (a fresh adapter: LoRA B = 0, a copy of the base head)
conquer train --task "$TASK" --backbone "$THETA" --mode adapter --iterations 0 --eval-episodes 0 --out "$OUT/zero-shot" >/dev/null
echo "zero-shot (the backbone's own LocHead):"
conquer eval --skill "$OUT/zero-shot/skill.safetensors" --task "$TASK" --episodes "$EPISODES"
echo "training a LoRA + LocHead adapter for $ITERS iterations on $ENVS worlds (TensorBoard: $OUT/adapter) ..."
conquer train --task "$TASK" --backbone "$THETA" --mode adapter --iterations "$ITERS" --num-envs "$ENVS" \
  --rollout 24 --lr 1e-3 --eval-episodes 0 --out "$OUT/adapter" >/dev/null
echo "after training:"
conquer eval --skill "$OUT/adapter/skill.safetensors" --task "$TASK" --episodes "$EPISODES"
echo "exported (TorchScript and ONNX, max |difference| against torch):"
conquer export --skill "$OUT/adapter/skill.safetensors" --task "$TASK" --out "$OUT/export" | grep -E "max_abs|policy"
