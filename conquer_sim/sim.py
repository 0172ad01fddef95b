"""The only stepping code: Model/State/Control, Newton collision pipeline + MuJoCo-Warp, one captured graph per
control step (a CUDA graph on GPU, Warp's CPU capture on CPU), per-world reset, overflow accounting and the NaN guard.

State tensors are zero-copy torch views of Warp arrays (`Simulator.view`): nothing crosses to the host in `step`.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

import mujoco_warp as mjw
import newton
from newton.sensors import SensorContact

from .scene import Scene


@wp.kernel
def _accumulate_overflow(step_bits: wp.array[wp.int32], acc: wp.array[wp.int32]):
    w = wp.tid()
    acc[w] = acc[w] | step_bits[w]


class Simulator:
    """Decimated physics stepping of a `Scene` with contact sensing.

    One `step()` advances every world by one control step (`decimation` physics steps of `sim_dt`, each split in
    `settings.substeps` solver steps), replayed as one captured graph (`use_graph`): a CUDA graph on GPU, Warp's
    CPU capture on CPU, which replays the step's ~500 kernel launches from C++ with eager stepping's results bit
    for bit (`tests/test_env.py::test_cpu_graph_steps_as_eager`).
    Sensors: robot-object contact forces (`object_contact`) and terrain contacts of every robot body
    (`terrain_contact`), both from `newton.sensors.SensorContact` over the pipeline's contacts.
    """

    SOLVER_LIMIT_BITS = int(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
    """Overflow bits that report an iteration limit reached (an accuracy note), not a buffer too small."""

    def __init__(self, scene: Scene, use_graph: bool = True, external_wrenches: bool = False):
        self.scene = scene
        spec, model, st = scene.spec, scene.model, scene.settings
        self.model = model
        self.device = model.device
        self.num_envs = scene.num_envs
        rough = spec.terrain.kind == "rough"
        self.nconmax = st.nconmax(spec.num_robots, rough)
        self.njmax = st.njmax(spec.num_robots, rough)
        self.solver = newton.solvers.SolverMuJoCo(
            model, solver="newton", use_mujoco_contacts=False, nconmax=self.nconmax, njmax=self.njmax,
            iterations=st.iterations, ls_iterations=st.ls_iterations, cone=st.cone, integrator=st.integrator,
            impratio=st.impratio)
        # Line-search exhaustion is a benign accuracy note that mujoco_warp would print from the kernel every step;
        # keep counting it through the OVERFLOW observable but silence the print.
        opt = self.solver.mjw_model.opt
        opt.warn_overflow = int(opt.warn_overflow) & ~int(mjw.OverflowType.LS_ITERATIONS)
        self.pipeline = newton.CollisionPipeline(model, rigid_contact_max=self.solver.get_max_contact_count(),
                                                 soft_contact_max=0, reduce_contacts=st.reduce_contacts)
        self.contacts = self.pipeline.contacts()
        self.physics_dt = spec.sim_dt / st.substeps
        self.steps_per_control = spec.decimation * st.substeps

        robot_bodies = [int(i) for i in scene.robot_body_ids.reshape(-1)]
        self.object_contact = SensorContact(model, sensing_bodies=[int(i) for i in scene.object_body_ids],
                                            counterpart_bodies=robot_bodies, request_contact_attributes=False)
        self.terrain_contact = SensorContact(model, sensing_bodies=robot_bodies,
                                             counterpart_shapes=[scene.ground_shape], request_contact_attributes=False)
        kinds = set(self.object_contact.solver_observable_kinds) | set(self.terrain_contact.solver_observable_kinds)
        kinds.add(newton.solvers.SolverMuJoCo.ObservableKind.OVERFLOW)
        self.observables = self.solver.observables(kinds=kinds, contacts=self.contacts)

        self.state_0, self.state_1 = model.state(), model.state()
        self._state_a, self._state_b = self.state_0, self.state_1
        self.control = model.control()
        newton.eval_fk(model, model.joint_q, model.joint_qd, self.state_0)
        self.overflow_bits = wp.zeros(self.num_envs, dtype=wp.int32, device=self.device)
        """OR of the solver's per-world overflow bits over the last control step."""
        self._world_mask = wp.zeros(self.num_envs + 1, dtype=wp.bool, device=self.device)
        self.body_wrench = wp.zeros_like(self.state_0.body_f) if external_wrenches else None
        """World-frame wrench (fx, fy, fz, tx, ty, tz; N, N m) applied at each body's COM in every physics step,
        when the simulator was made with `external_wrenches=True` (events write it through `view`)."""
        self.graph = None
        self._use_graph = use_graph
        # torch views of the buffers read every step, made once (`wp.to_torch` is host work `torch.compile` cannot
        # trace); state A stays `state_0` after every control step, so these views stay valid
        self._body_q_t, self._body_qd_t = self.view(self.state_0.body_q), self.view(self.state_0.body_qd)
        self._object_force_t = self.view(self.object_contact.force_matrix)  # (E, n*B, 3)
        self._terrain_force_t = self.view(self.terrain_contact.force_matrix)  # (E*n*B, 1, 3)
        # reset buffers: the per-world mask MuJoCo reads, the per-articulation mask eval_fk reads, joint-state views
        self._world_mask_t = self.view(self._world_mask)
        self._articulation_world = self.view(model.articulation_world).long()
        self._joint_mask = wp.zeros(model.articulation_count, dtype=wp.bool, device=self.device)
        self._joint_mask_t = self.view(self._joint_mask)
        self._joint_q_t, self._joint_qd_t = self.view(self.state_0.joint_q), self.view(self.state_0.joint_qd)
        self._overflow_t = self.view(self.overflow_bits)

    # ---------------------------------------------------------------------------------------------------------
    def _physics_step(self):
        self._collide()
        self._solve()

    def _collide(self):
        """The physics step's applied forces (cleared, or the external wrench) and contacts, from `state_0`
        (`benchmarks/contact_gap_profile.py` times this half and `_solve` apart)."""
        if self.body_wrench is None:
            self.state_0.clear_forces()
        else:
            wp.copy(self.state_0.body_f, self.body_wrench)
        self.pipeline.collide(self.state_0, self.contacts)

    def _solve(self):
        """Advance `state_0` by one physics step with `_collide`'s contacts; OR the overflow bits; swap the states."""
        self.solver.step(self.state_0, self.state_1, self.control, self.contacts, self.physics_dt,
                         observables=self.observables)
        wp.launch(_accumulate_overflow, dim=self.num_envs, inputs=[self.observables.overflow, self.overflow_bits],
                  device=self.device)
        self.state_0, self.state_1 = self.state_1, self.state_0

    def _control_step(self):
        self.overflow_bits.zero_()
        for _ in range(self.steps_per_control):
            self._physics_step()
        if self.state_0 is not self._state_a:  # odd step count: keep the views on state A valid
            self._state_a.assign(self.state_0)
            self.state_0, self.state_1 = self._state_a, self._state_b
        self.object_contact.update(self.state_0, self.contacts, observables=self.observables)
        self.terrain_contact.update(self.state_0, self.contacts, observables=self.observables)

    def step(self):
        """Advance all worlds by one control step (the first call captures the graph: exactly one step too)."""
        if not self._use_graph:
            self._control_step()
        elif self.graph is None:
            self._control_step()  # this call's step; compiles kernels and allocates outside the capture
            with wp.ScopedCapture(device=self.device) as capture:  # records the step without running it
                self._control_step()
            self.graph = capture.graph
        else:
            wp.capture_launch(self.graph)

    # ---------------------------------------------------------------------------------------------------------
    def view(self, arr: wp.array) -> torch.Tensor:
        """Zero-copy torch view of a Warp array."""
        return wp.to_torch(arr)

    def reset_worlds(self, world_mask: torch.Tensor, joint_q: torch.Tensor | None = None,
                     joint_qd: torch.Tensor | None = None):
        """Reset the worlds where `world_mask` (E,) bool is true: MuJoCo's warm-start/ctrl buffers are cleared and
        the joint state is set to the model defaults, or to `joint_q` / `joint_qd` (full flat arrays whose masked
        worlds' entries are used). No host synchronisation on CUDA; on CPU, where a host check is free, a mask with
        no world set returns at once (every kernel below is a per-world no-op then): 0.24-0.47 ms saved per control
        step (of ~7-10 ms) for 4 point-mini worlds, where most steps reset no world (benchmarks/cpu_reset.py)."""
        if self.device.is_cpu and not bool(world_mask.any()):
            return
        self._world_mask_t[: self.num_envs].copy_(world_mask)
        self.solver.reset(self.state_0, world_mask=self._world_mask)
        if joint_q is not None:
            sel = world_mask.repeat_interleave(self.scene.info["coords_per_world"])
            self._joint_q_t.copy_(torch.where(sel, joint_q, self._joint_q_t))
        if joint_qd is not None:
            sel = world_mask.repeat_interleave(self.scene.info["dofs_per_world"])
            self._joint_qd_t.copy_(torch.where(sel, joint_qd, self._joint_qd_t))
        self._joint_mask_t.copy_(world_mask[self._articulation_world])  # eval_fk's mask is per articulation
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0, mask=self._joint_mask)

    def overflowed_worlds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(E,) bool twice, over the last control step: worlds whose buffers overflowed (contacts or constraints
        dropped), and worlds whose solver stopped at an iteration limit (`SOLVER_LIMIT_BITS`). No host sync."""
        bits = self._overflow_t
        return (bits & ~self.SOLVER_LIMIT_BITS) != 0, (bits & self.SOLVER_LIMIT_BITS) != 0

    def nonfinite_worlds(self) -> torch.Tensor:
        """(E,) bool: worlds whose body poses or velocities are not finite."""
        bq, bqd = self._body_q_t.view(self.num_envs, -1), self._body_qd_t.view(self.num_envs, -1)
        return ~(torch.isfinite(bq).all(dim=1) & torch.isfinite(bqd).all(dim=1))

    def robot_object_forces(self) -> torch.Tensor:
        """(E, n, 3) world-frame contact force (N) on the object from robot i's bodies, as sensed on the object."""
        s = self.scene
        return self._object_force_t.view(s.num_envs, s.num_robots, -1, 3).sum(dim=2)

    def terrain_forces(self) -> torch.Tensor:
        """(E, n, B, 3) world-frame terrain contact force (N) on each robot body."""
        s = self.scene
        return self._terrain_force_t.view(s.num_envs, s.num_robots, -1, 3)
