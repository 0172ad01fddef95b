"""Centralized, agent-indexed critic V(s, i) (paper: "the critic is centralized but agent-indexed").

Its input is the world's team state with robot i's one-hot appended: compact [robots n x R, object O, one-hot n]
(n read from the width) or padded [robots K x R, object O, one-hot K, robot mask K] for batches mixing team sizes.
Robot i's token is the query; the context is every present robot token plus the object/target token; the
attention output and the query feed an MLP [256, 128, 64] -> 1. One set of weights serves any team size.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from rsl_rl.models import MLPModel
from rsl_rl.modules import EmpiricalNormalization

from conquer_sim.embodiment import EMBODIMENTS, TEAM_OBJECT_DIM, team_robot_dim

from .sag import DECODER_DIMS, EMBED_DIM, NUM_HEADS, attend_one_query


class TeamValueNet(nn.Module):
    def __init__(self, robot_dim: int, object_dim: int, robot_slots: int = -1):
        super().__init__()
        self.robot_dim, self.object_dim, self.robot_slots = robot_dim, object_dim, robot_slots
        self.norm_robot = EmpiricalNormalization(robot_dim)
        self.norm_object = EmpiricalNormalization(object_dim)
        self.enc_robot = nn.Sequential(nn.Linear(robot_dim, EMBED_DIM), nn.ELU())
        self.enc_object = nn.Sequential(nn.Linear(object_dim, EMBED_DIM), nn.ELU())
        self.attn = nn.MultiheadAttention(EMBED_DIM, NUM_HEADS, batch_first=True)
        dims = (2 * EMBED_DIM,) + DECODER_DIMS
        layers: list[nn.Module] = []
        for j in range(len(DECODER_DIMS)):
            layers += [nn.Linear(dims[j], dims[j + 1]), nn.ELU()]
        self.mlp = nn.Sequential(*layers, nn.Linear(DECODER_DIMS[-1], 1))

    def split(self, x: torch.Tensor):
        """(B, D) -> robots (B, n, R), object (B, O), one-hot (B, n), robot mask (B, n) bool."""
        B, D = x.shape
        R, O = self.robot_dim, self.object_dim
        n = self.robot_slots if self.robot_slots >= 0 else (D - O) // (R + 1)
        expected = n * R + O + n + (n if self.robot_slots >= 0 else 0)
        if D != expected:
            raise ValueError(f"critic input width {D} does not fit the team layout (robot {R} x {n}, object {O}, "
                             f"one-hot{', mask' if self.robot_slots >= 0 else ''}): expected {expected}")
        robots = x[:, :n * R].reshape(B, n, R)
        obj = x[:, n * R:n * R + O]
        one_hot = x[:, n * R + O:n * R + O + n]
        if self.robot_slots >= 0:
            mask = x[:, n * R + O + n:] > 0.5
        else:
            mask = torch.ones(B, n, dtype=torch.bool, device=x.device)
        return robots, obj, one_hot, mask

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        robots, obj, one_hot, mask = self.split(x)
        B, n, R = robots.shape
        tokens = self.enc_robot(self.norm_robot(robots.reshape(B * n, R))).reshape(B, n, EMBED_DIM)
        query = (one_hot.unsqueeze(-1) * tokens).sum(1)  # robot i's own token (B, E)
        context = torch.cat([tokens, self.enc_object(self.norm_object(obj)).unsqueeze(1)], dim=1)
        present = torch.cat([mask, torch.ones(B, 1, dtype=torch.bool, device=x.device)], dim=1)
        u = self.attend(query, context, present)
        return self.mlp(torch.cat([query, u], dim=-1))

    def attend(self, query: torch.Tensor, context: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        """`self.attn`'s math (packed q/k/v projections, 1/sqrt(dh) scaling, masked softmax, output projection)
        through `attend_one_query`; the parameters keep `nn.MultiheadAttention`'s layout, so checkpoints and
        artifacts load unchanged. query (B, E), context (B, T, E), present (B, T) -> (B, E)."""
        E, H = EMBED_DIM, NUM_HEADS
        w, b = self.attn.in_proj_weight, self.attn.in_proj_bias
        B, T, _ = context.shape
        q = F.linear(query, w[:E], b[:E]).reshape(B, H, E // H)
        k = F.linear(context, w[E:2 * E], b[E:2 * E]).reshape(B, T, H, E // H)
        v = F.linear(context, w[2 * E:], b[2 * E:]).reshape(B, T, H, E // H)
        u = attend_one_query(q, k, v, present, 1.0 / math.sqrt(E // H))
        return self.attn.out_proj(u)

    def update_normalization(self, x: torch.Tensor) -> None:
        robots, obj, _, mask = self.split(x)
        self.norm_robot.update(robots[mask])
        self.norm_object.update(obj)


class TeamCritic(MLPModel):
    """rsl-rl critic model around `TeamValueNet` (config keys: embodiment, robot_slots)."""

    def __init__(self, obs, obs_groups, obs_set, output_dim, embodiment: str = "go2", robot_slots: int = -1):
        super().__init__(obs, obs_groups, obs_set, output_dim, hidden_dims=[1], obs_normalization=False)
        emb = EMBODIMENTS[embodiment]
        self.mlp = TeamValueNet(team_robot_dim(emb), TEAM_OBJECT_DIM, robot_slots)
        self.mlp.split(torch.zeros(1, self.obs_dim))

    def update_normalization(self, obs) -> None:
        self.mlp.update_normalization(torch.cat([obs[g] for g in self.obs_groups], dim=-1))
