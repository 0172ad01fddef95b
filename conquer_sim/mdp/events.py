"""Events / domain randomization at startup, at reset and at intervals. All off by default (the canonical benchmark).

- startup: terrain-contact friction of every shape of a world scaled from `friction_range` (per world), Go2/point
  base mass offset from `base_mass_offset_range` (kg, per robot);
- reset: object mass scaled from `object_mass_scale_range` (per world; the goal token's mass follows);
- interval: every `push_interval_s` (uniform range, per world) each robot's base gets a planar velocity kick drawn
  from +-`push_velocity` (m/s), Isaac Lab's push_robot.
Model changes are announced to MuJoCo-Warp with `solver.notify_model_changed`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from newton import ModelFlags


@dataclass(frozen=True)
class EventConfig:
    friction_range: tuple[float, float] | None = None
    """Sliding friction coefficient range per world (startup)."""
    base_mass_offset_range: tuple[float, float] | None = None
    """kg added to every robot base (startup)."""
    object_mass_scale_range: tuple[float, float] | None = None
    """Factor on the object's mass and inertia (reset)."""
    push_interval_s: tuple[float, float] | None = None
    """Seconds between base pushes (interval)."""
    push_velocity: float = 0.5
    """m/s, max planar velocity kick of a push."""


def _uniform(env, shape, lo, hi):
    return env.draw(*shape) * (hi - lo) + lo


def apply_startup(env) -> None:
    """Draw the startup events. Repeatable (`PushEnv.reseed`): every model value is set from the model's own
    value saved at the first call, never changed in place twice."""
    cfg, model = env.events, env.sim.model
    changed = 0
    if cfg.friction_range is not None:
        mu = env.sim.view(model.shape_material_mu)
        shape_world = torch.as_tensor(model.shape_world.numpy(), device=env.device, dtype=torch.long)
        per_world = _uniform(env, (env.num_envs,), *cfg.friction_range)
        own = shape_world >= 0
        mu[own] = per_world[shape_world[own]]
        changed |= ModelFlags.SHAPE_PROPERTIES
    if cfg.base_mass_offset_range is not None:
        mass = env.sim.view(model.body_mass)
        inv = env.sim.view(model.body_inv_mass)
        ids = env.base_ids.reshape(-1)
        if env._base_mass0 is None:
            env._base_mass0 = mass[ids].clone()
        mass[ids] = env._base_mass0 + _uniform(env, (ids.numel(),), *cfg.base_mass_offset_range)
        inv[ids] = 1.0 / mass[ids]
        changed |= ModelFlags.BODY_INERTIAL_PROPERTIES
    if changed:
        env.sim.solver.notify_model_changed(changed)
    if env._object_mass0 is None:  # the model's values, before any reset scaled them
        env._object_mass0 = env.sim.view(model.body_mass)[env.object_ids].clone()
        env._object_inertia0 = env.sim.view(model.body_inertia)[env.object_ids].clone()
    env.push_timer.copy_(_next_push(env))


def apply_reset(env, mask: torch.Tensor) -> None:
    cfg, model = env.events, env.sim.model
    if cfg.object_mass_scale_range is None:
        return
    drawn = _uniform(env, (env.num_envs,), *cfg.object_mass_scale_range)
    scale = torch.where(mask, drawn, env.object_mass / env._object_mass0)
    mass, inv = env.sim.view(model.body_mass), env.sim.view(model.body_inv_mass)
    inertia, inv_inertia = env.sim.view(model.body_inertia), env.sim.view(model.body_inv_inertia)
    ids = env.object_ids
    mass[ids] = env._object_mass0 * scale
    inv[ids] = 1.0 / mass[ids]
    inertia[ids] = env._object_inertia0 * scale[:, None, None]
    inv_inertia[ids] = torch.linalg.inv(inertia[ids])
    env.object_mass.copy_(mass[ids])
    env.sim.solver.notify_model_changed(ModelFlags.BODY_INERTIAL_PROPERTIES)


def _next_push(env) -> torch.Tensor:
    cfg = env.events
    if cfg.push_interval_s is None:
        return torch.full((env.num_envs,), float("inf"), device=env.device)
    return _uniform(env, (env.num_envs,), *cfg.push_interval_s)


def apply_interval(env) -> None:
    cfg = env.events
    if cfg.push_interval_s is None:
        return
    env.push_timer -= env.dt
    due = env.push_timer <= 0
    kick = _uniform(env, (env.num_envs, env.num_robots, 2), -cfg.push_velocity, cfg.push_velocity)
    kick = torch.where(due[:, None, None], kick, 0.0)
    dof0 = torch.as_tensor(env.scene.robot_dof_start, device=env.device)
    # free joint: the first three DoFs are the base's linear velocity; planar joint: x, y
    env.joint_qd[dof0] += kick[..., 0]
    env.joint_qd[dof0 + 1] += kick[..., 1]
    env.push_timer.copy_(torch.where(due, _next_push(env), env.push_timer))
