"""Online EWC for the `ewc` baseline (Schwarz et al. 2018's online form of Kirkpatrick et al. 2017).

After each task the diagonal empirical Fisher F_t of the policy's log-likelihood is estimated from on-policy
rollouts and folded in as F = decay * F + F_t, with the anchor theta* = the task-end parameters. While training the
next task, lambda * F * (theta - theta*) is added to the gradient before every optimizer step (the gradient of
lambda / 2 * sum F (theta - theta*)^2), so PPO itself is unchanged. F_t is the mean over the rollout's observations
of the squared per-sample gradient of the log-likelihood of an action sampled there (the diagonal empirical Fisher;
`torch.func.vmap` over chunks of 256). Until stop 51 it was the squared gradient of each 256-observation chunk's mean
log-likelihood, which, the score having mean zero, estimates F / 256 with far more noise.

Only the policy mean's parameters are consolidated, not the action distribution's std: every R entry is measured
with the deterministic (mean) policy, so the std protects no measured skill, and a stream's `--stage-init-std`
restarts it each stage. With the std in F (stop 51's first Go2 run), its Fisher entry (up to 11, against a median
of 0.001) pulled the std of the Go2's stage 01 from 0.30 back to the anchor's 0.15 within about 100 iterations.
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch.func import functional_call, grad, vmap

CONSOLIDATED_EXCLUDES = ("distribution.",)
"""Parameter-name prefixes that EWC leaves free: the action distribution (its std)."""


class EWCPenalty:
    def __init__(self, anchor: dict, fisher: dict, lam: float):
        self.anchor, self.fisher, self.lam = anchor, fisher, lam

    @staticmethod
    def load(path, lam: float) -> "EWCPenalty":
        t = load_file(str(path))
        anchor = {k[7:]: v for k, v in t.items() if k.startswith("anchor.")}
        fisher = {k[7:]: v for k, v in t.items() if k.startswith("fisher.")}
        return EWCPenalty(anchor, fisher, lam)

    def install(self, runner) -> None:
        """Add the penalty gradient to the actor's parameters before each of the runner's optimizer steps."""
        actor = runner.alg.get_policy()
        params = {n: p for n, p in actor.named_parameters() if n in self.fisher}
        dev = next(actor.parameters()).device
        anchor = {n: v.to(dev) for n, v in self.anchor.items()}
        fisher = {n: v.to(dev) for n, v in self.fisher.items()}
        opt = runner.alg.optimizer
        step = opt.step

        def penalised_step(*a, **k):
            with torch.no_grad():
                for n, p in params.items():
                    if p.grad is not None:
                        p.grad.add_(self.lam * fisher[n] * (p - anchor[n]))
            return step(*a, **k)

        opt.step = penalised_step


@torch.no_grad()
def _rollout_observations(actor, task: str, device: str, seed: int, steps: int, worlds: int) -> torch.Tensor:
    from conquer_sim.env import PushEnv

    env = PushEnv(task, num_envs=worlds, device=device, seed=seed)
    net = actor.mlp
    obs = env.reset()
    E, n = env.num_envs, env.num_robots
    g = torch.Generator(device).manual_seed(seed)  # the rollout's actions, and so the Fisher, repeat for a seed
    out = []
    for _ in range(steps):
        x = obs["policy"].reshape(E * n, -1)
        out.append(x.clone())
        mean = net(x)
        a = mean + actor.distribution.std_param * torch.randn(mean.shape, generator=g, device=mean.device)
        obs, *_ = env.step(a.reshape(E, n, -1))
    env.close()
    return torch.cat(out)


def empirical_fisher(actor, obs: torch.Tensor, seed: int, batch: int = 256) -> tuple[dict, dict]:
    """(diagonal empirical Fisher, parameters) of the policy mean's parameters, by actor parameter name: the mean
    over the observations `obs` (N, D) of the squared gradient of log N(a | mean(x), std) for an action a sampled at
    each (a seeded generator draws the chunk order, then each chunk's actions)."""
    net, std = actor.mlp, actor.distribution.std_param.detach()
    params = {f"mlp.{n}": p for n, p in net.named_parameters()
              if p.requires_grad and not f"mlp.{n}".startswith(CONSOLIDATED_EXCLUDES)}
    weights = {n[len("mlp."):]: p.detach() for n, p in params.items()}
    buffers = dict(net.named_buffers())

    def log_likelihood(w, x, a):  # one observation's log-likelihood of its sampled action
        mean = functional_call(net, (w, buffers), (x.unsqueeze(0),)).squeeze(0)
        return torch.distributions.Normal(mean, std).log_prob(a).sum()

    per_sample = vmap(grad(log_likelihood), in_dims=(None, 0, 0))
    fisher = {n: torch.zeros_like(p) for n, p in params.items()}
    g = torch.Generator(device=obs.device).manual_seed(seed)
    for idx in torch.randperm(obs.shape[0], generator=g, device=obs.device).split(batch):
        x = obs[idx]
        with torch.no_grad():
            mean = net(x)
        a = mean + std * torch.randn(mean.shape, generator=g, device=mean.device)
        for n, gr in per_sample(weights, x, a).items():
            fisher[f"mlp.{n}"] += gr.pow(2).sum(0) / obs.shape[0]
    return fisher, params


def consolidate_fisher(path, skill: str, task: str, backbone: str, decay: float, device: str, seed: int = 0,
                       steps: int = 48, worlds: int = 64, batch: int = 256) -> None:
    """Estimate F_t on `task` with the skill's policy (`steps` control steps of `worlds` worlds, every robot's
    observation a sample) and fold it into the EWC file at `path`."""
    from ..train import load_policy

    actor = load_policy(skill, task, backbone, device)
    actor.eval()
    obs = _rollout_observations(actor, task, device, seed, steps, worlds)
    fisher, params = empirical_fisher(actor, obs, seed, batch)
    path = Path(path)
    tensors = {}
    if path.exists():
        old = load_file(str(path))
        for n in fisher:
            if f"fisher.{n}" in old:
                fisher[n] += decay * old[f"fisher.{n}"].to(fisher[n].device)
    for n, p in params.items():
        tensors[f"anchor.{n}"] = p.detach().cpu().contiguous()
        tensors[f"fisher.{n}"] = fisher[n].cpu().contiguous()
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(path)
