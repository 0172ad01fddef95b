"""The `conquer` command. Thin: parses arguments and calls the packages; heavy imports happen inside commands."""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import sys

from conquer_sim import quiet_warp

from .pretrained import POINT_MINI_BACKBONE

POINT_DEMO_BUDGET = 40
"""MAPPO iterations per task of the CPU demo stream (point-mini)."""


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
    quiet_warp()  # Warp's module-load lines would interleave with the report (`--json` must parse)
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


def _cmd_train(args) -> int:
    from .mappo import MappoConfig
    from .train import BASE_MIX, TrainConfig, train

    quiet_warp()
    mode = args.mode or ("adapter" if args.backbone else "base")
    tasks = tuple(args.task) if args.task else (BASE_MIX if mode == "base" else None)
    if not tasks:
        print("conquer train: --task is required unless --mode base (which defaults to the mix "
              f"{', '.join(BASE_MIX)})", file=sys.stderr)
        return 2
    mappo = MappoConfig(save_interval=args.save_interval, cuda_graph=args.cuda_graph)
    if args.rollout:
        mappo = mappo.replace(num_steps_per_env=args.rollout)
    if args.lr:
        mappo = mappo.replace(learning_rate=args.lr)
    cfg = TrainConfig(tasks=tasks, mode=mode, num_envs=args.num_envs, iterations=args.iterations, seed=args.seed,
                      device=args.device, backbone=args.backbone, init_skill=args.init, eval_every=args.eval_every,
                      eval_episodes=args.eval_episodes, eval_initial=args.eval_initial, init_std=args.init_std, mappo=mappo)
    out = args.out or f"runs/{'+'.join(tasks)}-{mode}-s{args.seed}"
    summary = train(cfg, out, resume=args.resume, compile=args.compile)
    keys = ("task", "mode", "card", "iterations", "env_steps", "env_steps_per_s", "collect_share", "final_sr",
            "wall_s", "backbone_hash")
    print(json.dumps({k: summary.get(k) for k in keys}, indent=1))
    print(f"run directory: {out}  (skill: {out}/skill.safetensors; TensorBoard: tensorboard --logdir {out})")
    return 0


def _cmd_eval(args) -> int:
    from .train import evaluate_skill

    quiet_warp()
    r = evaluate_skill(args.skill, args.task, args.episodes, args.device, args.seed, args.backbone,
                       host_draws=args.host_draws)
    if args.json:
        print(json.dumps(r, indent=1))
    else:
        lo, hi = r["ci95"]
        print(f"{args.task}: SR {r['sr']:.3f} ({r['successes']}/{r['episodes']}), 95% CI [{lo:.3f}, {hi:.3f}], "
              f"mean return {r['mean_return']:.3f}")
    return 0


def _cmd_export(args) -> int:
    from .train import export_skill

    out = args.out or str(__import__("pathlib").Path(args.skill).with_name("export"))
    r = export_skill(args.skill, args.task, out, args.backbone)
    print(json.dumps(r, indent=1))
    return 0


def default_eval_workers(device: str, tasks: int) -> int:
    """1 on CPU (the simulation already uses the cores); on a GPU one evaluation process per task, up to the machine's
    cores less 2 (an evaluation of 128 small worlds is bound by one core's launches, the GPU is mostly idle)."""
    return 1 if device == "cpu" else max(1, min(tasks, (os.cpu_count() or 2) - 2))


def stream_config(args):
    """The StreamConfig that `conquer stream ARGS` runs (the defaults below depend on the device and the stream)."""
    import torch

    from conquer_sim.tasks import is_point_mini

    from .continual.stream import StreamConfig, resolve_stream
    from .mappo import MappoConfig

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    cpu_demo = args.stream is None and device == "cpu"
    stream = args.stream or ("point-mini" if cpu_demo else "canonical14")
    tasks = resolve_stream(stream)
    point = all(is_point_mini(t) for t in tasks)
    # CPU point defaults: short rollouts, a higher learning rate and small budgets, so the demo fits ~10 min
    mappo = MappoConfig(num_steps_per_env=24, learning_rate=1e-3) if point else MappoConfig()
    if args.rollout:
        mappo = mappo.replace(num_steps_per_env=args.rollout)
    if args.save_interval:
        mappo = mappo.replace(save_interval=args.save_interval)
    mappo = mappo.replace(cuda_graph=args.cuda_graph)
    # point-mini streams start from the shipped point backbone (conquer_rl/pretrained/), so the demo's minutes go to
    # the stream itself; --base-init none trains theta from scratch
    base_init = None if args.base_init == "none" else args.base_init or (str(POINT_MINI_BACKBONE) if point else None)
    base_iterations = args.base_iterations if args.base_iterations is not None else \
        (0 if point and base_init == str(POINT_MINI_BACKBONE) else 40 if point else 500)
    cfg = StreamConfig(stream=stream, tasks=tasks, method=args.method, seed=args.seed, device=device,
                       budget=args.budget or (POINT_DEMO_BUDGET if point else 500),
                       num_envs=args.num_envs or (64 if point else None),
                       base_iterations=base_iterations, base_init=base_init,
                       eval_episodes=args.eval_episodes or (32 if point else 128), mappo=mappo,
                       resume_within_stage=device.startswith("cuda"),
                       eval_workers=args.eval_workers or default_eval_workers(device, len(tasks)),
                       eval_stall_s=args.eval_stall or StreamConfig.eval_stall_s, stage_init_std=args.stage_init_std,
                       ewc_lambda=StreamConfig.ewc_lambda if args.ewc_lambda is None else args.ewc_lambda)
    return cfg


def _cmd_stream(args) -> int:
    from .continual.stream import Stream, format_table

    quiet_warp()
    cfg = stream_config(args)
    out = args.out or f"runs/stream-{cfg.stream.replace('/', '_')}-{args.method}-s{args.seed}"
    summary = Stream(cfg, out, base_from=args.base_from, time_limit_s=args.time_limit).run()
    print(format_table(summary))
    library = f"   library: {out}/library" if os.path.isdir(f"{out}/library") else ""  # finetune/ewc keep none
    print(f"\nsummary: {out}/summary.json{library}   report: conquer report {out}")
    return 0


def _cmd_transfer(args) -> int:
    from .continual.transfer import format_transfer, leave_one_out

    quiet_warp()
    log = (lambda m: print(m, file=sys.stderr)) if args.json else print  # with --json, stdout is the JSON only
    result = leave_one_out(args.dir, top_k=args.top_k, log=log, device=args.device, targets=args.targets)
    print(json.dumps(result, indent=1) if args.json else format_transfer(result))
    return 0


def _add_cuda_graph_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cuda-graph", action=argparse.BooleanOptionalAction, default=True,
                        help="replay each PPO minibatch step as a CUDA graph (CUDA with one GPU; same math, fewer "
                             "launches)")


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

    tr = sub.add_parser("train", help="train a backbone (--mode base) or a skill adapter with MAPPO")
    tr.add_argument("--task", action="append", help="task id; repeat for a multi-task batch (base mode default: "
                                                     "1d-cube-flat, 2d-cuboid-flat, 3d-cuboid-flat)")
    tr.add_argument("--mode", choices=["base", "adapter", "full", "head"],
                    help="base: train theta + LocHead; adapter: LoRA + LocHead on a frozen --backbone; full: "
                         "everything; head: LocHead only (default: adapter with --backbone, else base)")
    tr.add_argument("--backbone", help="backbone.safetensors to train on (required unless --mode base)")
    tr.add_argument("--init", help="skill.safetensors to initialise the adapter from (transfer)")
    tr.add_argument("--init-std", type=float, help="action std to start from, after --backbone/--init are loaded "
                                                   "(default: theirs; a transfer inherits a shrunken std)")
    tr.add_argument("--num-envs", type=int, help="worlds per task (default: the task's own count)")
    tr.add_argument("--iterations", type=int, default=500, help="PPO iterations (default 500, the paper's budget)")
    tr.add_argument("--rollout", type=int, help="steps per env per iteration (default 48, the paper's)")
    tr.add_argument("--lr", type=float, help="initial learning rate (default 3e-4, the paper's; the adaptive "
                                             "schedule moves it)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--device", default="cpu", help="'cpu' or 'cuda' (torchrun sets cuda:LOCAL_RANK itself)")
    tr.add_argument("--out", help="run directory (default runs/<task>-<mode>-s<seed>)")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    tr.add_argument("--eval-every", type=int, default=0, help="iterations between held-out evaluations (0: end)")
    tr.add_argument("--eval-episodes", type=int, default=128, help="held-out episodes per evaluation")
    tr.add_argument("--eval-initial", action="store_true", help="also evaluate before training")
    tr.add_argument("--save-interval", type=int, default=50, help="iterations between checkpoints")
    tr.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                    help="torch.compile the networks (default: on CUDA only)")
    _add_cuda_graph_flag(tr)
    tr.set_defaults(func=_cmd_train)

    e = sub.add_parser("eval", help="success rate of a skill on a task, with a 95%% confidence interval")
    e.add_argument("--skill", required=True, help="skill.safetensors (its backbone.safetensors beside it)")
    e.add_argument("--task", required=True)
    e.add_argument("--episodes", type=int, default=128, help="parallel episodes, one each")
    e.add_argument("--seed", type=int, default=10_000, help="evaluation seed (fixed for comparable numbers)")
    e.add_argument("--backbone", help="backbone file (default: backbone.safetensors beside the skill)")
    e.add_argument("--device", default="cpu")
    e.add_argument("--host-draws", action="store_true",
                   help="draw the episodes on the CPU generator: a CUDA evaluation then starts from the episodes a "
                        "CPU one draws from the same seed (the default draws on the device, as the stream does)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_cmd_eval)

    x = sub.add_parser("export", help="write TorchScript and ONNX of a skill's merged policy, checked against torch")
    x.add_argument("--skill", required=True)
    x.add_argument("--task", required=True, help="task whose team size fixes the input width")
    x.add_argument("--backbone", help="backbone file (default: beside the skill)")
    x.add_argument("--out", help="output directory (default: export/ beside the skill)")
    x.set_defaults(func=_cmd_export)

    st = sub.add_parser("stream", help="run the continual retrieve-adapt-update stream (Algorithms 1-2) and print "
                                       "its metrics; with no arguments on a CPU: a ~10 min point-robot demo")
    st.add_argument("--stream", help="canonical14, point-mini, canonical14-point-mini (the 14 tasks' CPU twins), a "
                                     "task id, a comma-separated list of task ids, or a file (default: point-mini on "
                                     "CPU, canonical14 on GPU)")
    st.add_argument("--method", default="conquer",
                    choices=["conquer", "finetune", "ewc", "scratch", "multihead", "random", "multitask"])
    st.add_argument("--budget", type=int, help="MAPPO iterations per task (default 500; %d for point-mini)"
                    % POINT_DEMO_BUDGET)
    st.add_argument("--base-iterations", type=int, help="iterations of the base-training step for theta (0: "
                                                        "theta is --base-init unchanged; default 500, 0 for "
                                                        "point-mini)")
    st.add_argument("--base-init", help="backbone.safetensors that base training of theta starts from, or "
                                        "'none' (default: a fresh theta; the shipped point-mini backbone for "
                                        "point-mini streams)")
    st.add_argument("--base-from", metavar="DIR",
                    help="take theta, the base skill and b from the finished base stage of the stream run in DIR "
                         "instead of training them (same --base-init, --base-iterations, --seed and PPO settings)")
    st.add_argument("--num-envs", type=int, help="worlds per task (default: the task's own count)")
    st.add_argument("--eval-episodes", type=int, help="episodes per R entry (default 128; 32 for point-mini)")
    st.add_argument("--eval-workers", type=int, help="processes evaluating a row of R at once (default: 1 on CPU; "
                                                     "on a GPU one per task, up to the cores less 2)")
    st.add_argument("--stage-init-std", type=float, help="action std every task stage starts from (default: the "
                                                         "retrieved skill's; see conquer train --init-std)")
    st.add_argument("--ewc-lambda", type=float, help="`ewc`'s penalty weight lambda (default: StreamConfig's, "
                                                     "0.01, benchmarks/ewc_lambda.py's choice)")
    st.add_argument("--time-limit", type=float, metavar="S",
                    help="seconds this call may run (e.g. a GPU call's limit): a stage whose training ends with less "
                         "time left than the last stage's evaluations took stops there (exit 0) and the next call "
                         "evaluates it, instead of losing evaluations cut off in flight")
    st.add_argument("--eval-stall", type=float,
                    help="seconds the eval workers may go without finishing an evaluation or an env build before the "
                         "stream stops them and evaluates in its own process (default 300)")
    st.add_argument("--rollout", type=int, help="steps per env per iteration")
    st.add_argument("--save-interval", type=int, help="iterations between checkpoints (default 50); a GPU stage "
                                                      "killed mid-way resumes from its last one")
    _add_cuda_graph_flag(st)
    st.add_argument("--seed", type=int, default=0)
    st.add_argument("--device", help="'cpu' or 'cuda' (default: cuda when available)")
    st.add_argument("--out", help="output directory (default runs/stream-<stream>-<method>-s<seed>); re-running "
                                  "the same command resumes it")
    st.set_defaults(func=_cmd_stream)

    tf = sub.add_parser("transfer", help="leave-one-out transfer study on a finished stream: zero-shot SR of the "
                                         "semantically nearest other skills vs the rest")
    tf.add_argument("dir", help="stream output directory")
    tf.add_argument("--top-k", type=int, default=3)
    tf.add_argument("--device", default=None,
                    help="evaluate on this device instead of the run's (e.g. cpu for a GPU run), memoised apart in "
                         "evals-DEVICE.json, the study in transfer-DEVICE.json")
    tf.add_argument("--targets", nargs="+", default=None, metavar="TASK",
                    help="only these target tasks (each evaluation is memoised as it ends: a study in parts)")
    tf.add_argument("--json", action="store_true")
    tf.set_defaults(func=_cmd_transfer)

    from .library_cli import register as register_library

    register_library(sub)
    from .render_cli import register as register_render

    register_render(sub)
    from .continual.report_cli import register as register_report

    register_report(sub)
    return p


@contextlib.contextmanager
def native_output_to_stderr():
    """While active, whatever native code writes to file descriptor 1 goes to stderr and only Python's `print`
    reaches stdout, so `--json` output stays parseable: MuJoCo-Warp's solver warnings ("solver iterations limit
    reached ...") are printed by Warp kernels through C stdio, not through `sys.stdout`."""
    sys.stdout.flush()
    try:  # Python's stdout is descriptor 1 itself (not a capture such as pytest's): keep it on the real stdout
        on_fd1 = sys.stdout.fileno() == 1
    except (AttributeError, OSError, ValueError):
        on_fd1 = False
    saved = os.dup(1)
    os.dup2(2, 1)
    python_stdout = sys.stdout
    if on_fd1:
        sys.stdout = open(os.dup(saved), "w", encoding=python_stdout.encoding, closefd=True)
    try:
        yield
    finally:
        ctypes.CDLL(None).fflush(None)  # native output still buffered in C stdio goes to stderr, not to the JSON
        if on_fd1:
            sys.stdout.close()
            sys.stdout = python_stdout
        os.dup2(saved, 1)
        os.close(saved)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        with native_output_to_stderr() if getattr(args, "json", False) else contextlib.nullcontext():
            return args.func(args)
    except KeyError as e:  # unknown task ids carry their close matches
        print(f"conquer: {e.args[0]}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError, FileExistsError) as e:  # bad input: the message names the fix
        print(f"conquer {args.command}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
