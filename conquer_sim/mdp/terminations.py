"""Terminations and the maintained-success rule (pure torch functions).

- time_out: the episode reached `max_episode_steps` control steps (a truncation: values bootstrap).
- task_success: the object's centre stayed within `tolerance` of the target in the xy plane for `hold_steps`
  consecutive control steps; fires on that step (with the `maintain_box` event) and ends the episode.
- robot_falling: any robot's base or thigh touches the terrain (contact force above `CONTACT_FORCE_THRESHOLD`), or
  its base tilts more than `MAX_TILT` from upright. Contact with the object never terminates.
"""

from __future__ import annotations

import math

import torch

CONTACT_FORCE_THRESHOLD = 1.0
"""N, Isaac Lab's illegal-contact threshold."""
MAX_TILT = math.radians(60.0)
"""rad between the base's z axis and world up beyond which the robot counts as fallen."""


def update_hold_counter(counter: torch.Tensor, in_tolerance: torch.Tensor) -> torch.Tensor:
    """Consecutive in-tolerance steps: +1 inside, back to 0 as soon as the object leaves the tolerance."""
    return torch.where(in_tolerance, counter + 1, torch.zeros_like(counter))


def success(counter: torch.Tensor, hold_steps: int) -> torch.Tensor:
    """(E,) the maintained-success event: true exactly on the `hold_steps`-th consecutive in-tolerance step."""
    return counter >= hold_steps


def projected_gravity_z(base_quat: torch.Tensor) -> torch.Tensor:
    """(..., ) z of gravity in the base frame (-1 upright) from xyzw quaternions (..., 4): the closed form of
    R^T (0, 0, -1)."""
    qx, qy = base_quat[..., 0], base_quat[..., 1]
    return 2.0 * (qx * qx + qy * qy) - 1.0


def touching(illegal_contact_force: torch.Tensor) -> torch.Tensor:
    """(E, n) a robot's base or a thigh touches the terrain: `illegal_contact_force` (E, n, k) force norms (N)."""
    return (illegal_contact_force > CONTACT_FORCE_THRESHOLD).any(dim=-1)


def tilted(projected_gravity_z: torch.Tensor) -> torch.Tensor:
    """(E, n) a robot's base tilts more than `MAX_TILT` from upright."""
    return projected_gravity_z > -math.cos(MAX_TILT)


def fallen(illegal_contact_force: torch.Tensor, projected_gravity_z: torch.Tensor) -> torch.Tensor:
    """(E,) any robot fell. `illegal_contact_force` (E, n, k) terrain force norms on base/thighs (N);
    `projected_gravity_z` (E, n): -1 when upright."""
    return (touching(illegal_contact_force) | tilted(projected_gravity_z)).any(dim=-1)
