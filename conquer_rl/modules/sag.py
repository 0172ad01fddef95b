"""Self-Allies-Goal (SAG) backbone, LocHead and the rsl-rl actor built on them (paper §"SAG policy backbone").

Per robot the flat observation is [self S, ally_1 .. ally_K (A each), goal G] ("compact" layout, K = n - 1 read from
the width) or, for batches that mix team sizes, [self, K_max ally slots, goal, ally mask K_max] ("padded" layout).
Padding never changes the math: absent allies are masked out of the attention, so a 1-robot row attends to the goal
token only, exactly as if it had no ally slots.

    s = P_s norm(x_self)         A = P_a norm(x_ally)         G = P_g norm(x_goal)           (all 64-d)
    u = O softmax((s Wq)(C Wk)^T / sqrt(16)) C Wv,  C = [A; G],  4 heads of 16
    h = decoder([s; u])          decoder = [256, 128, 64] with ELU
    action mean = LocHead(h)     LocHead = Linear(64, action_dim); std is a learned vector (rsl-rl's Gaussian)

A skill phi = (LoRA on `LORA_TARGETS`, LocHead, std). The token normalisers belong to the backbone: they update only in
base training and are frozen with it afterwards, so adapters never see a drifting input distribution.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
from rsl_rl.models import MLPModel
from rsl_rl.modules import EmpiricalNormalization

from conquer_sim.embodiment import EMBODIMENTS, Embodiment

from .lora import LoRALinear

EMBED_DIM = 64
"""SAG projection and output dimension (paper table)."""
NUM_HEADS = 4
DECODER_DIMS = (256, 128, 64)
LORA_RANK, LORA_ALPHA, LORA_DROPOUT = 8, 16.0, 0.05
LORA_TARGETS = ("proj_self", "decoder.0", "decoder.2")
"""Layers carrying a skill's LoRA. With the LocHead and std this gives 9,336 trainable parameters per Go2 skill
(paper: 9,379); see `parameter_counts` and the README for the layout and the search behind the choice."""
TRAIN_MODES = ("base", "adapter", "full", "head")
"""base: backbone + LocHead + std (LoRA off), normalisers update; adapter: LoRA + LocHead + std on a frozen backbone;
full: everything (backbone, LoRA, LocHead, std); head: LocHead + std only (LoRA off). Normalisers are frozen in all
modes but base."""


def attend_one_query(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, present: torch.Tensor,
                     scale: float) -> torch.Tensor:
    """Multi-head attention of one query per row over T keys: q (B, H, dh), k and v (B, T, H, dh), present (B, T)
    bool -> (B, H * dh). Written as broadcast products and sums: with T <= 5 keys, batched matmuls and fused
    attention kernels (tiled for long sequences) cost ~10x more on a GPU at training batch sizes (measured:
    benchmarks/results/learn_profile_h100_r3.txt)."""
    scores = (q.unsqueeze(1) * k).sum(-1) * scale  # (B, T, H)
    scores = scores.masked_fill(~present.unsqueeze(-1), float("-inf"))
    weights = torch.softmax(scores, dim=1)
    return (weights.unsqueeze(-1) * v).sum(1).flatten(1)


class SAGBackbone(nn.Module):
    """theta: token normalisers, per-type projections, self-query attention and the decoder; maps a flat robot
    observation (B, D) to h (B, 64)."""

    def __init__(self, embodiment: Embodiment, ally_slots: int = -1, lora_targets=LORA_TARGETS,
                 rank: int = LORA_RANK, alpha: float = LORA_ALPHA, dropout: float = LORA_DROPOUT):
        super().__init__()
        self.self_dim, self.ally_dim, self.goal_dim = embodiment.self_dim, embodiment.ally_dim, embodiment.goal_dim
        self.ally_slots = ally_slots
        """-1: compact layout (ally count read from the width); K >= 0: padded layout with K slots and a mask."""
        self.embed_dim, self.num_heads, self.head_dim = EMBED_DIM, NUM_HEADS, EMBED_DIM // NUM_HEADS
        self.score_scale = 1.0 / math.sqrt(self.head_dim)

        def linear(name: str, i: int, o: int) -> LoRALinear:
            return LoRALinear(i, o, rank if name in lora_targets else 0, alpha, dropout)

        self.norm_self = EmpiricalNormalization(self.self_dim)
        self.norm_ally = EmpiricalNormalization(self.ally_dim)
        self.norm_goal = EmpiricalNormalization(self.goal_dim)
        self.proj_self = linear("proj_self", self.self_dim, EMBED_DIM)
        self.proj_ally = linear("proj_ally", self.ally_dim, EMBED_DIM)
        self.proj_goal = linear("proj_goal", self.goal_dim, EMBED_DIM)
        self.attn_q = linear("attn_q", EMBED_DIM, EMBED_DIM)
        self.attn_k = linear("attn_k", EMBED_DIM, EMBED_DIM)
        self.attn_v = linear("attn_v", EMBED_DIM, EMBED_DIM)
        self.attn_o = linear("attn_o", EMBED_DIM, EMBED_DIM)
        dims = (2 * EMBED_DIM,) + DECODER_DIMS
        layers: list[nn.Module] = []
        for j in range(len(DECODER_DIMS)):
            layers += [linear(f"decoder.{2 * j}", dims[j], dims[j + 1]), nn.ELU()]
        self.decoder = nn.Sequential(*layers)
        unknown = set(lora_targets) - {n for n, m in self.named_modules() if isinstance(m, LoRALinear)}
        if unknown:
            raise ValueError(f"lora_targets {sorted(unknown)} are not linear layers of the SAG backbone")

    def split(self, x: torch.Tensor):
        """(B, D) -> self (B, S), allies (B, K, A), ally mask (B, K) bool, goal (B, G)."""
        B, D = x.shape
        S, A, G = self.self_dim, self.ally_dim, self.goal_dim
        K = self.ally_slots if self.ally_slots >= 0 else (D - S - G) // A
        expected = S + K * A + G + (K if self.ally_slots >= 0 else 0)
        if D != expected:
            raise ValueError(f"observation width {D} does not fit the SAG layout (self {S}, ally {A} x {K}, goal {G}"
                             f"{', mask' if self.ally_slots >= 0 else ''}): expected {expected}")
        allies = x[:, S:S + K * A].reshape(B, K, A)
        goal = x[:, S + K * A:S + K * A + G]
        if self.ally_slots >= 0:
            mask = x[:, S + K * A + G:] > 0.5
        else:
            mask = torch.ones(B, K, dtype=torch.bool, device=x.device)
        return x[:, :S], allies, mask, goal

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self_tok, allies, mask, goal = self.split(x)
        B, K = mask.shape
        s = self.proj_self(self.norm_self(self_tok))
        a = self.proj_ally(self.norm_ally(allies.reshape(B * K, self.ally_dim))).reshape(B, K, self.embed_dim)
        g = self.proj_goal(self.norm_goal(goal)).unsqueeze(1)
        context = torch.cat([a, g], dim=1)
        present = torch.cat([mask, torch.ones(B, 1, dtype=torch.bool, device=x.device)], dim=1)
        H, dh = self.num_heads, self.head_dim
        q = self.attn_q(s).reshape(B, H, dh)
        k = self.attn_k(context).reshape(B, K + 1, H, dh)
        v = self.attn_v(context).reshape(B, K + 1, H, dh)
        u = self.attn_o(attend_one_query(q, k, v, present, self.score_scale))
        return self.decoder(torch.cat([s, u], dim=-1))

    def update_normalization(self, x: torch.Tensor) -> None:
        self_tok, allies, mask, goal = self.split(x)
        self.norm_self.update(self_tok)
        self.norm_goal.update(goal)
        present = allies[mask]
        if present.shape[0] > 0:
            self.norm_ally.update(present)


class SAGNet(nn.Module):
    """Backbone theta + LocHead: flat observation (B, D) -> action mean (B, action_dim)."""

    def __init__(self, embodiment: Embodiment, ally_slots: int = -1, lora_targets=LORA_TARGETS):
        super().__init__()
        self.backbone = SAGBackbone(embodiment, ally_slots, lora_targets)
        self.head = nn.Linear(DECODER_DIMS[-1], embodiment.action_dim)
        nn.init.orthogonal_(self.head.weight, gain=0.01)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.backbone(x))


def lora_layers(module: nn.Module) -> dict[str, LoRALinear]:
    """Named LoRA-carrying layers (rank > 0)."""
    return {n: m for n, m in module.named_modules() if isinstance(m, LoRALinear) and m.rank > 0}


class SAGActor(MLPModel):
    """rsl-rl actor: `MLPModel`'s observation-group concat, Gaussian distribution and export hooks around a `SAGNet`.

    Config keys (rsl-rl passes them as kwargs): embodiment ('go2' | 'point'), ally_slots (-1 compact, else padded),
    mode (one of `TRAIN_MODES`), lora_targets, distribution_cfg.
    """

    def __init__(self, obs, obs_groups, obs_set, output_dim, embodiment: str = "go2", ally_slots: int = -1,
                 mode: str = "adapter", lora_targets=LORA_TARGETS, distribution_cfg: dict | None = None):
        super().__init__(obs, obs_groups, obs_set, output_dim, hidden_dims=[1], obs_normalization=False,
                         distribution_cfg=distribution_cfg)
        emb = EMBODIMENTS[embodiment]
        if output_dim != emb.action_dim:
            raise ValueError(f"env has {output_dim}-D actions but embodiment {embodiment!r} declares {emb.action_dim}")
        self.embodiment = embodiment
        self.lora_targets = tuple(lora_targets)
        self.mlp = SAGNet(emb, ally_slots, self.lora_targets)
        self.mlp.backbone.split(torch.zeros(1, self.obs_dim))  # validates the env's width against the layout
        self.set_mode(mode)

    def set_mode(self, mode: str) -> None:
        """Set which parameters train (see `TRAIN_MODES`)."""
        if mode not in TRAIN_MODES:
            raise ValueError(f"mode {mode!r}: use one of {TRAIN_MODES}")
        self.mode = mode
        backbone = self.mlp.backbone
        for name, p in backbone.named_parameters():
            is_lora = name.endswith("lora_A") or name.endswith("lora_B")
            p.requires_grad_(mode in ("adapter", "full") if is_lora else mode in ("base", "full"))
        for layer in lora_layers(backbone).values():
            layer.adapter_enabled = mode in ("adapter", "full")
        for p in self.mlp.head.parameters():
            p.requires_grad_(True)

    def update_normalization(self, obs) -> None:
        if self.mode == "base":
            self.mlp.backbone.update_normalization(torch.cat([obs[g] for g in self.obs_groups], dim=-1))

    def train(self, mode: bool = True):
        super().train(mode)
        if self.mode != "base":  # frozen normalisers never learn, even if rsl-rl calls update in train mode
            for m in (self.mlp.backbone.norm_self, self.mlp.backbone.norm_ally, self.mlp.backbone.norm_goal):
                m.eval()
        return self

    def trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def merged_net(self) -> SAGNet:
        """A copy of the policy net with every adapter folded into its base weights (for export)."""
        import copy

        from .lora import merge_lora

        net = copy.deepcopy(self.mlp).eval()
        if self.mode not in ("adapter", "full"):
            for layer in lora_layers(net).values():
                layer.adapter_enabled = False
        return merge_lora(net)

    def _with_merged(self, fn, *args):
        import copy

        twin = copy.copy(self)
        twin._modules = dict(self._modules)
        twin._modules["mlp"] = self.merged_net()
        return fn(twin, *args)

    def as_jit(self):
        return self._with_merged(MLPModel.as_jit)

    def as_onnx(self, verbose: bool = False):
        return self._with_merged(MLPModel.as_onnx, verbose)


def parameter_counts(embodiment: str = "go2", lora_targets=LORA_TARGETS) -> dict[str, int]:
    """Policy parameter counts: backbone, LoRA, LocHead, std, total and trainable per skill (adapter mode)."""
    emb = EMBODIMENTS[embodiment]
    net = SAGNet(emb, -1, lora_targets)
    lora = sum(m.adapter_parameters() for m in lora_layers(net).values())
    backbone = sum(p.numel() for n, p in net.backbone.named_parameters() if "lora_" not in n)
    head = sum(p.numel() for p in net.head.parameters())
    std = emb.action_dim
    return {"backbone": backbone, "lora": lora, "head": head, "std": std, "total": backbone + lora + head + std,
            "trainable_per_skill": lora + head + std}
