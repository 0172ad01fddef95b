"""Cost of `Simulator.reset_worlds` on CPU per control step: with no world set in the mask (the common step, which
returns at once on CPU) and with one world set (the full path: MuJoCo's buffer reset, the joint-state writes and
forward kinematics, which an empty mask used to run too).

    python benchmarks/cpu_reset.py [--task 1d-cube-flat-point-mini] [--worlds 4] [--out FILE.json]
"""

import argparse
import json
import timeit

import torch

from conquer_rl.train import card_name
from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv


def ms_per_call(fn, calls: int = 500, repeats: int = 5) -> list[float]:
    """ms per call of `fn`, one figure per block of `calls` calls, after a warm-up block."""
    timeit.timeit(fn, number=20)
    return [round(t / calls * 1e3, 4) for t in timeit.repeat(fn, number=calls, repeat=repeats)]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="1d-cube-flat-point-mini")
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--out")
    a = p.parse_args()
    quiet_warp()
    env = PushEnv(a.task, num_envs=a.worlds, device="cpu", seed=3, compile=False)
    env.reset()
    sim = env.sim
    q, qd = sim._joint_q_t.clone(), sim._joint_qd_t.clone()  # reset to the current joint state
    one = torch.arange(a.worlds) == 0
    none = torch.zeros_like(one)
    row = {"task": a.task, "worlds": a.worlds, "device": card_name("cpu"),
           "empty_mask_ms": ms_per_call(lambda: sim.reset_worlds(none, joint_q=q, joint_qd=qd)),
           "one_world_ms": ms_per_call(lambda: sim.reset_worlds(one, joint_q=q, joint_qd=qd))}
    print("RESULT", json.dumps(row), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(row, f, indent=1)


if __name__ == "__main__":
    main()
