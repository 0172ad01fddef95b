"""Compiled vs eager env: the same steps (with resets) through `torch.compile`d and eager post-physics code must give
the same observations, rewards and terminations, up to float reassociation. Runs on CPU (Inductor's C++ backend,
needs a C compiler) or CUDA (Triton).

    python benchmarks/env_compile_check.py --task 2d-cuboid-flat --worlds 4 --steps 30 --device cpu
"""

import argparse
import json
import sys
import time

import torch

from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="2d-cuboid-flat")
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--episode-steps", type=int, default=7, help="short episodes, so resets happen in the check")
    p.add_argument("--device", default="cpu")
    a = p.parse_args()
    quiet_warp()
    t0 = time.perf_counter()
    eager, compiled = (PushEnv(a.task, num_envs=a.worlds, device=a.device, compile=c) for c in (False, True))
    for e in (eager, compiled):
        e.max_episode_steps = a.episode_steps
    g = torch.Generator(device=eager.device).manual_seed(0)
    worst = {"obs": 0.0, "reward": 0.0}
    for _ in range(a.steps):
        act = torch.randn(a.worlds, eager.num_robots, eager.action_dim, generator=g, device=eager.device) * 0.5
        (o0, r0, te0, tr0, _), (o1, r1, te1, tr1, _) = eager.step(act), compiled.step(act)
        worst["obs"] = max(worst["obs"], max(float((o0[k] - o1[k]).abs().max()) for k in o0))
        worst["reward"] = max(worst["reward"], float((r0 - r1).abs().max()))
        if not (torch.equal(te0, te1) and torch.equal(tr0, tr1)):
            raise SystemExit("terminations differ between compiled and eager")
    rep = {"task": eager.spec.task_id, "device": str(eager.device), "steps": a.steps,
           "episodes": int(eager.episodes_done), "episodes_compiled": int(compiled.episodes_done),
           "max_abs_obs_diff": worst["obs"], "max_abs_reward_diff": worst["reward"],
           "wall_s": round(time.perf_counter() - t0, 1)}
    print(json.dumps(rep))
    ok = rep["episodes"] == rep["episodes_compiled"] and worst["obs"] < 1e-3 and worst["reward"] < 1e-4
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
