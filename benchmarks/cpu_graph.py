"""Control-step time of `PushEnv` stepped eagerly (one Python Warp launch per kernel, ~500 per control step) and
replayed from a captured graph (`Simulator.step`, the default: Warp's CPU capture on CPU, a CUDA graph on GPU), same
task, seed and random actions, with a check that both give the same rewards and body states bit for bit and, where
they do not, the largest differences. `--repeat-eager` steps eagerly a second time, which tells a graph that differs
from eager stepping apart from eager stepping that differs from itself (on CUDA, contacts are accumulated with atomics).

    python benchmarks/cpu_graph.py --out benchmarks/results/cpu_graph.json       (--device cuda on a GPU)
"""

import argparse
import json
import os
import platform
import time

import torch

from conquer_rl.train import card_name
from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv


def run(task: str, worlds: int, steps: int, graph: bool, device: str,
        warmup: int = 5) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Rewards (steps, E, n) and final body states of `steps` random-action control steps; ms per step after
    `warmup` steps (the first one captures the graph)."""
    env = PushEnv(task, num_envs=worlds, device=device, seed=3, use_graph=graph, compile=False)
    env.reset()
    g = torch.Generator().manual_seed(0)
    rewards, t0 = [], None
    for i in range(steps):
        if i == warmup:
            t0 = time.perf_counter()
        a = torch.rand(worlds, env.num_robots, env.action_dim, generator=g).to(env.device) * 2 - 1
        rewards.append(env.step(a)[1].clone())
    if env.device.type == "cuda":
        torch.cuda.synchronize()
    ms = (time.perf_counter() - t0) / (steps - warmup) * 1e3
    return torch.stack(rewards), env.body_q.clone(), ms


def differences(r0: torch.Tensor, q0: torch.Tensor, r1: torch.Tensor, q1: torch.Tensor) -> dict:
    """Whether two runs' rewards and final body states (position m, quaternion) agree bit for bit, and their largest
    absolute differences."""
    return {"bit_identical": bool(torch.equal(r0, r1) and torch.equal(q0, q1)),
            "reward_max_abs_diff": float((r0 - r1).abs().max()), "body_q_max_abs_diff": float((q0 - q1).abs().max())}


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["1d-cube-flat-point-mini", "3d-tri-rough-point-mini",
                                                  "1d-cube-flat", "3d-cuboid-rough"])
    p.add_argument("--worlds", type=int, default=4)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--device", default="cpu")
    p.add_argument("--repeat-eager", action="store_true", help="also compare a second eager run with the first")
    p.add_argument("--out")
    args = p.parse_args()
    quiet_warp()
    card, rows = card_name(args.device), []
    for task in args.tasks:
        r0, q0, eager_ms = run(task, args.worlds, args.steps, False, args.device)
        r1, q1, graph_ms = run(task, args.worlds, args.steps, True, args.device)
        row = {"task": task, "device": card, "worlds": args.worlds, "steps": args.steps,
               "eager_ms_per_step": round(eager_ms, 2), "graph_ms_per_step": round(graph_ms, 2),
               "speedup": round(eager_ms / graph_ms, 2), **differences(r0, q0, r1, q1)}
        if args.repeat_eager:
            r2, q2, _ = run(task, args.worlds, args.steps, False, args.device)
            row["eager_repeat"] = differences(r0, q0, r2, q2)
        print("RESULT", json.dumps(row), flush=True)
        rows.append(row)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
                       "torch_threads": torch.get_num_threads(), "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
