"""Where the full env step's time goes on a GPU: torch.profiler over compiled `PushEnv` steps (random actions), with
the GPU's busy share (kernel time / wall) and the host time per step, so host-bound and GPU-bound overheads can be
told apart.

    python benchmarks/env_profile.py --device cuda --worlds 4096 --robots 1 --out benchmarks/results/env_profile.txt
"""

import argparse
import sys
import time

import torch
import warp as wp
from torch.profiler import ProfilerActivity, profile

from conquer_sim.env import PushEnv
from conquer_sim.tasks import make_task

TASK_FOR = {1: ("cube", (1.0, 1.0, 0.8), 5.0), 2: ("cuboid", (2.0, 1.0, 0.6), 20.0), 3: ("cuboid", (2.4, 1.2, 0.6), 30.0)}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda")
    p.add_argument("--worlds", type=int, default=4096)
    p.add_argument("--robots", type=int, default=1)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--out", default=None)
    a = p.parse_args()
    wp.config.quiet = True
    shape, size, mass = TASK_FOR[a.robots]
    env = PushEnv(make_task(a.robots, shape, size, mass, "flat"), num_envs=a.worlds, device=a.device)
    sync = torch.cuda.synchronize if env.device.type == "cuda" else (lambda: None)
    act = lambda: 0.5 * torch.randn(env.num_envs, env.num_robots, env.action_dim, device=env.device)  # noqa: E731
    env.reset()
    for _ in range(20):  # compile, capture the physics graph
        env.step(act())
    sync()
    lines = []
    # host time per step: the host enqueues steps without waiting (GPU work overlaps) until the queue fills
    t0 = time.perf_counter()
    for _ in range(a.steps):
        env.step(act())
    host = (time.perf_counter() - t0) / a.steps
    sync()
    wall = (time.perf_counter() - t0) / a.steps
    phys0 = time.perf_counter()
    for _ in range(a.steps):
        env.sim.step()
    sync()
    phys = (time.perf_counter() - phys0) / a.steps
    lines.append(f"{torch.cuda.get_device_name() if env.device.type == 'cuda' else 'cpu'}: {a.worlds} worlds x "
                 f"{a.robots} robots; env step {1e3 * wall:.3f} ms (host enqueue {1e3 * host:.3f} ms), physics graph "
                 f"alone {1e3 * phys:.3f} ms")
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if env.device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        t0 = time.perf_counter()
        for _ in range(a.steps):
            env.step(act())
        sync()
        pwall = time.perf_counter() - t0
    ev = prof.key_averages()
    gpu_us = sum(e.self_device_time_total for e in ev) if env.device.type == "cuda" else 0.0
    lines.append(f"profiled: wall {1e3 * pwall / a.steps:.3f} ms/step, GPU kernel time {gpu_us / 1e3 / a.steps:.3f} "
                 f"ms/step (busy {gpu_us / 1e6 / pwall:.0%})")
    key = "self_device_time_total" if env.device.type == "cuda" else "self_cpu_time_total"
    lines.append(ev.table(sort_by=key, row_limit=30, max_name_column_width=70))
    lines.append(ev.table(sort_by="self_cpu_time_total", row_limit=20, max_name_column_width=70))
    text = "\n".join(lines)
    print(text)
    if a.out:
        open(a.out, "w").write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
