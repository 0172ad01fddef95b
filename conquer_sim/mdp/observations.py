"""Observation terms and SAG tokens: small pure functions over a `PushState` snapshot (torch, any device).

Frames: "body" = the robot base frame; "ego" = the ego robot's yaw-aligned frame (heading only, z up), used for all
relative quantities; "object" = the object's body frame. Units: m, m/s, rad/s, N, kg.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..embodiment import Embodiment
from .math import quat_mul, quat_conjugate, quat_rotate_inverse, rotate_z, yaw_of, yaw_quat, quat_rotate

HEIGHT_SCAN_OFFSET = 0.5
"""Isaac Lab's height_scan: sensor height - hit height - 0.5 m, clipped to [-1, 1]."""
CONTACT_FORCE_SCALE = 0.01
"""Contact-force norm observation in units of 100 N (keeps the term O(1))."""
CONTACT_MIN_FORCE = 1e-3
"""Below this (N) the contact normal is reported as zero."""


@dataclass
class PushState:
    """Everything the terms read, gathered once per control step. E worlds, n robots, J actuated joints."""

    base_pos: torch.Tensor  # (E, n, 3) world
    base_quat: torch.Tensor  # (E, n, 4) world, xyzw
    base_lin_vel: torch.Tensor  # (E, n, 3) world (COM velocity)
    base_ang_vel: torch.Tensor  # (E, n, 3) world
    joint_pos_rel: torch.Tensor  # (E, n, J) rad, relative to the default pose (J = 0 for point)
    joint_vel: torch.Tensor  # (E, n, J) rad/s
    prev_action: torch.Tensor  # (E, n, A) the action applied in this step
    object_force: torch.Tensor  # (E, n, 3) world, force of robot i on the object (N)
    object_pos: torch.Tensor  # (E, 3) world
    object_quat: torch.Tensor  # (E, 4)
    object_lin_vel: torch.Tensor  # (E, 3)
    object_ang_vel: torch.Tensor  # (E, 3)
    target_pos: torch.Tensor  # (E, 3) world; z = object centre height at reset
    in_tolerance: torch.Tensor  # (E,) bool, planar object-target distance <= tolerance
    object_mass: torch.Tensor  # (E,) kg
    half_extents: torch.Tensor  # (3,) m
    face_normals: torch.Tensor  # (F, 2) outward unit normals of the footprint's vertical faces, object frame
    face_offsets: torch.Tensor  # (F,) plane offsets: n . p = offset on the face
    height_scan: torch.Tensor  # (E, n, 187) terrain height under the scan grid (m, world z)


def heading(s: PushState) -> torch.Tensor:
    """(E, n) yaw of each robot (rad)."""
    return yaw_of(s.base_quat)


def to_ego(v: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """World vectors (..., 3) into the yaw-aligned frame with heading `yaw`."""
    return rotate_z(v, -yaw)


def nearest_face(s: PushState, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest vertical object face to world `points` (E, k, 3): its outward normal (E, k, 3, world) and the signed
    distance (E, k) of the point to it (> 0 outside). The face is the footprint edge whose plane the point is
    farthest outside of (max over faces of n . p - offset): exact inside and next to a face, a lower bound of the
    true distance off a corner."""
    q = s.object_quat[:, None, :].expand(-1, points.shape[1], -1)
    local = quat_rotate_inverse(q, points - s.object_pos[:, None, :])  # (E, k, 3)
    d = local[..., :2] @ s.face_normals.T - s.face_offsets  # (E, k, F)
    dist, idx = d.max(dim=-1)
    n2 = s.face_normals[idx]  # (E, k, 2)
    n_local = torch.cat([n2, torch.zeros_like(n2[..., :1])], dim=-1)
    return quat_rotate(q, n_local), dist


def self_token(s: PushState, emb: Embodiment) -> torch.Tensor:
    """(E, n, self_dim): body-frame velocities, projected gravity, joints, object contact, previous action, scan."""
    q = s.base_quat
    gravity = torch.tensor([0.0, 0.0, -1.0], device=q.device).expand_as(s.base_pos)
    force_on_robot = -s.object_force
    f_norm = force_on_robot.norm(dim=-1, keepdim=True)
    normal = torch.where(f_norm > CONTACT_MIN_FORCE, force_on_robot / f_norm.clamp(min=CONTACT_MIN_FORCE), 0.0)
    scan = (s.base_pos[..., 2:3] - s.height_scan - HEIGHT_SCAN_OFFSET).clamp(-1.0, 1.0)
    parts = [quat_rotate_inverse(q, s.base_lin_vel), quat_rotate_inverse(q, s.base_ang_vel),
             quat_rotate_inverse(q, gravity)]
    if emb.name == "go2":
        parts += [s.joint_pos_rel, s.joint_vel]
    parts += [f_norm * CONTACT_FORCE_SCALE, quat_rotate_inverse(q, normal), s.prev_action, scan]
    return torch.cat(parts, dim=-1)


def ally_tokens(s: PushState, emb: Embodiment) -> torch.Tensor:
    """(E, n, n-1, ally_dim): for ego i, the allies i+1, i+2, ... (mod n) in the ego frame."""
    E, n, _ = s.base_pos.shape
    if n == 1:
        return s.base_pos.new_zeros(E, 1, 0, emb.ally_dim)
    yaw = heading(s)
    order = (torch.arange(n, device=yaw.device)[:, None] + torch.arange(1, n, device=yaw.device)[None]) % n  # (n, n-1)
    ego_yaw = yaw[:, :, None].expand(-1, -1, n - 1)
    ally_pos, ally_vel = s.base_pos[:, order], s.base_lin_vel[:, order]  # (E, n, n-1, 3)
    ally_quat, ally_act = s.base_quat[:, order], s.prev_action[:, order]
    normals, _ = nearest_face(s, s.base_pos)  # (E, n, 3) world: the face nearest each robot
    rel_pos = to_ego(ally_pos - s.base_pos[:, :, None], ego_yaw)
    rel_vel = to_ego(ally_vel - s.base_lin_vel[:, :, None], ego_yaw)
    rel_quat = quat_mul(quat_conjugate(yaw_quat(ego_yaw)), ally_quat)
    ally_normal = to_ego(normals[:, order], ego_yaw)
    return torch.cat([rel_pos, rel_vel, rel_quat, ally_normal, ally_act], dim=-1)


def goal_token(s: PushState) -> torch.Tensor:
    """(E, n, 29): the object and target in the ego frame, object properties, nearest face to the ego robot."""
    E, n, _ = s.base_pos.shape
    yaw = heading(s)
    obj_pos = s.object_pos[:, None].expand(-1, n, -1)
    tgt = s.target_pos[:, None].expand(-1, n, -1)
    to_target = tgt - obj_pos
    to_target_planar = torch.cat([to_target[..., :2], torch.zeros_like(to_target[..., :1])], dim=-1)
    normals, dist = nearest_face(s, s.base_pos)
    ego_yaw_quat_inv = quat_conjugate(yaw_quat(yaw))
    return torch.cat([
        to_ego(obj_pos - s.base_pos, yaw),
        to_ego(s.object_lin_vel[:, None].expand(-1, n, -1), yaw),
        quat_mul(ego_yaw_quat_inv, s.object_quat[:, None].expand(-1, n, -1)),
        to_ego(tgt - s.base_pos, yaw),
        to_ego(to_target_planar, yaw),
        to_target[..., :2].norm(dim=-1, keepdim=True),
        s.in_tolerance[:, None, None].expand(-1, n, 1).float(),
        s.object_mass[:, None, None].expand(-1, n, 1),
        s.half_extents.expand(E, n, 3),
        to_ego(normals, yaw),
        dist[..., None],
        to_ego(s.object_ang_vel[:, None].expand(-1, n, -1), yaw),
    ], dim=-1)


def team_state(s: PushState, self_tok: torch.Tensor) -> torch.Tensor:
    """(E, n * (self_dim + 5) + 18) centralized critic state in the object-target frame of the world: every robot's
    self token, its position relative to the object and heading (cos, sin); the object's offset to the target,
    velocities, orientation, mass, half extents and hold indicator."""
    E, n, _ = s.base_pos.shape
    yaw = heading(s)
    robots = torch.cat([self_tok, s.base_pos - s.object_pos[:, None], torch.cos(yaw)[..., None],
                        torch.sin(yaw)[..., None]], dim=-1).reshape(E, -1)
    obj = torch.cat([s.target_pos - s.object_pos, s.object_lin_vel, s.object_ang_vel, s.object_quat,
                     s.object_mass[:, None], s.half_extents.expand(E, 3), s.in_tolerance[:, None].float()], dim=-1)
    return torch.cat([robots, obj], dim=-1)


def tokens(s: PushState, emb: Embodiment) -> dict[str, torch.Tensor]:
    """All observation groups of one step: the flat per-robot vector `policy` (E, n, D) = [self; allies; goal],
    the split SAG tokens `self`, `ally` (E, n, n-1, A), `goal`, and the centralized `team` state (E, T)."""
    self_tok = self_token(s, emb)
    ally = ally_tokens(s, emb)
    goal = goal_token(s)
    E, n = self_tok.shape[:2]
    flat = torch.cat([self_tok, ally.reshape(E, n, -1), goal], dim=-1)
    return {"policy": flat, "self": self_tok, "ally": ally, "goal": goal, "team": team_state(s, self_tok)}
