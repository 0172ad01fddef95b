"""Backbone artifacts and skills as safetensors files (no pickle: loading never executes code).

- Backbone file: `backbone.*` (theta incl. token-normaliser statistics), the base LocHead `head.*` and `std` (copied
  into every fresh adapter), the base critic `critic.*`. Its identity is `backbone_hash`, a SHA-256 over theta's
  tensors only (names, dtypes, shapes, bytes), so the same weights always give the same id.
- Skill file: phi = `lora.<layer>.A|B`, `head.*`, `std`, plus the skill's `critic.*` (used to warm-start a transfer);
  mode `full` skills also carry their own `backbone.*`. Metadata records the backbone hash it belongs to; loading a
  skill onto another backbone is refused.
Every file carries `content_sha256` over all its tensors, so a flipped byte in tensor data is detected on load.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .modules.sag import SAGActor, lora_layers

BACKBONE_FORMAT = "conquer-backbone/1"
SKILL_FORMAT = "conquer-skill/1"


class ArtifactError(ValueError):
    """A backbone or skill file is corrupted, of another layout, or belongs to another backbone."""


def tensor_hash(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 (hex) over sorted names, dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().to("cpu").contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def backbone_tensors(actor: SAGActor) -> dict[str, torch.Tensor]:
    return {k: v for k, v in actor.mlp.backbone.state_dict().items() if "lora_" not in k}


def backbone_hash(actor: SAGActor) -> str:
    """Short id (16 hex) of the actor's current backbone theta."""
    return tensor_hash(backbone_tensors(actor))[:16]


def _prefixed(prefix: str, sd: dict) -> dict[str, torch.Tensor]:
    return {f"{prefix}.{k}": v.detach().to("cpu").contiguous().clone() for k, v in sd.items()}


def _head_tensors(actor: SAGActor) -> dict[str, torch.Tensor]:
    out = _prefixed("head", actor.mlp.head.state_dict())
    out["std"] = actor.distribution.std_param.detach().to("cpu").clone()
    return out


def _write(path: Path, tensors: dict, metadata: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {k: v if isinstance(v, str) else json.dumps(v) for k, v in metadata.items()}
    meta["content_sha256"] = tensor_hash(tensors)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_artifact(path, expected_format: str) -> tuple[dict[str, torch.Tensor], dict]:
    """Tensors and metadata of a backbone or skill file, checked for format and content hash."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: no such file")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise ArtifactError(f"{path}: not a readable safetensors file ({e})") from None
    if meta.get("format") != expected_format:
        raise ArtifactError(f"{path}: format {meta.get('format')!r}, expected {expected_format!r}")
    if tensor_hash(tensors) != meta.get("content_sha256"):
        raise ArtifactError(f"{path}: content checksum mismatch (the file is corrupted or was edited)")
    return tensors, meta


def _load_into(module: torch.nn.Module, prefix: str, tensors: dict, path, skip_lora: bool = False) -> None:
    """Load the `prefix.*` tensors into `module`, requiring exactly its keys and shapes (LoRA keys aside if asked)."""
    sd = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
    own = {k: v for k, v in module.state_dict().items() if not (skip_lora and "lora_" in k)}
    bad = [k for k in own if k not in sd or sd[k].shape != own[k].shape]
    extra = [k for k in sd if k not in own]
    if bad or extra:
        detail = ", ".join(f"{k}: file {tuple(sd[k].shape) if k in sd else 'missing'} vs model {tuple(own[k].shape)}"
                           for k in bad[:3])
        raise ArtifactError(f"{path}: '{prefix}' tensors do not match this model's layout ({detail}"
                            f"{'; unexpected ' + str(extra[:3]) if extra else ''})")
    module.load_state_dict(sd, strict=not skip_lora)


def _check_embodiment(meta: dict, actor: SAGActor, path) -> None:
    if meta.get("embodiment") != actor.embodiment:
        raise ArtifactError(f"{path}: made for embodiment {meta.get('embodiment')!r}, this policy is "
                            f"{actor.embodiment!r}")


def save_backbone(path, actor: SAGActor, critic, info: dict | None = None) -> str:
    """Write theta + base LocHead/std + base critic; returns the backbone hash."""
    tensors = _prefixed("backbone", backbone_tensors(actor))
    tensors.update(_head_tensors(actor))
    tensors.update(_prefixed("critic", critic.mlp.state_dict()))
    h = backbone_hash(actor)
    _write(path, tensors, {"format": BACKBONE_FORMAT, "embodiment": actor.embodiment, "backbone_hash": h,
                           "info": info or {}})
    return h


def load_backbone(path, actor: SAGActor, critic=None) -> str:
    """Load theta, the base LocHead/std (a fresh adapter: LoRA B = 0) and optionally the base critic."""
    tensors, meta = read_artifact(path, BACKBONE_FORMAT)
    _check_embodiment(meta, actor, path)
    _load_into(actor.mlp.backbone, "backbone", tensors, path, skip_lora=True)
    _load_into(actor.mlp.head, "head", tensors, path)
    with torch.no_grad():
        actor.distribution.std_param.copy_(tensors["std"])
    for layer in lora_layers(actor.mlp).values():
        layer.reset_adapter()
    if critic is not None:
        _load_into(critic.mlp, "critic", tensors, path)
    h = backbone_hash(actor)
    if h != meta["backbone_hash"]:
        raise ArtifactError(f"{path}: backbone hash {h} differs from the recorded {meta['backbone_hash']}")
    return h



def skill_tensors(actor: SAGActor, critic=None) -> dict[str, torch.Tensor]:
    """phi of the actor's current skill (+ the critic and, for mode `full`, the backbone)."""
    tensors = {}
    for name, layer in lora_layers(actor.mlp.backbone).items():
        tensors[f"lora.{name}.A"] = layer.lora_A.detach().to("cpu").clone()
        tensors[f"lora.{name}.B"] = layer.lora_B.detach().to("cpu").clone()
    tensors.update(_head_tensors(actor))
    if critic is not None:
        tensors.update(_prefixed("critic", critic.mlp.state_dict()))
    if actor.mode == "full":
        tensors.update(_prefixed("backbone", backbone_tensors(actor)))
    return tensors


def skill_metadata(actor: SAGActor, backbone: str, info: dict | None = None) -> dict:
    return {"format": SKILL_FORMAT, "embodiment": actor.embodiment, "backbone_hash": backbone, "mode": actor.mode,
            "lora_targets": list(actor.lora_targets), "info": info or {}}


def save_skill(path, actor: SAGActor, critic=None, backbone: str | None = None, info: dict | None = None) -> None:
    """Write the actor's skill; `backbone` is the hash of theta it was trained on (default: the actor's own)."""
    _write(path, skill_tensors(actor, critic), skill_metadata(actor, backbone or backbone_hash(actor), info))


def apply_skill(tensors: dict, meta: dict, actor: SAGActor, critic=None, source="skill") -> None:
    """Load phi (and the critic if given) into the actor; refuses a skill of another backbone or layout."""
    _check_embodiment(meta, actor, source)
    if meta.get("mode") == "full":
        _load_into(actor.mlp.backbone, "backbone", tensors, source, skip_lora=True)
    elif meta["backbone_hash"] != backbone_hash(actor):
        raise ArtifactError(f"{source}: belongs to backbone {meta['backbone_hash']}, but this policy's backbone is "
                            f"{backbone_hash(actor)}; load the matching backbone (--backbone) first")
    if json.loads(meta.get("lora_targets", "[]")) != list(actor.lora_targets):
        raise ArtifactError(f"{source}: LoRA targets {meta.get('lora_targets')} differ from the policy's "
                            f"{list(actor.lora_targets)}")
    with torch.no_grad():
        for name, layer in lora_layers(actor.mlp.backbone).items():
            for part in ("A", "B"):
                t = tensors.get(f"lora.{name}.{part}")
                dst = getattr(layer, f"lora_{part}")
                if t is None or t.shape != dst.shape:
                    raise ArtifactError(f"{source}: lora.{name}.{part} missing or of shape "
                                        f"{None if t is None else tuple(t.shape)}, expected {tuple(dst.shape)}")
                dst.copy_(t)
        _load_into(actor.mlp.head, "head", tensors, source)
        actor.distribution.std_param.copy_(tensors["std"])
    if critic is not None and any(k.startswith("critic.") for k in tensors):
        _load_into(critic.mlp, "critic", tensors, source)


def load_skill(path, actor: SAGActor, critic=None) -> dict:
    """Load a skill file into the actor (see `apply_skill`); returns its metadata (JSON fields decoded)."""
    tensors, meta = read_artifact(path, SKILL_FORMAT)
    apply_skill(tensors, meta, actor, critic, source=path)
    return {k: (json.loads(v) if k in ("info", "lora_targets") else v) for k, v in meta.items()}


def write_skill_file(path, tensors: dict, meta: dict) -> None:
    """Write a skill file from tensors and metadata as `read_artifact` returned them (e.g. from a library entry)."""
    _write(path, tensors, {k: v for k, v in meta.items() if k != "content_sha256"})
