"""Where the full env step's time goes on a GPU: torch.profiler over compiled `PushEnv` steps (random actions), with
the GPU's busy share (kernel time / wall) and the host time per step, so host-bound and GPU-bound overheads can be
told apart. `--policy` profiles a training rollout step instead (rsl-rl's act + env step + storage + bookkeeping,
compiled SAG actor and team critic), the collection half of a training iteration.

    python benchmarks/env_profile.py --device cuda --worlds 4096 --robots 1 [--policy] --out benchmarks/results/x.txt
"""

import argparse
import sys
import tempfile
import time

import torch
from torch.profiler import ProfilerActivity, profile

from conquer_rl.train import card_name
from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv
from conquer_sim.tasks import make_task
from env_throughput import TASK_FOR  # the same scenes as the env throughput benchmark


def random_step(env):
    env.reset()
    return lambda: env.step(0.5 * torch.randn(env.num_envs, env.num_robots, env.action_dim, device=env.device))


def rollout_step(env):
    """One step of rsl-rl's collection loop (`OnPolicyRunner.learn`) over `env` with the training networks."""
    from conquer_rl.mappo import ConquerRunner, MappoConfig, train_cfg
    from conquer_rl.train import compile_networks, use_tf32
    from conquer_sim.rsl import RslPushEnv

    use_tf32(str(env.device))
    view = RslPushEnv(env)
    cfg = MappoConfig()
    runner = ConquerRunner(view, train_cfg(env.embodiment.name, view.layout, "base", cfg), device=str(env.device),
                           log_dir=tempfile.mkdtemp())  # a writer, so the episode bookkeeping runs as in training
    if env.device.type == "cuda":
        compile_networks(runner.actor, runner.critic, view.get_observations(),
                         cfg.num_steps_per_env * view.num_envs // cfg.num_mini_batches)
    state = {"obs": view.get_observations()}
    runner.alg.train_mode()

    def step():
        with torch.inference_mode():
            if runner.alg.storage.step >= runner.alg.storage.num_transitions_per_env:
                runner.alg.storage.clear()
            obs, rew, dones, extras = view.step(runner.alg.act(state["obs"]))
            runner.alg.process_env_step(obs, rew, dones, extras)
            runner.logger.process_env_step(rew, dones, extras)
            state["obs"] = obs

    return step


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda")
    p.add_argument("--worlds", type=int, default=4096)
    p.add_argument("--robots", type=int, default=1)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--policy", action="store_true", help="profile rollout steps of a training runner")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    quiet_warp()
    shape, size, mass = TASK_FOR[a.robots]
    env = PushEnv(make_task(a.robots, shape, size, mass, "flat"), num_envs=a.worlds, device=a.device,
                  check_actions="deferred")  # as training builds its envs: no host sync per step
    sync = torch.cuda.synchronize if env.device.type == "cuda" else (lambda: None)
    step = rollout_step(env) if a.policy else random_step(env)
    for _ in range(20):  # compile, capture the physics graph
        step()
    sync()
    lines = []
    # host time per step: the host enqueues steps without waiting (GPU work overlaps) until the queue fills
    t0 = time.perf_counter()
    for _ in range(a.steps):
        step()
    host = (time.perf_counter() - t0) / a.steps
    sync()
    wall = (time.perf_counter() - t0) / a.steps
    phys0 = time.perf_counter()
    for _ in range(a.steps):
        env.sim.step()
    sync()
    phys = (time.perf_counter() - phys0) / a.steps
    lines.append(f"{card_name(str(env.device))}: {a.worlds} worlds x "
                 f"{a.robots} robots; {'rollout' if a.policy else 'env'} step {1e3 * wall:.3f} ms (host enqueue "
                 f"{1e3 * host:.3f} ms), physics graph alone {1e3 * phys:.3f} ms")
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if env.device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        t0 = time.perf_counter()
        for _ in range(a.steps):
            step()
        sync()
        pwall = time.perf_counter() - t0
    ev = prof.key_averages()
    gpu_us = sum(e.self_device_time_total for e in ev) if env.device.type == "cuda" else 0.0
    lines.append(f"profiled: wall {1e3 * pwall / a.steps:.3f} ms/step, GPU kernel time {gpu_us / 1e3 / a.steps:.3f} "
                 f"ms/step (busy {gpu_us / 1e6 / pwall:.0%})")
    key = "self_device_time_total" if env.device.type == "cuda" else "self_cpu_time_total"
    # 60 rows: every env kernel, not only the solver's
    lines.append(ev.table(sort_by=key, row_limit=60, max_name_column_width=90))
    lines.append(ev.table(sort_by="self_cpu_time_total", row_limit=20, max_name_column_width=70))
    text = "\n".join(lines)
    print(text)
    if a.out:
        open(a.out, "w").write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
