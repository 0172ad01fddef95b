"""The paper's 16 reward terms (Table "Reward terms used by the non-hierarchical 14-task simulation benchmark").

Each raw term is a pure function returning (E, n); the env multiplies it by its weight and by the control dt
(0.02 s), as the paper's reward manager does. Shared team terms (object progress, events) give every robot the same
value. Choices where the paper leaves a constant open (all in `RewardConfig`):

- `box_to_target_progress` is progress **per second**: (d_prev - d_now) / dt (m/s), so weight x dt x raw = 20 per
  metre the object gains on its target, independent of the control rate. Zero once maintained success fired.
- Event terms (`maintain_box`, `task_success`, `robot_falling`) compensate the dt scaling: raw = 1 / dt on the event
  step, so they pay exactly their weight (+20, +10, -10) once.
- `robot_falling` also pays the alive cost the episode would still have charged (remaining steps x |w_alive| x dt),
  so that falling early never pays better than staying up (the alive term is a cost in the paper: -1 per second).
- coverage radius = the object's footprint circumradius + 0.5 m; moving threshold = 0.1 m/s; speeds clipped at
  1 m/s in `adaptive_heading` / `adaptive_activity`; `encourage_robot_height` = min(height above terrain, 0.5) m;
  `feet_air_time` as Isaac Lab's: sum over feet of (air time - 0.5 s) on touchdown.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .math import quat_rotate_inverse
from .observations import PushState

WEIGHTS = {
    "lin_vel_z_l2": -2.0,
    "ang_vel_xy_l2": -0.05,
    "flat_orientation_l2": -2.0,
    "dof_torques_l2": -2.0e-4,
    "dof_acc_l2": -2.5e-7,
    "action_rate_l2": -0.01,
    "feet_air_time": 0.01,
    "alive": -1.0,
    "lin_vel_heading_alignment": 0.5,
    "adaptive_heading": 2.5,
    "adaptive_activity": 1.0,
    "encourage_robot_height": 1.5,
    "box_to_target_progress": 20.0,
    "maintain_box": 20.0,
    "task_success": 10.0,
    "robot_falling": -10.0,
}
"""The paper's weights, in its table's order."""


@dataclass(frozen=True)
class RewardConfig:
    weights: dict = field(default_factory=lambda: dict(WEIGHTS))
    coverage_margin: float = 0.5
    """m added to the object's footprint circumradius to give the coverage radius."""
    moving_threshold: float = 0.1
    """m/s: below this planar speed `lin_vel_heading_alignment` pays nothing."""
    speed_clip: float = 1.0
    """m/s cap of the speeds rewarded by the adaptive terms."""
    height_cap: float = 0.5
    """m: `encourage_robot_height` saturates here."""
    air_time_threshold: float = 0.5
    """s, Isaac Lab's feet_air_time threshold."""


@dataclass
class RewardInputs:
    """Per-step quantities the reward terms need beyond the `PushState`."""

    state: PushState
    action: torch.Tensor  # (E, n, A)
    last_action: torch.Tensor  # (E, n, A) the action of the previous control step
    joint_acc: torch.Tensor  # (E, n, J) rad/s^2
    joint_torque: torch.Tensor  # (E, n, J) N m
    base_height: torch.Tensor  # (E, n) m above the terrain under the base
    feet_first_contact: torch.Tensor  # (E, n, 4) bool, touchdown this step
    feet_air_time: torch.Tensor  # (E, n, 4) s, air time that ended at this touchdown
    progress: torch.Tensor  # (E,) m/s, (d_prev - d_now) / dt of the planar object-target distance
    success_event: torch.Tensor  # (E,) bool, maintained success fired this step
    fall_event: torch.Tensor  # (E,) bool, a robot fell this step
    progress_enabled: torch.Tensor  # (E,) bool, False once maintained success fired
    remaining_steps: torch.Tensor  # (E,) control steps left in the episode after this one
    coverage_radius: float
    dt: float


def compute_terms(r: RewardInputs, cfg: RewardConfig) -> dict[str, torch.Tensor]:
    """Raw values (E, n) of the 16 terms, before weight x dt."""
    s = r.state
    E, n, _ = s.base_pos.shape
    v_body = quat_rotate_inverse(s.base_quat, s.base_lin_vel)
    w_body = quat_rotate_inverse(s.base_quat, s.base_ang_vel)
    g_body = quat_rotate_inverse(s.base_quat, torch.tensor([0.0, 0.0, -1.0], device=v_body.device).expand_as(v_body))
    v_xy = s.base_lin_vel[..., :2]
    speed = v_xy.norm(dim=-1)
    to_obj = s.object_pos[:, None, :2] - s.base_pos[..., :2]
    dist_obj = to_obj.norm(dim=-1)
    inside = dist_obj <= r.coverage_radius
    dir_obj = to_obj / dist_obj.clamp(min=1e-6)[..., None]
    team = lambda x: x.float()[:, None].expand(E, n)  # noqa: E731 - shared team term
    per_event = 1.0 / r.dt
    w_alive, w_fall = abs(cfg.weights["alive"]), abs(cfg.weights["robot_falling"])
    fall_raw = per_event + r.remaining_steps.float() * w_alive / max(w_fall, 1e-9)
    return {
        "lin_vel_z_l2": v_body[..., 2] ** 2,
        "ang_vel_xy_l2": (w_body[..., :2] ** 2).sum(-1),
        "flat_orientation_l2": (g_body[..., :2] ** 2).sum(-1),
        "dof_torques_l2": (r.joint_torque ** 2).sum(-1),
        "dof_acc_l2": (r.joint_acc ** 2).sum(-1),
        "action_rate_l2": ((r.action - r.last_action) ** 2).sum(-1),
        "feet_air_time": ((r.feet_air_time - cfg.air_time_threshold) * r.feet_first_contact.float()).sum(-1),
        "alive": torch.ones(E, n, device=v_body.device),
        "lin_vel_heading_alignment": torch.where(speed > cfg.moving_threshold,
                                                 v_body[..., 0] / speed.clamp(min=1e-6), 0.0),
        "adaptive_heading": torch.where(inside, 0.0, (v_xy * dir_obj).sum(-1).clamp(-cfg.speed_clip, cfg.speed_clip)),
        "adaptive_activity": torch.where(inside, speed.clamp(max=cfg.speed_clip), 0.0),
        "encourage_robot_height": r.base_height.clamp(min=0.0, max=cfg.height_cap),
        "box_to_target_progress": team(r.progress_enabled) * r.progress[:, None],
        "maintain_box": team(r.success_event) * per_event,
        "task_success": team(r.success_event) * per_event,
        "robot_falling": team(r.fall_event) * fall_raw[:, None],
    }


def weighted(terms: dict[str, torch.Tensor], cfg: RewardConfig, dt: float) -> dict[str, torch.Tensor]:
    """weight x dt x raw for every term with a nonzero weight."""
    return {k: v * (cfg.weights[k] * dt) for k, v in terms.items() if cfg.weights.get(k, 0.0) != 0.0}
