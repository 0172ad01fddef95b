"""Full env step throughput (random actions; observations, rewards, terminations and resets included) next to the
physics-only throughput of the same scene in the same process, on one device, twice: held at the default pose
(`physics_only_steps_per_s`, `conquer check-env`'s figure) and driven by the same random actions from the same reset
(`physics_same_actions_steps_per_s`: the env's physics half alone, in the full step's state distribution).

    python benchmarks/env_throughput.py --device cuda --worlds 4096 --robots 1 2 3 --out benchmarks/results/env.json

`--compile both` (default) times the env with its observation/reward terms eager and through `torch.compile`.
`--check-actions deferred` (default) is the training configuration (`conquer_rl.train` builds its envs so): NaN
actions are counted on the device, no host round trip per step. `raise` is `PushEnv`'s default for interactive use:
one `bool(isfinite(actions).all())` per step, a host sync that drains the GPU queue every step. The host syncs torch
sees inside 20 timed-configuration steps are counted (`torch.cuda.set_sync_debug_mode`) and reported per step.
"""

import argparse
import json
import os
import sys
import time

import torch
import warp as wp

from conquer_sim import quiet_warp
from conquer_sim.check import hold_pose
from conquer_sim.env import PushEnv
from conquer_sim.tasks import make_task
from cuda_syncs import count_host_syncs

TASK_FOR = {1: ("cube", (1.0, 1.0, 0.8), 5.0), 2: ("cuboid", (2.0, 1.0, 0.6), 20.0), 3: ("cuboid", (2.4, 1.2, 0.6), 30.0)}


def host_syncs_per_step(env, acts, steps: int = 20) -> float:
    """Host synchronisations torch reports per `env.step` (`Simulator.step` itself has none)."""
    def run():
        for k in range(steps):
            env.step(acts[k % len(acts)])

    syncs = count_host_syncs(run)
    wp.synchronize_device(env.sim.device)
    return syncs / steps


def physics_under_actions(env, acts, steps: int) -> float:
    """Control steps/s of the env's physics half alone (`PushEnv._actuate`: action check and targets, one decimated
    physics step) under the benchmark's random actions from a fresh reset, with the full step's warm-up: the physics
    in the full step's own state distribution, without observations, rewards, terminations or resets. Held at the
    default pose (`hold_pose`) the physics is cheaper: 3.43 against 4.997 ms per control step on an H100 (4096
    worlds, 1 robot; the second figure from `env_profile.py` after random-action steps)."""
    env.reset()
    for k in range(40):  # on CUDA the full step is timed after 20 warm-up and 20 sync-counting steps
        env._actuate(acts[k % len(acts)])
    wp.synchronize_device(env.sim.device)
    t0 = time.perf_counter()
    for k in range(steps):
        env._actuate(acts[k % len(acts)])
    wp.synchronize_device(env.sim.device)
    return steps * env.num_envs / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda")
    p.add_argument("--worlds", type=int, default=4096)
    p.add_argument("--robots", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--terrain", default="flat")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--out", default=None)
    p.add_argument("--compile", choices=["on", "off", "both"], default="both")
    p.add_argument("--check-actions", choices=["deferred", "raise"], nargs="+", default=["deferred"])
    a = p.parse_args()
    quiet_warp()
    results = []
    for r in a.robots:
        shape, size, mass = TASK_FOR[r]
        spec = make_task(r, shape, size, mass, a.terrain)
        phys = hold_pose(spec, a.worlds, 1.0, a.device, timed_steps=a.steps)
        for compiled, check in [(c, k) for c in {"on": [True], "off": [False], "both": [False, True]}[a.compile]
                                for k in a.check_actions]:
            env = PushEnv(spec, num_envs=a.worlds, device=a.device, compile=compiled,
                          check_actions=True if check == "raise" else "deferred")
            g = torch.Generator(device=env.device).manual_seed(0)
            acts = [torch.randn(env.num_envs, env.num_robots, env.action_dim, generator=g, device=env.device) * 0.3
                    for _ in range(8)]
            t0 = time.perf_counter()
            for k in range(20):  # warm-up: graph capture, compilation, caches
                env.step(acts[k % 8])
            wp.synchronize_device(env.sim.device)
            warmup_s = time.perf_counter() - t0
            syncs = host_syncs_per_step(env, acts) if env.device.type == "cuda" else None
            t0 = time.perf_counter()
            for k in range(a.steps):
                env.step(acts[k % 8])
            wp.synchronize_device(env.sim.device)
            dt = time.perf_counter() - t0
            rate = a.steps * a.worlds / dt
            same = physics_under_actions(env, acts, a.steps)
            rep = {"task": spec.task_id, "num_robots": r, "num_envs": a.worlds, "terrain": a.terrain,
                   "device": str(env.device), "device_name": phys["device_name"], "compiled": compiled,
                   "check_actions": check, "host_syncs_per_step": syncs,
                   "warmup_s": round(warmup_s, 1), "steps": a.steps, "step_ms": round(dt / a.steps * 1e3, 3),
                   "env_steps_per_s": round(rate, 1), "robot_steps_per_s": round(rate * r, 1),
                   "physics_only_steps_per_s": phys["control_steps_per_s"],
                   "ratio_to_physics": round(rate / phys["control_steps_per_s"], 3),
                   "physics_same_actions_steps_per_s": round(same, 1),
                   "ratio_to_physics_same_actions": round(rate / same, 3),
                   "nan_resets": int(env.nan_resets), "episodes_done": int(env.episodes_done)}
            print("RESULT", json.dumps(rep), flush=True)
            results.append(rep)
            if a.out:
                os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
                json.dump({"benchmark": "env_throughput", "results": results}, open(a.out, "w"), indent=1)
            del env
    return 0


if __name__ == "__main__":
    sys.exit(main())
