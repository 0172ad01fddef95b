"""A tour of one push task: its spec, its SAG observation tokens, and a few random steps with the reward terms.

    python examples/env_tour.py                                  # 2d-cuboid-flat, 4 worlds, CPU
    python examples/env_tour.py --task 3d-tri-rough --num-envs 8 --steps 100 --device cuda
"""

import argparse

import torch

from conquer_sim.env import PushEnv
from conquer_sim.tasks import get_task


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="2d-cuboid-flat", help="task id (`conquer tasks` lists them)")
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--steps", type=int, default=25, help="control steps (50 Hz)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args()

    spec = get_task(args.task)
    print(f"{spec.task_id}: {spec.instruction}")
    print(f"  {spec.num_robots} x {spec.embodiment}, {spec.object.shape} {spec.object.size} m, {spec.object.mass} kg, "
          f"{spec.terrain.kind} terrain, {spec.episode_length_s} s episodes")
    env = PushEnv(spec, num_envs=args.num_envs, device=args.device, seed=0)
    obs = env.reset()
    for name, t in obs.items():
        print(f"  obs[{name!r}]: {tuple(t.shape)}")  # policy = [self; allies; goal] per robot, team = critic state
    total = torch.zeros(env.num_envs, env.num_robots, device=env.device)
    for _ in range(args.steps):
        actions = torch.rand(env.num_envs, env.num_robots, env.action_dim, device=env.device) * 2 - 1
        obs, reward, terminated, truncated, info = env.step(actions)
        total += reward
    terms = {k: float(v.mean()) for k, v in info["reward_terms"].items()}
    print(f"  {args.steps} random steps: mean return per robot {float(total.mean()):+.4f}")
    print("  last step's reward terms (weight x dt, world mean): "
          + ", ".join(f"{k} {v:+.5f}" for k, v in terms.items() if v))
    print(f"  episodes ended: {int(env.episodes_done)}, NaN resets: {int(env.nan_resets)}")
    env.close()


if __name__ == "__main__":
    main()
