"""The `conquer` command. Thin: parses arguments and calls the packages; heavy imports happen inside commands."""

from __future__ import annotations

import argparse
import json
import sys


def _cmd_tasks(args) -> int:
    from conquer_sim.tasks import list_tasks

    specs = list_tasks(canonical_only=args.canonical)
    if args.json:
        print(json.dumps([s.to_dict() for s in specs], indent=1))
        return 0
    print(f"{'task id':28s} {'emb':5s} {'n':>1s} {'object':9s} {'size (m)':16s} {'kg':>5s} {'terrain':7s} {'envs':>5s}")
    for s in specs:
        size = "x".join(f"{v:g}" for v in s.object.size)
        print(f"{s.task_id:28s} {s.embodiment:5s} {s.num_robots:1d} {s.object.shape:9s} {size:16s} "
              f"{s.object.mass:5g} {s.terrain.kind:7s} {s.default_num_envs:5d}")
    print(f"\n{len(specs)} tasks; variants: '<n>d-<cube|cuboid|tri>-<flat|rough>[-LxWxH][-<kg>kg][-point]'")
    return 0


def _cmd_check_env(args) -> int:
    from conquer_sim.tasks import get_task

    spec = get_task(args.task)  # fail fast on a bad id, before Warp starts
    from conquer_sim.check import hold_pose

    report = hold_pose(spec, args.num_envs, args.seconds, args.device)
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        width = max(len(k) for k in report)
        for k, v in report.items():
            print(f"{k:{width}s}  {v}")
    ok = report["nan_resets"] == 0 and (spec.embodiment != "go2" or report["base_height_min"] > 0.15)
    if not ok:
        print("check-env: FAILED (NaN resets or a collapsed robot)", file=sys.stderr)
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="conquer", description="Conquer on Newton: multi-Go2 push-to-goal skills.")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("tasks", help="list the task registry")
    t.add_argument("--json", action="store_true", help="print the full specs as JSON")
    t.add_argument("--canonical", action="store_true", help="only the paper's 14 tasks")
    t.set_defaults(func=_cmd_tasks)

    c = sub.add_parser("check-env", help="build a task's scene, hold the default pose, report physics health and speed")
    c.add_argument("--task", default="1d-cube-flat", help="task id (see `conquer tasks`)")
    c.add_argument("--num-envs", type=int, default=4, help="parallel worlds")
    c.add_argument("--seconds", type=float, default=2.0, help="simulated time (s)")
    c.add_argument("--device", default="cpu", help="'cpu' or 'cuda' (or 'cuda:N')")
    c.add_argument("--json", action="store_true", help="print the report as JSON")
    c.set_defaults(func=_cmd_check_env)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyError as e:  # unknown task ids carry their close matches
        print(f"conquer: {e.args[0]}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
