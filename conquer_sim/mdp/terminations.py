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


def fallen(illegal_contact_force: torch.Tensor, projected_gravity_z: torch.Tensor) -> torch.Tensor:
    """(E,) any robot fell. `illegal_contact_force` (E, n, k) terrain force norms on base/thighs (N);
    `projected_gravity_z` (E, n): -1 when upright."""
    touch = (illegal_contact_force > CONTACT_FORCE_THRESHOLD).any(dim=-1)
    tilted = projected_gravity_z > -math.cos(MAX_TILT)
    return (touch | tilted).any(dim=-1)
