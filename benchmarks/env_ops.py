"""Torch ops per env step outside the physics (the launch-bound part on a GPU), eager and compiled, on any device.

    python benchmarks/env_ops.py --task 1d-cube-flat --worlds 8 --device cpu [--compile] [--out FILE.json]

Counts the top-level aten ops of one `PushEnv.step` with the physics step stubbed out (torch.profiler) and times
the steps with and without the physics; the op count, not the CPU time, is what transfers to a GPU, where each op
is one kernel launch.
"""

import argparse
import collections
import json
import sys
import time

import torch
import warp as wp
from torch.profiler import ProfilerActivity, profile

from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="1d-cube-flat")
    p.add_argument("--worlds", type=int, default=8)
    p.add_argument("--device", default="cpu")
    p.add_argument("--compile", action="store_true")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out")
    a = p.parse_args()
    quiet_warp()
    env = PushEnv(a.task, num_envs=a.worlds, device=a.device, compile=a.compile)
    act = torch.randn(env.num_envs, env.num_robots, env.action_dim, device=env.device) * 0.3
    for _ in range(3):
        env.step(act)
    physics, physics_s = env.sim.step, [0.0]

    def timed_physics():
        t = time.perf_counter()
        physics()
        wp.synchronize_device(env.sim.device)
        physics_s[0] += time.perf_counter() - t

    env.sim.step = timed_physics
    wp.synchronize_device(env.sim.device)
    t0 = time.perf_counter()
    for _ in range(a.steps):
        env.step(act)
    wp.synchronize_device(env.sim.device)
    total = (time.perf_counter() - t0) / a.steps
    env.sim.step = lambda: None
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        env.step(act)
    top = [e for e in prof.events() if e.cpu_parent is None]  # aten ops and compiled regions
    rep = {"task": env.spec.task_id, "worlds": a.worlds, "device": str(env.device), "compiled": a.compile,
           "top_level_ops_per_step": len(top), "step_ms": round(total * 1e3, 3),
           "physics_ms": round(physics_s[0] / a.steps * 1e3, 3),
           "most_common": collections.Counter(e.name for e in top).most_common(8)}
    print(json.dumps(rep))
    if a.out:
        json.dump(rep, open(a.out, "w"), indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
