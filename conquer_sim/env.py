"""`PushEnv`: the vectorized multi-agent push-to-goal env over the Newton worlds of a `TaskSpec`.

actions (E, n, A) -> joint targets (go2: default pose + 0.25 a, in Isaac Lab's joint order) or planar velocity
commands (point: a in [-1, 1] x `assets.POINT_MAX_SPEED`, body frame) -> decimated physics (one captured graph)
-> `PushState` -> SAG tokens, the 16 reward terms, terminations, maintained success -> auto-reset of finished worlds.
Everything stays on the env's device as torch views of Warp arrays; the only host round trip per step is the
action check (`check_actions=True`, a NaN/inf test that must raise; `"deferred"` counts bad actions on the device
and `raise_on_bad_actions()` raises later, which is how training avoids a sync per step).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from . import assets
from .embodiment import HEIGHT_SCAN_POINTS, get_embodiment
from .mdp import events as ev
from .mdp import observations as obs_terms
from .mdp import rewards as rew
from .mdp import terminations as term
from .mdp.math import yaw_quat
from .scene import Scene, SolverSettings, build_scene
from .sim import Simulator
from .tasks import TaskSpec, get_task

ACTION_SCALE = 0.25
"""rad per unit action around the default pose (Isaac Lab's Go2)."""
ACTION_CLIP = 100.0
"""Actions are clipped to +-ACTION_CLIP (rsl-rl's clip_actions default for Isaac Lab envs)."""
SPAWN_JITTER = (0.05, 0.1)
"""Reset noise of robot starts: m in x/y, rad in yaw (on top of the ring layout, rotated with the object's yaw)."""


RECOMPILE_LIMIT = 64
"""Specialisations Dynamo keeps per compiled function before falling back to eager (torch's default is 8)."""


def _centered(u: torch.Tensor, half: float) -> torch.Tensor:
    """Uniform draws in [0, 1) mapped to [-half, half)."""
    return (2.0 * u - 1.0) * half


def fused(fn, compile: bool):
    """`fn` compiled with `torch.compile` (static shapes) when `compile`, falling back to eager with a warning if
    the compiler is unusable on this machine (e.g. no Triton or C compiler); `fn` itself otherwise."""
    if not compile:
        return fn
    import torch._dynamo

    # every task (team size, env count) is one more specialisation of the same code; a stream trains 15+ tasks
    torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, RECOMPILE_LIMIT)
    compiled = torch.compile(fn, dynamic=False)
    state = {"fn": compiled}

    def call(*args):
        try:
            return state["fn"](*args)
        except Exception as err:  # noqa: BLE001 - any compiler failure; eager re-raises real errors
            if state["fn"] is fn:
                raise
            warnings.warn(f"torch.compile of {fn.__name__} failed ({type(err).__name__}: {err}); running eager")
            state["fn"] = fn
            return fn(*args)

    return call


def height_scan_grid() -> torch.Tensor:
    """(187, 2) ray offsets (m) in the yaw-aligned base frame: x in [-0.8, 0.8], y in [-0.5, 0.5] at 0.1 m,
    x fastest."""
    xs = torch.arange(-0.8, 0.8 + 1e-6, 0.1)
    ys = torch.arange(-0.5, 0.5 + 1e-6, 0.1)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)
    assert grid.shape[0] == HEIGHT_SCAN_POINTS
    return grid


class PushEnv:
    """E worlds x n robots pushing one object to a sampled target.

    Step returns `(obs, rewards (E, n), terminated (E,), truncated (E,), info)`; `obs` is a dict with the flat
    per-robot vector `policy` (E, n, D), the SAG tokens `self` (E, n, S), `ally` (E, n, n-1, A), `goal` (E, n, G),
    and the centralized `team` state (E, T). `info["log"]` holds per-term episode sums and SR of the episodes that
    ended (running means, for TensorBoard), `info["episode_success"]` the per-world success flag of episodes that
    ended this step.
    """

    def __init__(self, spec: TaskSpec | str, num_envs: int | None = None, device: str = "cpu", seed: int = 0,
                 events: ev.EventConfig | None = None, reward_cfg: rew.RewardConfig | None = None,
                 settings: SolverSettings | None = None, use_graph: bool = True,
                 check_actions: bool | str = True,
                 compile: bool | None = None, host_draws: bool = False):
        self.spec = get_task(spec) if isinstance(spec, str) else spec
        self.num_envs = num_envs or self.spec.default_num_envs
        self.num_robots = self.spec.num_robots
        self.embodiment = get_embodiment(self.spec.embodiment)
        self.action_dim = self.embodiment.action_dim
        self.obs_dim = self.embodiment.obs_dim(self.num_robots)
        self.max_episode_steps = self.spec.max_episode_steps
        self.dt = self.spec.control_dt
        self.reward_cfg = reward_cfg or rew.RewardConfig()
        self.events = events or ev.EventConfig()
        self.check_actions = check_actions
        self.scene: Scene = build_scene(self.spec, self.num_envs, device=device, settings=settings)
        self.sim = Simulator(self.scene, use_graph=use_graph, external_wrenches=False)
        self.device = self.sim.view(self.sim.state_0.body_q).device
        self._closed = False
        self.host_draws = host_draws
        """Draw the episodes' random numbers with a CPU generator and copy them to the device: one seed then gives the
        same episodes on CPU and CUDA, whose generators (mt19937, Philox) draw different numbers from one seed.
        Off by default (training and the stream's evaluations draw on the device); on CPU it changes nothing."""
        self._init_buffers(seed)
        compile = self.device.type == "cuda" if compile is None else compile
        self._evaluate_step = fused(self._evaluate, compile)
        self._observe_all = fused(self._observe, compile)
        self._start_episodes = fused(self._new_episodes, compile)
        self._record_episode_ends = fused(self._episode_bookkeeping, compile)
        """The work around the physics (~750 small torch ops per step in eager mode) as four `torch.compile` units
        on CUDA (evaluation, episode statistics, observation, episode starts), where eager ops are launch-bound;
        eager on CPU, where kernel fusion buys little and compiling costs. The episode statistics (sums over all
        worlds) are a unit of their own: compiled inside the evaluation, their reductions to a few scalars appear
        to have taken the per-world evaluation into their kernel (Inductor fuses producers of a reduction's size
        into it; on CPU the evaluation was one fused kernel): on an H100 one reduction kernel named after the
        evaluation's ops took 168.5 us of the unit's 208 us per step at 4096 worlds
        (`benchmarks/results/env_profile_h100_flat4096_r1_deferred.txt`; the split is not yet timed on a GPU)."""
        ev.apply_startup(self)
        self.reset()

    # ------------------------------------------------------------------------------------------------------------
    def _init_buffers(self, seed: int):
        s, dev, E, n = self.scene, self.device, self.num_envs, self.num_robots
        t = lambda a, dtype=torch.long: torch.as_tensor(np.asarray(a), dtype=dtype, device=dev)  # noqa: E731
        self.generator = torch.Generator(device="cpu" if self.host_draws else dev)
        self.generator.manual_seed(seed)
        self.body_q = self.sim.view(self.sim.state_0.body_q)
        self.body_qd = self.sim.view(self.sim.state_0.body_qd)
        self.joint_q = self.sim.view(self.sim.state_0.joint_q)
        self.joint_qd = self.sim.view(self.sim.state_0.joint_qd)
        self.target_q = self.sim.view(self.sim.control.joint_target_q)
        self.target_qd = self.sim.view(self.sim.control.joint_target_qd)
        self.base_ids, self.object_ids = t(s.robot_base_ids), t(s.object_body_ids)
        self.coord_idx = t(s.robot_coord_start[..., None] + s.joint_coord_offsets)  # (E, n, J or 3)
        self.dof_idx = t(s.robot_dof_start[..., None] + s.joint_dof_offsets)
        self.robot_coord_start, self.object_coord_start = t(s.robot_coord_start), t(s.object_coord_start)
        pose_coords = [0, 1, 3, 4, 5, 6] if self.spec.embodiment == "go2" else [0, 1, 2]
        self._robot_pose_idx = self.robot_coord_start[..., None] + t(pose_coords)  # (E, n, 6 or 3) coords set at reset
        self._object_pose_idx = self.object_coord_start[:, None] + t(range(7))  # (E, 7) free joint of the object
        self._zero_qd = torch.zeros_like(self.joint_qd)
        self.default_q = self.joint_q.clone()  # model defaults (default pose, spawn ring)
        names = s.body_names
        body_ids = t(s.robot_body_ids)
        go2 = self.spec.embodiment == "go2"
        illegal = [i for i, b in enumerate(names) if b == "base" or b.endswith("_thigh")] if go2 else []
        feet = [i for i, b in enumerate(names) if b.endswith("_calf")] if go2 else []
        self._illegal_local, self._feet_local = t(illegal), t(feet)
        self.num_joints = len(s.joint_coord_offsets) if go2 else 0
        if go2:
            ke = self.sim.view(self.sim.model.joint_target_ke)
            kd = self.sim.view(self.sim.model.joint_target_kd)
            eff = self.sim.view(self.sim.model.joint_effort_limit)
            self._ke, self._kd, self._effort = ke[self.dof_idx], kd[self.dof_idx], eff[self.dof_idx]
            self.default_joint_pos = t(assets.GO2_DEFAULT_JOINT_POS, torch.float32)
        self.scan_grid = height_scan_grid().to(dev)
        self.scene.height_at(self.scan_grid)  # loads a rough terrain's height grid onto the device once
        self._point_max_speed = t(assets.POINT_MAX_SPEED, torch.float32)
        # spawn layout in the object frame (object yaw 0), rotated at each reset
        self.spawn_local = t(s.spawn_poses, torch.float32)  # (n, 3) x, y, yaw
        bump = self.spec.terrain.noise_range[1] if self.spec.terrain.kind == "rough" else 0.0  # highest rough bump (m)
        self.object_z0 = self.spec.object.size[2] / 2 + bump + 0.002
        poly = self.spec.object.footprint_polygon()
        normals, offsets = [], []
        for (x0, y0), (x1, y1) in zip(poly, poly[1:] + poly[:1]):
            nx, ny = y1 - y0, -(x1 - x0)
            norm = math.hypot(nx, ny)
            normals.append((nx / norm, ny / norm))
            offsets.append((nx * x0 + ny * y0) / norm)
        self.face_normals, self.face_offsets = t(normals, torch.float32), t(offsets, torch.float32)
        self.half_extents = t(self.spec.object.half_extents, torch.float32)
        self.coverage_radius = max(math.hypot(x, y) for x, y in poly) + self.reward_cfg.coverage_margin
        f = torch.zeros
        A = self.action_dim
        self.actions = f(E, n, A, device=dev)
        self.last_actions = f(E, n, A, device=dev)
        self.prev_joint_vel = f(E, n, self.num_joints, device=dev)
        self.episode_step = f(E, dtype=torch.long, device=dev)
        self.hold_counter = f(E, dtype=torch.long, device=dev)
        self.progress_enabled = torch.ones(E, dtype=torch.bool, device=dev)
        self.prev_distance = f(E, device=dev)
        self.contact_stale = torch.ones(E, dtype=torch.bool, device=dev)
        """Worlds reset since the last physics step: the contact sensors still hold the previous episode's
        contacts, so the first observation of an episode reports no robot-object contact."""
        self.target_pos = f(E, 3, device=dev)
        self.object_mass = torch.full((E,), self.spec.object.mass, device=dev)
        self.feet_air = f(E, n, len(feet), device=dev)
        self.feet_contact = torch.zeros(E, n, len(feet), dtype=torch.bool, device=dev)
        self.term_names = [k for k in rew.WEIGHTS if self.reward_cfg.weights.get(k, 0.0) != 0.0]
        self.episode_sums = f(len(self.term_names), E, device=dev)
        """(K, E) per-term episode sums (team mean over robots) in the order of `term_names`."""
        self.episode_return = f(E, device=dev)
        self.nan_resets = f((), dtype=torch.long, device=dev)
        self.episodes_done = f((), dtype=torch.long, device=dev)
        self.episodes_succeeded = f((), dtype=torch.long, device=dev)
        self._log_keys = self.term_names + ["success", "fall", "time_out", "return"]
        self._log_sums = f(len(self._log_keys), device=dev)
        self._log_count = f((), device=dev)
        self.log_decay = 0.99
        """Per-control-step decay of the finished-episode statistics in `info['log']`: an exponentially weighted
        mean over recent episode ends (time constant ~100 steps), with no host sync and no empty windows."""
        self.push_timer = f(E, device=dev)
        self.bad_action_steps = f((), dtype=torch.long, device=dev)
        """Control steps whose actions had a NaN/inf (counted with `check_actions="deferred"`)."""
        self._base_mass0 = self._object_mass0 = self._object_inertia0 = None  # model values (events.apply_startup)

    # ------------------------------------------------------------------------------------------------------------
    def _reset_worlds(self, mask: torch.Tensor):
        """Sample new episodes in the worlds of `mask` (E,) bool: object yaw, robot ring, target; no host sync.
        The random draws are eager (one generator stream, compiled or not), the sampling and buffer resets one
        compiled unit on CUDA, the simulator's reset Warp kernels."""
        E, n = self.num_envs, self.num_robots
        draw = self.draw
        u_yaw, u_x, u_y, u_ryaw = draw(E), draw(E, n), draw(E, n), draw(E, n)
        u_target = draw(E) if self.spec.target.kind == "ring" else draw(E, 2)
        q = self._start_episodes(mask, u_yaw, u_x, u_y, u_ryaw, u_target)
        self.sim.reset_worlds(mask, joint_q=q, joint_qd=self._zero_qd)
        ev.apply_reset(self, mask)

    def draw(self, *shape: int) -> torch.Tensor:
        """Uniform [0, 1) numbers of `shape` from the env's generator, on the env's device (`host_draws`)."""
        u = torch.rand(shape, generator=self.generator, device=self.generator.device)
        return u.to(self.device)

    def _new_episodes(self, mask, u_yaw, u_x, u_y, u_ryaw, u_target) -> torch.Tensor:
        """From uniform draws in [0, 1): the new episodes' joint coordinates (returned), targets and cleared
        buffers in the worlds of `mask`. Pure torch (compiled on CUDA)."""
        E = self.num_envs
        psi = _centered(u_yaw, math.pi)
        c, s = torch.cos(psi)[:, None], torch.sin(psi)[:, None]
        lx, ly, lyaw = self.spawn_local[:, 0], self.spawn_local[:, 1], self.spawn_local[:, 2]
        jx, jyaw = SPAWN_JITTER
        rx = c * lx - s * ly + _centered(u_x, jx)
        ry = s * lx + c * ly + _centered(u_y, jx)
        ryaw = lyaw + psi[:, None] + _centered(u_ryaw, jyaw)
        q = self.default_q.clone()
        if self.spec.embodiment == "go2":  # free joint: x, y (z from the default), quaternion
            robot_pose = torch.cat([rx[..., None], ry[..., None], yaw_quat(ryaw)], dim=-1)
        else:  # planar joint: x, y, yaw
            robot_pose = torch.stack([rx, ry, ryaw], dim=-1)
        q[self._robot_pose_idx] = robot_pose
        zero = torch.zeros_like(psi)
        q[self._object_pose_idx] = torch.cat([torch.stack([zero, zero, zero + self.object_z0], -1), yaw_quat(psi)], -1)
        # target: ring of radius r around the object (1 robot) or x, y in [-h, h] (teams)
        tgt = self.spec.target
        if tgt.kind == "ring":
            theta = u_target * (2 * math.pi)
            txy = torch.stack([tgt.radius * torch.cos(theta), tgt.radius * torch.sin(theta)], dim=-1)
        else:
            txy = _centered(u_target, tgt.half_range)
        new_target = torch.cat([txy, torch.full((E, 1), self.object_z0, device=txy.device)], dim=-1)
        m1 = mask[:, None]
        self.target_pos.copy_(torch.where(m1, new_target, self.target_pos))
        self.prev_distance.copy_(torch.where(mask, txy.norm(dim=-1), self.prev_distance))
        for buf in (self.episode_step, self.hold_counter, self.episode_return):
            buf.masked_fill_(mask, 0)
        self.progress_enabled |= mask
        self.contact_stale |= mask
        m3 = mask[:, None, None]
        for buf in (self.actions, self.last_actions, self.prev_joint_vel, self.feet_air):
            buf.copy_(torch.where(m3, 0.0, buf))
        self.feet_contact &= ~m3
        self.episode_sums.masked_fill_(mask, 0.0)
        return q

    def reset(self) -> dict:
        """Reset every world and return the observations."""
        self._reset_worlds(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        return self._observe_all()

    def reseed(self, seed: int) -> dict:
        """Start over exactly as a new env of the same spec and size built with `seed` would (same random
        stream, startup events redrawn, episode statistics and counters cleared, every world reset), without
        rebuilding the scene: on a GPU a fresh env costs a scene build, the solver's initialisation and a CUDA-graph
        capture. Returns the first observations, as the constructor leaves them."""
        self.generator.manual_seed(seed)
        for buf in (self.episode_sums, self.episode_return, self._log_sums, self._log_count, self.nan_resets,
                    self.episodes_done, self.episodes_succeeded, self.bad_action_steps):
            buf.zero_()
        self.object_mass.fill_(self.spec.object.mass)
        self._closed = False
        ev.apply_startup(self)
        return self.reset()

    # ------------------------------------------------------------------------------------------------------------
    def _gather(self) -> obs_terms.PushState:
        base = self.body_q[self.base_ids]
        vel = self.body_qd[self.base_ids]
        obj, ovel = self.body_q[self.object_ids], self.body_qd[self.object_ids]
        if self.num_joints:
            jp = self.joint_q[self.coord_idx] - self.default_joint_pos
            jv = self.joint_qd[self.dof_idx]
        else:
            jp = jv = base.new_zeros(self.num_envs, self.num_robots, 0)
        yaw = obs_terms.yaw_of(base[..., 3:7])
        c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
        gx, gy = self.scan_grid[:, 0], self.scan_grid[:, 1]
        pts = torch.stack([base[..., 0:1] + c * gx - s * gy, base[..., 1:2] + s * gx + c * gy], dim=-1)
        dist = (obj[:, None, :2] - self.target_pos[:, None, :2]).norm(dim=-1)[:, 0]
        return obs_terms.PushState(
            base_pos=base[..., :3], base_quat=base[..., 3:7], base_lin_vel=vel[..., :3], base_ang_vel=vel[..., 3:6],
            joint_pos_rel=jp, joint_vel=jv, prev_action=self.actions,
            object_force=torch.where(self.contact_stale[:, None, None], 0.0, self.sim.robot_object_forces()),
            object_pos=obj[:, :3], object_quat=obj[:, 3:7], object_lin_vel=ovel[:, :3], object_ang_vel=ovel[:, 3:6],
            target_pos=self.target_pos, in_tolerance=dist <= self.spec.success.tolerance, object_mass=self.object_mass,
            half_extents=self.half_extents, face_normals=self.face_normals, face_offsets=self.face_offsets,
            height_scan=self.scene.height_at(pts))

    # ------------------------------------------------------------------------------------------------------------
    def _validate(self, actions) -> torch.Tensor:
        if self._closed:
            raise RuntimeError("PushEnv.step() after close(); make a new env")
        shape = (self.num_envs, self.num_robots, self.action_dim)
        if not isinstance(actions, torch.Tensor):
            raise TypeError(f"actions must be a torch.Tensor of shape {shape}, got {type(actions).__name__}")
        if tuple(actions.shape) != shape:
            raise ValueError(f"actions have shape {tuple(actions.shape)}; this env needs (num_envs, num_robots, "
                             f"action_dim) = {shape}")
        if not actions.is_floating_point():
            raise TypeError(f"actions must be floating point, got {actions.dtype}")
        if actions.device != self.device:
            raise ValueError(f"actions are on {actions.device}; this env runs on {self.device} (use .to(env.device))")
        if self.check_actions == "deferred":
            self.bad_action_steps += ~torch.isfinite(actions).all()
            actions = actions.nan_to_num(0.0, 0.0, 0.0)
        elif self.check_actions and not bool(torch.isfinite(actions).all()):
            raise ValueError("actions contain NaN or inf (check the policy's outputs)")
        return actions.to(torch.float32).clamp(-ACTION_CLIP, ACTION_CLIP)

    def raise_on_bad_actions(self):
        """With `check_actions="deferred"`: raise if any step since construction had NaN/inf actions (one sync)."""
        bad = int(self.bad_action_steps)
        if bad:
            raise ValueError(f"{bad} control steps received NaN or inf actions (replaced by 0 in the simulation); "
                             "the policy diverged")

    def _apply_actions(self, a: torch.Tensor):
        if self.spec.embodiment == "go2":
            self.target_q[self.coord_idx] = self.default_joint_pos + ACTION_SCALE * a
        else:
            cmd = a.clamp(-1.0, 1.0) * self._point_max_speed
            yaw = self.joint_q[self.coord_idx[..., 2]]
            c, s = torch.cos(yaw), torch.sin(yaw)
            world = torch.stack([c * cmd[..., 0] - s * cmd[..., 1], s * cmd[..., 0] + c * cmd[..., 1], cmd[..., 2]], -1)
            self.target_qd[self.dof_idx] = world

    def _actuate(self, actions: torch.Tensor):
        """The physics half of `step`: check and store the actions, write the joint targets (or velocity commands),
        interval events, one decimated physics step."""
        a = self._validate(actions)
        self.last_actions.copy_(self.actions)
        self.actions.copy_(a)
        self._apply_actions(a)
        ev.apply_interval(self)
        self.sim.step()

    def step(self, actions: torch.Tensor):
        self._actuate(actions)
        reward, terminated, time_out, ends, team_terms = self._evaluate_step()
        info = self._record_episode_ends(*ends)
        info["time_outs"] = time_out
        info["reward_terms"] = dict(zip(self.term_names, team_terms.unbind(0)))
        # auto-reset, then one observation of every world: reset worlds show their new episode (rsl-rl / Isaac Lab
        # convention; rsl-rl bootstraps time-outs from the values it already has, so no terminal observation is kept)
        self._reset_worlds(info["episode_done"])
        return self._observe_all(), reward, terminated, time_out, info

    def _evaluate(self):
        """After the physics step, per world: success rule, terminations and the 16 reward terms; returns reward,
        terminated, time_out, the episode ends for `_episode_bookkeeping` and the team-mean terms (K, E). Pure torch
        over the env's buffers (compiled on CUDA as one unit)."""
        self.contact_stale.zero_()
        self.episode_step += 1
        st = self._gather()
        E, n = self.num_envs, self.num_robots

        # success rule and terminations
        self.hold_counter.copy_(term.update_hold_counter(self.hold_counter, st.in_tolerance))
        success = term.success(self.hold_counter, self.spec.success.hold_steps)
        if self.num_joints:
            tf = self.sim.terrain_forces().norm(dim=-1)  # (E, n, B)
            illegal = tf[..., self._illegal_local]
            contact = tf[..., self._feet_local] > term.CONTACT_FORCE_THRESHOLD
        else:
            illegal = st.base_pos.new_zeros(E, n, 0)
            contact = self.feet_contact
        fall = term.fallen(illegal, term.projected_gravity_z(st.base_quat)) & ~success
        time_out = (self.episode_step >= self.max_episode_steps) & ~success & ~fall
        nonfinite = self.sim.nonfinite_worlds()

        # rewards
        dist = (st.object_pos[:, :2] - self.target_pos[:, :2]).norm(dim=-1)
        progress = torch.where(self.progress_enabled, (self.prev_distance - dist) / self.dt, 0.0)
        self.prev_distance.copy_(dist)
        first_contact = contact & ~self.feet_contact
        air_at_touchdown = self.feet_air.clone()
        self.feet_air.copy_(torch.where(contact, 0.0, self.feet_air + self.dt))
        self.feet_contact.copy_(contact)
        if self.num_joints:
            torque = (self._ke * (self.target_q[self.coord_idx] - self.joint_q[self.coord_idx])
                      - self._kd * st.joint_vel).clamp(-self._effort, self._effort)
            acc = (st.joint_vel - self.prev_joint_vel) / self.dt
            self.prev_joint_vel.copy_(st.joint_vel)
        else:
            torque = acc = st.joint_vel
        base_height = st.base_pos[..., 2] - self.scene.height_at(st.base_pos[..., :2])
        inputs = rew.RewardInputs(
            state=st, action=self.actions, last_action=self.last_actions, joint_acc=acc, joint_torque=torque,
            base_height=base_height, feet_first_contact=first_contact, feet_air_time=air_at_touchdown,
            progress=progress, success_event=success, fall_event=fall, progress_enabled=self.progress_enabled.clone(),
            remaining_steps=(self.max_episode_steps - self.episode_step).clamp(min=0),
            coverage_radius=self.coverage_radius, dt=self.dt)
        terms = rew.weighted(rew.compute_terms(inputs, self.reward_cfg), self.reward_cfg, self.dt)
        stacked = torch.stack([terms[k] for k in self.term_names], dim=0)  # (K, E, n)
        reward = stacked.sum(dim=0)  # (E, n)
        team_terms = stacked.mean(dim=2)  # (K, E)
        self.progress_enabled &= ~success
        self.episode_sums += team_terms
        self.episode_return += reward.mean(dim=1)

        reward = torch.where(nonfinite[:, None], 0.0, reward)
        terminated = success | fall | nonfinite
        done = terminated | time_out
        return reward, terminated, time_out, (done, success, fall, time_out, nonfinite), team_terms

    def _observe(self) -> dict:
        """The observation groups of every world, NaN-free (a broken world's observation never reaches a learner)."""
        return {k: v.nan_to_num(0.0, 0.0, 0.0) for k, v in obs_terms.tokens(self._gather(), self.embodiment).items()}

    def _episode_bookkeeping(self, done, success, fall, time_out, broken) -> dict:
        """The finished episodes' statistics (sums over the worlds, decayed means for `info['log']`) and counters;
        the step's `info`. Pure torch (compiled on CUDA as one unit)."""
        d = done.float()
        self.nan_resets += broken.sum()
        self.episodes_done += done.sum()
        self.episodes_succeeded += success.sum()
        ends = torch.cat([self.episode_sums @ d, torch.stack([success.float().sum(), fall.float().sum(),
                                                              time_out.float().sum(), self.episode_return @ d])])
        self._log_sums.mul_(self.log_decay).add_(ends)
        self._log_count.mul_(self.log_decay).add_(d.sum())
        means = self._log_sums / self._log_count.clamp(min=1e-6)
        named = dict(zip(self._log_keys, means.unbind()))
        log = {f"Episode_Reward/{k}": named[k] for k in self.term_names}
        log["Metrics/success_rate"] = named["success"]
        log["Metrics/fall_rate"] = named["fall"]
        log["Metrics/time_out_rate"] = named["time_out"]
        log["Metrics/episode_return"] = named["return"]
        log["Metrics/nan_resets"] = self.nan_resets.float()
        return {"log": log, "episode_done": done, "episode_success": success & done,
                "episode_length": self.episode_step.clone(), "nan_resets": self.nan_resets.clone()}

    def close(self):
        self._closed = True

    # convenience for tests and scripts ---------------------------------------------------------------------------
    def zero_actions(self) -> torch.Tensor:
        return torch.zeros(self.num_envs, self.num_robots, self.action_dim, device=self.device)
