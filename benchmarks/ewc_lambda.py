"""EWC's penalty weight lambda on one transition of a stream (issue 6's `ewc` baseline; the paper gives no lambda).

From a stream run's finished stages (a `finetune` or `ewc` run: the two train stage 00 alike), fold the online Fisher
of the tasks before `--stage` K (`consolidate_fisher` on each stage's skill, with the stream's decay, as the stream
does after each stage), then train task K from stage K-1's skill for `--iterations` with the penalty at each lambda
(0: fine-tune), from the stream's own stage config (budget aside), and measure the SR on task K (plasticity), on
every earlier task (retention) and how far the policy mean's parameters moved (rms). Each lambda runs in its own
process, side by side on one GPU, and writes `OUT/lambda-<value>.json` as it ends; the parent then writes
`OUT/sweep.json` with the rule's choice:
- `--rule mean` (default): the lambda with the highest mean SR over tasks 0..K, i.e. the Final SR the stream would
  have if it ended after this transition (the paper's headline metric, so forgetting and plasticity weigh alike);
- `--rule plasticity`: the largest lambda whose SR on task K is within `--tolerance` (10 points) of lambda 0's, the
  strongest consolidation that still learns (stop 52's first rule, which cannot see forgetting where there is none).
Sweeps run in separate device calls (a finer grid after the first) merge with `--from-results`: the rule over every
`lambda-*.json` in `--out`, no training.

    python benchmarks/ewc_lambda.py --run results/gpu/canonical14-finetune-std03-s0 --stage 2 --device cuda \
        --iterations 100 --lambdas 0 0.01 0.1 1 10 --out $OUT/ewc_lambda_stage2
    python benchmarks/ewc_lambda.py --run results/gpu/canonical14-finetune-std03-s0 --out benchmarks/results/ewc_lambda \
        --rule plasticity --from-results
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


def fold_fisher(run, device: str, fisher: Path, stage: int) -> None:
    """ewc.safetensors as the stream holds it after stage `stage - 1`: the online Fisher of tasks 0..stage-1, each
    folded at its own stage's skill with the stream's decay, and the anchor at the last."""
    s = open_run(run, device)
    fisher.unlink(missing_ok=True)
    for task in s.cfg.tasks[:stage]:
        consolidate_fisher(fisher, s.skill_of(task), task, s.backbone, s.cfg.ewc_decay, device, seed=s.cfg.seed)


def sweep_one(run, lam: float, fisher: Path, out: Path, iterations: int, device: str, stage: int = 1) -> dict:
    """Train the stream's task `stage` from the previous stage's skill under the penalty `lam` and measure it on
    that task and every earlier one."""
    s = open_run(run, device)
    earlier, new = list(s.cfg.tasks[:stage]), s.cfg.tasks[stage]
    cfg = s._train_cfg([new], "full", iterations, s.backbone, s.skill_of(earlier[-1]), s.cfg.stage_init_std)
    d = out / f"lambda-{lam:g}"
    t0 = time.perf_counter()
    train(cfg, d, log=lambda *_: None, regularizer=EWCPenalty.load(fisher, lam) if lam > 0 else None,
          copy_backbone=False)
    train_s = time.perf_counter() - t0
    skill = str(d / "skill.safetensors")
    sr = {t: evaluate_skill(skill, t, episodes=s.cfg.eval_episodes, device=device, seed=s.cfg.eval_seed,
                            backbone=s.backbone)["sr"] for t in [new, *earlier]}
    anchor = EWCPenalty.load(fisher, lam).anchor
    after = torch.load(latest_checkpoint(d), map_location="cpu", weights_only=True)["actor_state_dict"]
    moved = torch.cat([(after[n] - a).flatten() for n, a in anchor.items()])
    result = {"lambda": lam, "stage": stage, "iterations": iterations, "card": card_name(device), "new_task": new,
              "first_task": earlier[0], "sr_new": sr[new], "sr_first": sr[earlier[0]],
              "sr_earlier": {t: sr[t] for t in earlier}, "episodes": s.cfg.eval_episodes,
              "mean_param_rms_change": float(moved.pow(2).mean().sqrt()), "train_s": train_s}
    result["mean_sr"] = mean_sr(result)
    write_json(out / f"lambda-{lam:g}.json", result)
    return result


def earlier_srs(r: dict) -> dict:
    """{task: SR} on the tasks before the transition's (results written before `sr_earlier` was: the first task)."""
    return r.get("sr_earlier", {r["first_task"]: r["sr_first"]})


def mean_sr(r: dict) -> float:
    """Mean SR over the transition's tasks, the new one and every earlier one (as recorded where it is)."""
    srs = [r["sr_new"], *earlier_srs(r).values()]
    return r.get("mean_sr", sum(srs) / len(srs))


def choose(results: list[dict], tolerance: float, rule: str = "mean") -> float:
    """`mean`: the lambda with the highest mean SR over the transition's tasks (ties: the larger lambda);
    `plasticity`: the largest lambda whose new-task SR is within `tolerance` of lambda 0's."""
    if rule == "mean":
        return max(results, key=lambda r: (mean_sr(r), r["lambda"]))["lambda"]
    base = next(r["sr_new"] for r in results if r["lambda"] == 0)
    return max(r["lambda"] for r in results if r["sr_new"] >= base - tolerance)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="stream run whose stages before --stage are finished")
    ap.add_argument("--stage", type=int, default=1, help="the transition: train task K after tasks 0..K-1 (1)")
    ap.add_argument("--lambdas", type=float, nargs="+", default=[0, 0.1, 1, 10, 100])
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--rule", choices=("mean", "plasticity"), default="mean")
    ap.add_argument("--tolerance", type=float, default=0.10, help="plasticity rule: SR on the new task lambda may "
                                                                  "cost (0.10)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--from-results", action="store_true",
                    help="apply the rule to the lambda-*.json already in --out (sweeps of separate calls) instead")
    ap.add_argument("--one", type=float, help=argparse.SUPPRESS)  # a child process: this lambda only
    a = ap.parse_args()
    if a.stage < 1:
        ap.error("--stage K needs K >= 1: the Fisher of the tasks before K")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fisher = out / f"ewc-before-stage{a.stage:02d}.safetensors"
    if a.one is not None:
        sweep_one(a.run, a.one, fisher, out, a.iterations, a.device, a.stage)
        return
    if a.from_results:
        results = sorted((json.loads(f.read_text()) for f in out.glob("lambda-*.json")), key=lambda r: r["lambda"])
        failed = []
        if len({r.get("stage", 1) for r in results}) > 1:
            ap.error(f"{out} holds sweeps of several transitions: merge one --stage at a time")
    else:
        fold_fisher(a.run, a.device, fisher, a.stage)
        children = [subprocess.Popen([sys.executable, __file__, "--run", a.run, "--stage", str(a.stage),
                                      "--iterations", str(a.iterations), "--device", a.device, "--out", str(out),
                                      "--one", str(lam)]) for lam in a.lambdas]
        failed = [lam for lam, c in zip(a.lambdas, children) if c.wait() != 0]
        results = [json.loads((out / f"lambda-{lam:g}.json").read_text()) for lam in a.lambdas if lam not in failed]
    decidable = results and (a.rule == "mean" or any(r["lambda"] == 0 for r in results))
    sweep = {"run": a.run, "results": results, "failed": failed, "rule": a.rule, "tolerance": a.tolerance,
             "chosen_lambda": choose(results, a.tolerance, a.rule) if decidable else None}
    write_json(out / "sweep.json", sweep)
    for r in results:
        earlier = ", ".join(f"{t} {100 * v:.1f}%" for t, v in earlier_srs(r).items())
        print(f"lambda {r['lambda']:g}: {r['new_task']} {100 * r['sr_new']:.1f}%, {earlier}; mean "
              f"{100 * mean_sr(r):.1f}%, mean parameters moved {r['mean_param_rms_change']:.2e} rms, "
              f"{r['train_s']:.0f} s")
    print(f"chosen lambda: {sweep['chosen_lambda']} (rule {a.rule}, tolerance {a.tolerance:g}); failed: {failed}")


if __name__ == "__main__":
    main()
