"""Per-embodiment observation-token and action sizes, declared in one place (pure Python: the policy reads it too).

Token layouts follow the paper's Table "SAG per-agent observation interface"; field sizes are listed in order, and
the flat per-robot vector is [self, ally_1 .. ally_{n-1}, goal].
"""

from __future__ import annotations

from dataclasses import dataclass

HEIGHT_SCAN_POINTS = 17 * 11
"""Isaac Lab's GridPattern 1.6 m x 1.0 m at 0.1 m: 17 x 11 = 187 rays."""

GOAL_FIELDS = (
    ("object_rel_pos", 3), ("object_vel", 3), ("object_rel_quat", 4), ("target_rel_pos", 3),
    ("object_to_target", 3), ("planar_distance", 1), ("hold_indicator", 1), ("mass", 1), ("half_extents", 3),
    ("nearest_face_normal", 3), ("nearest_face_distance", 1), ("object_ang_vel", 3),
)


@dataclass(frozen=True)
class Embodiment:
    """Token and action sizes of one embodiment."""

    name: str
    action_dim: int
    self_fields: tuple[tuple[str, int], ...]
    ally_fields: tuple[tuple[str, int], ...]
    goal_fields: tuple[tuple[str, int], ...] = GOAL_FIELDS

    @property
    def self_dim(self) -> int:
        return sum(n for _, n in self.self_fields)

    @property
    def ally_dim(self) -> int:
        return sum(n for _, n in self.ally_fields)

    @property
    def goal_dim(self) -> int:
        return sum(n for _, n in self.goal_fields)

    def obs_dim(self, num_robots: int) -> int:
        """Flat per-robot observation size: 265 / 290 / 315 / 340 for 1-4 Go2."""
        return self.self_dim + (num_robots - 1) * self.ally_dim + self.goal_dim


GO2 = Embodiment(
    name="go2", action_dim=12,
    self_fields=(("base_lin_vel", 3), ("base_ang_vel", 3), ("projected_gravity", 3), ("joint_pos_rel", 12),
                 ("joint_vel", 12), ("contact_force_norm", 1), ("contact_normal", 3), ("prev_action", 12),
                 ("height_scan", HEIGHT_SCAN_POINTS)),
    ally_fields=(("ally_rel_pos", 3), ("ally_rel_vel", 3), ("ally_rel_quat", 4), ("ally_face_normal", 3),
                 ("ally_prev_action", 12)),
)
POINT = Embodiment(
    name="point", action_dim=3,
    self_fields=(("base_lin_vel", 3), ("base_ang_vel", 3), ("projected_gravity", 3), ("contact_force_norm", 1),
                 ("contact_normal", 3), ("prev_action", 3), ("height_scan", HEIGHT_SCAN_POINTS)),
    ally_fields=(("ally_rel_pos", 3), ("ally_rel_vel", 3), ("ally_rel_quat", 4), ("ally_face_normal", 3),
                 ("ally_prev_action", 3)),
)
EMBODIMENTS = {"go2": GO2, "point": POINT}


def get_embodiment(name: str) -> Embodiment:
    try:
        return EMBODIMENTS[name]
    except KeyError:
        raise KeyError(f"unknown embodiment {name!r}; known: {sorted(EMBODIMENTS)}") from None


TEAM_OBJECT_DIM = 18
"""Object/target part of the critic's team state: offset to target 3, linear velocity 3, angular velocity 3,
orientation quaternion 4, mass 1, half extents 3, hold indicator 1 (see `mdp.observations.team_state`)."""


def team_robot_dim(embodiment: Embodiment) -> int:
    """Per-robot part of the team state: the self token, position relative to the object 3, heading cos and sin."""
    return embodiment.self_dim + 5


def team_dim(embodiment: Embodiment, num_robots: int) -> int:
    """Width of the centralized team state of an n-robot world."""
    return num_robots * team_robot_dim(embodiment) + TEAM_OBJECT_DIM
