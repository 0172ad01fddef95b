"""Hand-written LoRA for `nn.Linear`: y = x W^T + b + (alpha / r) * dropout(x) A^T B^T.

The frozen base (W, b) is never modified in place, so a backbone shared by many skills stays bit-identical while an
adapter trains. A fresh adapter has B = 0 (the layer equals its base) and A ~ Kaiming-uniform, as in Hu et al. 2022.
`merged()` folds the adapter into a plain `nn.Linear` for export.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


class LoRALinear(nn.Module):
    """A `nn.Linear` base plus one optional low-rank adapter (rank `rank`, scale `alpha / rank`)."""

    def __init__(self, in_features: int, out_features: int, rank: int = 0, alpha: float = 16.0, dropout: float = 0.0):
        super().__init__()
        self.base = nn.Linear(in_features, out_features)
        self.rank = rank
        self.scale = alpha / rank if rank > 0 else 0.0
        self.adapter_enabled = rank > 0
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        if rank > 0:
            self.lora_A = nn.Parameter(torch.empty(rank, in_features))
            self.lora_B = nn.Parameter(torch.zeros(out_features, rank))
            self.reset_adapter()
        else:
            self.register_parameter("lora_A", None)
            self.register_parameter("lora_B", None)

    def reset_adapter(self) -> None:
        """Fresh adapter: A Kaiming-uniform, B = 0, so the output equals the base."""
        if self.lora_A is not None:
            nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
            nn.init.zeros_(self.lora_B)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.base(x)
        if self.lora_A is not None and self.adapter_enabled:
            y = y + F.linear(F.linear(self.dropout(x), self.lora_A), self.lora_B) * self.scale
        return y

    def merged(self) -> nn.Linear:
        """A plain `nn.Linear` with W + (alpha / r) B A (a copy; self is unchanged)."""
        out = nn.Linear(self.base.in_features, self.base.out_features).to(self.base.weight.device)
        with torch.no_grad():
            w = self.base.weight.clone()
            if self.lora_A is not None and self.adapter_enabled:
                w += self.scale * (self.lora_B @ self.lora_A)
            out.weight.copy_(w)
            out.bias.copy_(self.base.bias)
        return out

    def adapter_parameters(self) -> int:
        return 0 if self.lora_A is None else self.lora_A.numel() + self.lora_B.numel()


def merge_lora(module: nn.Module) -> nn.Module:
    """Replace every `LoRALinear` inside `module` (in place) by its merged `nn.Linear`; returns `module`."""
    for name, child in list(module.named_children()):
        if isinstance(child, LoRALinear):
            setattr(module, name, child.merged())
        else:
            merge_lora(child)
    return module
