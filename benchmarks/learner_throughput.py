"""The PPO update alone (the "learn" half of an rsl-rl iteration) at training batch sizes, without physics: a
rollout of the real SAG/critic observation layout is filled once, then the update runs repeatedly.

    python benchmarks/learner_throughput.py --device cuda --worlds 4096 --robots 1 3 --out benchmarks/results/learn.json

For each robot count it times rsl-rl's `PPO.update` and `ConquerPPO.update`, each with the networks eager and
through `torch.compile`, `ConquerPPO` also with its minibatch step eager and replayed as a CUDA graph, and counts
the update's host syncs on CUDA (`torch.cuda.set_sync_debug_mode`). With the defaults (4096 worlds x 48 steps x n
robots, 4 epochs x 4 minibatches) one update is one training iteration's learning phase, so `samples_per_s`
compares directly with env-steps/s.
"""

import argparse
import json
import time

import torch
from tensordict import TensorDict

from conquer_rl.mappo import ConquerRunner, MappoConfig, train_cfg
from conquer_rl.train import card_name, compile_networks, use_tf32
from conquer_sim.embodiment import EMBODIMENTS, team_dim
from cuda_syncs import count_host_syncs


class RolloutOnlyEnv:
    """Observations of an n-robot task's compact layout with random content; rewards are random. Enough for the
    runner to build its storage; the benchmark never times `step`."""

    def __init__(self, n: int, worlds: int, device: str, embodiment: str = "go2"):
        emb = EMBODIMENTS[embodiment]
        self.num_envs, self.num_actions, self.max_episode_length = worlds * n, emb.action_dim, 1000
        self.device, self.cfg = device, {"task": f"rollout-only-{n}"}
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long, device=device)
        self.layout = {"ally_slots": -1, "robot_slots": -1}
        one_hot = torch.eye(n, device=device)[torch.arange(self.num_envs, device=device) % n]
        self._obs = TensorDict({"policy": torch.randn(self.num_envs, emb.obs_dim(n), device=device),
                                "critic": torch.cat([torch.randn(self.num_envs, team_dim(emb, n), device=device),
                                                     one_hot], -1)}, batch_size=[self.num_envs])

    def get_observations(self):
        return self._obs

    def step(self, actions):
        rew = torch.randn(self.num_envs, device=self.device) * 0.1
        done = torch.rand(self.num_envs, device=self.device) < 1e-3
        return self._obs, rew, done.long(), {"time_outs": done}


def fill_rollout(runner) -> None:
    obs = runner.env.get_observations()
    with torch.inference_mode():
        for _ in range(runner.cfg["num_steps_per_env"]):
            obs, rew, dones, extras = runner.env.step(runner.alg.act(obs))
            runner.alg.process_env_step(obs, rew, dones, extras)
        runner.alg.compute_returns(obs)


def samples_per_update(runner) -> int:
    return runner.cfg["num_steps_per_env"] * runner.env.num_envs


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_updates(runner, device: str, updates: int) -> dict:
    """Median wall time of `updates` updates over the same rollout (the storage is refilled from a saved copy)."""
    alg = runner.alg
    saved = {k: v.clone() for k, v in vars(alg.storage).items() if isinstance(v, torch.Tensor)}
    saved_obs = alg.storage.observations.clone()

    def restore():
        for k, v in saved.items():
            setattr(alg.storage, k, v.clone())
        alg.storage.observations = saved_obs.clone()
        alg.storage.step = alg.storage.num_transitions_per_env

    times = []
    for k in range(updates + 2):  # two warm-ups (compilation, allocator)
        restore()
        sync(device)
        t0 = time.perf_counter()
        alg.update()
        sync(device)
        if k >= 2:
            times.append(time.perf_counter() - t0)
    syncs = None
    if device.startswith("cuda"):
        restore()
        syncs = count_host_syncs(alg.update)
    times.sort()
    return {"update_s_median": times[len(times) // 2], "update_s_min": times[0], "host_syncs": syncs}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda")
    p.add_argument("--worlds", type=int, default=4096)
    p.add_argument("--robots", type=int, nargs="+", default=[1, 3])
    p.add_argument("--updates", type=int, default=5)
    p.add_argument("--algos", nargs="+", default=["rsl", "conquer"])
    p.add_argument("--compile", choices=["on", "off", "both"], default="both")
    p.add_argument("--graph", choices=["on", "off", "both"], default="both",
                   help="ConquerPPO's CUDA-graphed minibatch step (CUDA only; rsl-rl's PPO has none)")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    card = card_name(a.device)
    use_tf32(a.device)  # as `conquer train` does
    results = []
    modes = {"on": [True], "off": [False], "both": [False, True]}
    for n in a.robots:
        for algo in a.algos:
            graphs = modes[a.graph] if algo == "conquer" and a.device.startswith("cuda") else [False]
            for compiled, graph in [(c, g) for c in modes[a.compile] for g in graphs]:
                env = RolloutOnlyEnv(n, a.worlds, a.device)
                cfg = train_cfg("go2", env.layout, "base", MappoConfig(cuda_graph=graph), logger="tensorboard")
                if algo == "rsl":
                    cfg["algorithm"]["class_name"] = "PPO"
                    del cfg["algorithm"]["cuda_graph"]
                torch.manual_seed(0)
                runner = ConquerRunner(env, cfg, log_dir=None, device=a.device)
                if compiled:
                    rows = samples_per_update(runner) // runner.alg.num_mini_batches
                    compiled = compile_networks(runner.actor, runner.critic, env.get_observations(), rows)
                runner.alg.train_mode()
                fill_rollout(runner)
                samples = samples_per_update(runner)
                timing = time_updates(runner, a.device, a.updates)
                rep = {"algo": algo, "compiled": compiled, "graphed": bool(getattr(runner.alg, "cuda_graph", False)),
                       "num_robots": n, "worlds": a.worlds,
                       "samples_per_update": samples, "card": card, **timing}
                rep["world_steps_per_s"] = round(samples / n / rep["update_s_median"], 1)
                print("RESULT", json.dumps(rep), flush=True)
                results.append(rep)
                if a.out:
                    with open(a.out, "w") as f:
                        json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
