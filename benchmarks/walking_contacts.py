"""Contacts per world and overflow bits while a trained skill walks and pushes (the sizes nconmax must hold, which
standing robots do not show).

    python benchmarks/walking_contacts.py --task 1d-cube-rough --worlds 32 --steps 1000
    python benchmarks/walking_contacts.py --task 3d-tri-rough --worlds 16 \
        --skill results/gpu/canonical14-conquer-s0/stages/base/skill.safetensors

Stop 18, CPU (2 cores), 2 cm pair gap, 1000 control steps: 1d-cube-rough with the 1d-cube-flat skill, 32 worlds,
mean 13.9 and at most 35 contacts in a world (nconmax 128), 6 world-steps with the line-search limit bit, no
buffer overflow; 3d-tri-rough with the stream's base skill, 16 worlds, mean 45.9 and at most 85 (nconmax 224), no
bits set. Stop 21, with Newton's contact reduction off (the default since): 1d-cube-rough mean 17.8, at most 51
(5 world-steps at the line-search limit); 3d-tri-rough mean 57.6, at most 96 (1); no buffer overflow.
"""

import argparse
import time

import torch

from conquer_rl.train import load_policy
from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="1d-cube-rough")
    ap.add_argument("--worlds", type=int, default=32)
    ap.add_argument("--steps", type=int, default=1000, help="control steps")
    ap.add_argument("--skill", default="results/gpu/1d-cube-flat-base-s0/skill.safetensors")
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    quiet_warp()
    env = PushEnv(a.task, num_envs=a.worlds, device=a.device, seed=3, compile=False)
    policy = load_policy(a.skill, a.task, device=a.device).merged_net()
    sim = env.sim
    shape_world = sim.view(sim.model.shape_world).long()
    E, n = env.num_envs, env.num_robots
    obs = env.reset()
    most = total = overflow_steps = limit_steps = 0
    t0 = time.perf_counter()
    for _ in range(a.steps):
        with torch.no_grad():
            obs, *_ = env.step(policy(obs["policy"].reshape(E * n, -1)).reshape(E, n, -1))
        c = int(sim.contacts.rigid_contact_count.numpy()[0])
        pair = sim.view(sim.contacts.rigid_contact_shape0)[:c].long(), sim.view(sim.contacts.rigid_contact_shape1)[:c].long()
        per_world = torch.bincount(torch.maximum(shape_world[pair[0]], shape_world[pair[1]]), minlength=E)
        most, total = max(most, int(per_world.max())), total + c
        overflowed, at_limit = sim.overflowed_worlds()
        overflow_steps, limit_steps = overflow_steps + int(overflowed.sum()), limit_steps + int(at_limit.sum())
    print(f"{a.task}: {E} worlds x {a.steps} control steps, nconmax {sim.nconmax}: contacts per world mean "
          f"{total / a.steps / E:.1f}, most {most}; overflow world-steps {overflow_steps}, solver-limit world-steps "
          f"{limit_steps}; {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
