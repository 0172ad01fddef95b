"""EWC's penalty weight lambda on a stream's first transition (issue 6's `ewc` baseline; the paper gives no lambda).

From the finished stage-00 skill of a stream run (a `finetune` or `ewc` run: the two train stage 00 alike), fold its
Fisher on the first task (`consolidate_fisher`, as the stream does after stage 00), then train the second task for
`--iterations` with the penalty at each lambda (0: fine-tune), from the stream's own stage config (budget aside), and
measure the second task's SR (plasticity), the first task's (retention) and how far the policy mean's parameters
moved (rms). Each lambda runs in its own process, side by side on one GPU, and writes `OUT/lambda-<value>.json` as it
ends; the parent then writes `OUT/sweep.json` with the rule's choice: the largest lambda whose SR on the new task is
within `--tolerance` (10 points) of lambda 0's, i.e. the strongest consolidation that still learns the new task.
Sweeps run in separate device calls (a finer grid after the first) merge with `--from-results`: the rule over every
`lambda-*.json` in `--out`, no training.

    python benchmarks/ewc_lambda.py --run results/gpu/canonical14-finetune-std03-s0 --device cuda \
        --iterations 100 --lambdas 0 0.1 1 10 100 --out $OUT/ewc_lambda
    python benchmarks/ewc_lambda.py --run results/gpu/canonical14-finetune-std03-s0 --out benchmarks/results/ewc_lambda \
        --from-results
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

from conquer_rl.continual.baselines import EWCPenalty, consolidate_fisher
from conquer_rl.continual.stream import Stream
from conquer_rl.train import card_name, evaluate_skill, latest_checkpoint, train, write_json


def open_run(run, device: str) -> Stream:
    """The stream run, its config moved to `device` (a GPU run's sweep can run on CPU, and back)."""
    stream = Stream.open(run, log=lambda *_: None)
    stream.cfg.device = device
    stream.cfg.resume_within_stage = False
    return stream


def fold_first_fisher(run, device: str, fisher: Path) -> None:
    """ewc.safetensors as the stream holds it after stage 00: its Fisher and anchor on the first task."""
    s = open_run(run, device)
    fisher.unlink(missing_ok=True)
    consolidate_fisher(fisher, s.skill_of(s.cfg.tasks[0]), s.cfg.tasks[0], s.backbone, s.cfg.ewc_decay, device,
                       seed=s.cfg.seed)


def sweep_one(run, lam: float, fisher: Path, out: Path, iterations: int, device: str) -> dict:
    """Train the stream's second task from its first task's skill under the penalty `lam` and measure it."""
    s = open_run(run, device)
    first, second = s.cfg.tasks[:2]
    init = s.skill_of(first)
    cfg = s._train_cfg([second], "full", iterations, s.backbone, init, s.cfg.stage_init_std)
    d = out / f"lambda-{lam:g}"
    t0 = time.perf_counter()
    train(cfg, d, log=lambda *_: None, regularizer=EWCPenalty.load(fisher, lam) if lam > 0 else None,
          copy_backbone=False)
    train_s = time.perf_counter() - t0
    skill = str(d / "skill.safetensors")
    sr = {t: evaluate_skill(skill, t, episodes=s.cfg.eval_episodes, device=device, seed=s.cfg.eval_seed,
                            backbone=s.backbone)["sr"] for t in (second, first)}
    anchor = EWCPenalty.load(fisher, lam).anchor
    after = torch.load(latest_checkpoint(d), map_location="cpu", weights_only=True)["actor_state_dict"]
    moved = torch.cat([(after[n] - a).flatten() for n, a in anchor.items()])
    result = {"lambda": lam, "iterations": iterations, "card": card_name(device), "new_task": second,
              "first_task": first, "sr_new": sr[second], "sr_first": sr[first], "episodes": s.cfg.eval_episodes,
              "mean_param_rms_change": float(moved.pow(2).mean().sqrt()), "train_s": train_s}
    write_json(out / f"lambda-{lam:g}.json", result)
    return result


def choose(results: list[dict], tolerance: float) -> float:
    """The largest lambda whose new-task SR is within `tolerance` of lambda 0's."""
    base = next(r["sr_new"] for r in results if r["lambda"] == 0)
    return max(r["lambda"] for r in results if r["sr_new"] >= base - tolerance)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="stream run with a finished stage 00")
    ap.add_argument("--lambdas", type=float, nargs="+", default=[0, 0.1, 1, 10, 100])
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--tolerance", type=float, default=0.10, help="SR on the new task lambda may cost (0.10)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--from-results", action="store_true",
                    help="apply the rule to the lambda-*.json already in --out (sweeps of separate calls) instead")
    ap.add_argument("--one", type=float, help=argparse.SUPPRESS)  # a child process: this lambda only
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fisher = out / "ewc-after-stage00.safetensors"
    if a.one is not None:
        sweep_one(a.run, a.one, fisher, out, a.iterations, a.device)
        return
    if a.from_results:
        results = sorted((json.loads(f.read_text()) for f in out.glob("lambda-*.json")), key=lambda r: r["lambda"])
        failed = []
    else:
        fold_first_fisher(a.run, a.device, fisher)
        children = [subprocess.Popen([sys.executable, __file__, "--run", a.run, "--iterations", str(a.iterations),
                                      "--device", a.device, "--out", str(out), "--one", str(lam)])
                    for lam in a.lambdas]
        failed = [lam for lam, c in zip(a.lambdas, children) if c.wait() != 0]
        results = [json.loads((out / f"lambda-{lam:g}.json").read_text()) for lam in a.lambdas if lam not in failed]
    sweep = {"run": a.run, "results": results, "failed": failed, "tolerance": a.tolerance,
             "chosen_lambda": choose(results, a.tolerance) if any(r["lambda"] == 0 for r in results) else None}
    write_json(out / "sweep.json", sweep)
    for r in results:
        print(f"lambda {r['lambda']:g}: {r['new_task']} {100 * r['sr_new']:.1f}%, {r['first_task']} "
              f"{100 * r['sr_first']:.1f}%, mean parameters moved {r['mean_param_rms_change']:.2e} rms, "
              f"{r['train_s']:.0f} s")
    print(f"chosen lambda: {sweep['chosen_lambda']} (tolerance {a.tolerance:g}); failed: {failed}")


if __name__ == "__main__":
    main()
