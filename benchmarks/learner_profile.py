"""torch.profiler table of one PPO update (ConquerPPO, eager networks) at training batch sizes: where the learn
half's time goes, per CUDA kernel and per host op.

    python benchmarks/learner_profile.py --device cuda --worlds 4096 --robots 3 > benchmarks/results/learn_profile.txt
"""

import argparse

import torch
from torch.profiler import ProfilerActivity, profile

from conquer_rl.mappo import ConquerRunner, MappoConfig, train_cfg
from conquer_rl.train import card_name, use_tf32
from learner_throughput import RolloutOnlyEnv, fill_rollout

p = argparse.ArgumentParser()
p.add_argument("--device", default="cuda")
p.add_argument("--worlds", type=int, default=4096)
p.add_argument("--robots", type=int, default=3)
a = p.parse_args()
use_tf32(a.device)  # as `conquer train` does
env = RolloutOnlyEnv(a.robots, a.worlds, a.device)
runner = ConquerRunner(env, train_cfg("go2", env.layout, "base", MappoConfig()), log_dir=None, device=a.device)
runner.alg.train_mode()
for k in range(2):
    fill_rollout(runner)
    if k == 0:
        runner.alg.update()  # warm-up
        continue
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if a.device.startswith("cuda") else [])
    with profile(activities=acts) as prof:
        runner.alg.update()
        if a.device.startswith("cuda"):
            torch.cuda.synchronize()
    key = "cuda_time_total" if a.device.startswith("cuda") else "cpu_time_total"
    print(f"card: {card_name(a.device)}; "
          f"{a.robots} robots, {a.worlds} worlds, one update")
    print(prof.key_averages().table(sort_by=key, row_limit=30, max_name_column_width=70))
