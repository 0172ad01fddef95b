"""Data-parallel scaling of `conquer train` (issue 7): one task, the same worlds per GPU, on 1, 2, 4 ... GPUs of one
host (torchrun: one process per GPU, NCCL with NVLink multicast off; gloo on CPU, as a check of the harness).

Each GPU count G trains `--iterations / G` PPO iterations with held-out evaluations every `--eval-every / G`, so every
run has the same total sample budget and its SR curve is sampled at the same env steps as the 1-GPU run's (the issue's
"learns as well at the same total sample budget"). Per run it reads `summary.json`: env-steps/s over the chunks after
the first (the first holds kernel compilation and warm-up; all of them if there is one) and end to end (every env step
over the training seconds, evaluations excluded), and writes `OUT/scaling.json` with keys `gpus`, `env_steps_per_s`
and `efficiency` = rate_G / (G * rate_1) per GPU count, the card, and the GPU counts the host could not run.

    python benchmarks/train_scaling.py --task 3d-cuboid-flat --gpus 1 2 4 --iterations 80 --eval-every 20 \
        --device cuda --runs /tmp/scaling --out $OUT/scaling
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import torch

from conquer_rl.train import NCCL_SAFE_ENV, card_name, write_json


def steady_rate(summary: dict) -> float:
    """Env steps per second over the chunks after the first (all chunks if there is only one)."""
    chunks = summary["chunks"][1:] or summary["chunks"]
    steps = [(c["iterations"][1] - c["iterations"][0]) * summary["env_steps"] / summary["iterations"] for c in chunks]
    return sum(steps) / sum(n / c["env_steps_per_s"] for n, c in zip(steps, chunks))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_one(task: str, gpus: int, iterations: int, eval_every: int, args, run_dir: Path) -> dict:
    """`conquer train` under torchrun with `gpus` processes; the run's scaling record."""
    shutil.rmtree(run_dir, ignore_errors=True)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes=1", f"--nproc_per_node={gpus}",
           f"--master_port={free_port()}", "-m", "conquer_rl.cli", "train", "--task", task, "--iterations",
           str(iterations), "--eval-every", str(eval_every), "--eval-episodes", str(args.eval_episodes), "--device",
           args.device, "--seed", str(args.seed), "--out", str(run_dir), *args.train_args]
    if args.num_envs:
        cmd += ["--num-envs", str(args.num_envs)]
    env = {**os.environ, **NCCL_SAFE_ENV}
    subprocess.run(cmd, check=True, env=env)
    s = json.loads((run_dir / "summary.json").read_text())
    return {"gpus": gpus, "env_steps_per_s": steady_rate(s),
            "end_to_end_env_steps_per_s": s["env_steps"] / s["train_s"],
            "iterations": s["iterations"], "env_steps": s["env_steps"], "train_s": s["train_s"],
            "worlds": s["num_worlds"], "worlds_per_gpu": s["num_worlds"] // gpus, "card": s["card"],
            "cuda_graph": any(c.get("cuda_graph") for c in s["chunks"]),
            "sr_curve": [{"env_steps": e["env_steps"], "sr": e["sr"]} for e in s["evaluations"]]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="3d-cuboid-flat")
    ap.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4], help="process counts (1 first)")
    ap.add_argument("--iterations", type=int, default=80, help="PPO iterations of the 1-GPU run (G runs 1/G)")
    ap.add_argument("--eval-every", type=int, default=20, help="the 1-GPU run's evaluation interval (G: 1/G)")
    ap.add_argument("--eval-episodes", type=int, default=128)
    ap.add_argument("--num-envs", type=int, help="worlds per GPU (default: the task's own count)")
    ap.add_argument("--device", default="cuda", help="cuda (NCCL) or cpu (gloo)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", help="where the training runs go (default OUT/runs)")
    ap.add_argument("--out", required=True)
    ap.add_argument("train_args", nargs="*", help="after --: more `conquer train` arguments for every run")
    a = ap.parse_args()
    if a.gpus[0] != 1:
        ap.error("--gpus must start with 1: efficiency is against the 1-GPU rate")
    out = Path(a.out)
    runs = Path(a.runs) if a.runs else out / "runs"
    cuda = a.device.startswith("cuda")
    have = torch.cuda.device_count() if cuda else os.cpu_count()
    results, not_run = [], []
    record = {"task": a.task, "device": a.device, "card": card_name(a.device), "iterations_1gpu": a.iterations,
              "results": results, "not_run": not_run}
    for g in a.gpus:
        if g > have:
            not_run.append({"gpus": g, "why": f"the host has {have} {'GPU' if cuda else 'core'}(s)"})
            continue
        if a.iterations % g or a.eval_every % g:
            ap.error(f"--iterations and --eval-every must divide by every GPU count ({g})")
        results.append(run_one(a.task, g, a.iterations // g, a.eval_every // g, a, runs / f"gpus-{g}"))
        for r in results:
            r["efficiency"] = r["env_steps_per_s"] / (r["gpus"] * results[0]["env_steps_per_s"])
        write_json(out / "scaling.json", record)  # after every run: a lost call keeps the runs it finished
        r = results[-1]
        print(f"{g} GPU(s): {r['env_steps_per_s']:.0f} env-steps/s (end to end {r['end_to_end_env_steps_per_s']:.0f}), "
              f"efficiency {100 * r['efficiency']:.1f}%, final SR {r['sr_curve'][-1]['sr'] if r['sr_curve'] else None}")
    write_json(out / "scaling.json", record)
    for n in not_run:
        print(f"{n['gpus']} GPU(s) not run: {n['why']}")


if __name__ == "__main__":
    main()
