"""`conquer render`: side-oblique and top PNGs of one world of a task, optionally a rollout GIF.

    conquer render --task ID [--world 0] [--out DIR] [--steps N] [--gif] [--policy zero|push] [--skill FILE]
                   [--backbone FILE] [--device cpu|cuda] [--width 320] [--height 240] [--seed 0] [--view top|side|both]

The views are rendered after `--steps` control steps of the chosen policy (zero actions by default; `push` is the
scripted point-embodiment pusher, zero actions for the Go2; `--skill` a trained skill through `train.load_policy`).
`--gif` also writes `rollout.gif` of those steps. `register(subparsers)` adds the command; heavy imports (torch,
Newton, Warp) happen inside `run`.
"""

from __future__ import annotations

import argparse
import json


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("render", help="PNG views (side-oblique, top) of a task's world; rollout GIF",
                              description="Render a world of a task with Newton's ray-traced camera sensor.")
    p.add_argument("--task", required=True, help="task id (see `conquer tasks`)")
    p.add_argument("--world", type=int, default=0, help="which world to render (default 0)")
    p.add_argument("--num-envs", type=int, default=None, help="worlds to simulate (default: max(world + 1, 1))")
    p.add_argument("--out", default="renders", help="output directory (default: renders)")
    p.add_argument("--steps", type=int, default=0, help="control steps to run before the PNGs (and in the GIF)")
    p.add_argument("--gif", action="store_true", help="also write rollout.gif over --steps (default 150 if 0)")
    p.add_argument("--every", type=int, default=5, help="GIF frame every N control steps (default 5)")
    p.add_argument("--view", choices=("top", "side", "both"), default="both", help="GIF view (default both)")
    p.add_argument("--policy", choices=("zero", "push"), default="zero",
                   help="zero actions or the scripted point pusher (ignored with --skill)")
    p.add_argument("--skill", default=None, help="skill artifact (.safetensors) to roll out")
    p.add_argument("--backbone", default=None, help="backbone artifact (default: beside the skill)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)
    return p


def _policy(args, env):
    import torch

    from conquer_sim import render

    if args.skill:
        from .train import load_policy

        net = load_policy(args.skill, args.task, args.backbone, str(env.device)).merged_net().to(env.device)
        E, n = env.num_envs, env.num_robots

        def skill(obs):
            with torch.no_grad():
                return net(obs["policy"].reshape(E * n, -1)).reshape(E, n, -1)
        return skill
    if args.policy == "push" and env.spec.embodiment == "point":
        return lambda obs: render.scripted_push(env)
    return lambda obs: env.zero_actions()


def run(args) -> int:
    import time
    from pathlib import Path

    from PIL import Image

    from conquer_sim import quiet_warp, render
    from conquer_sim.env import PushEnv

    quiet_warp()  # Warp's banner and module-load lines would come before the JSON result on stdout
    if args.world < 0:
        raise SystemExit(f"--world {args.world}: must be >= 0")
    env = PushEnv(args.task, num_envs=args.num_envs or args.world + 1, device=args.device, seed=args.seed)
    if args.world >= env.num_envs:
        raise SystemExit(f"--world {args.world}: the env has {env.num_envs} worlds")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = _policy(args, env)
    result = {"task": args.task, "world": args.world, "device": str(env.device)}
    if args.gif:
        steps = args.steps or 150
        t0 = time.perf_counter()
        gif = render.record_rollout(env, policy, steps, out / "rollout.gif", world=args.world, every=args.every,
                                    view=args.view, width=args.width, height=args.height)
        result.update(gif=str(gif), gif_steps=steps, gif_s=round(time.perf_counter() - t0, 2))
    else:
        obs = env.reset()
        for _ in range(args.steps):
            obs, *_ = env.step(policy(obs))
    t0 = time.perf_counter()
    imgs = render.render_views(env, args.world, args.width, args.height)
    result["render_s"] = round(time.perf_counter() - t0, 3)
    for view, img in imgs.items():
        path = out / f"{view}.png"
        Image.fromarray(img).save(path)
        result[view] = str(path)
    print(json.dumps(result, indent=2))
    return 0
