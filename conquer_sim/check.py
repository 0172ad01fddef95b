"""`conquer check-env`: build a task's scene, hold the default pose, and report whether the physics is sane and fast.

Also the physics-only benchmark's core (`benchmarks/physics_throughput.py` calls `hold_pose`).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
import warp as wp

from .scene import Scene, SolverSettings, build_scene
from .sim import Simulator
from .tasks import TaskSpec


def hold_pose(spec: TaskSpec, num_envs: int, seconds: float, device: str, settings: SolverSettings | None = None,
              use_graph: bool = True, object_force: tuple[float, float] | None = None,
              timed_steps: int = 0, log=None) -> dict:
    """Hold the default pose (go2: PD targets = default pose; point: zero velocity) for `seconds` and measure.

    `object_force` (N, world x/y) pushes every object for the first half of the run, to check it moves and stops.
    Returns a JSON-able report; timings exclude the first (compiling) control step. With `timed_steps` > 0, a tight
    loop of that many control steps (no checks, one synchronisation) runs after the checked run and gives
    `control_steps_per_s`; otherwise it comes from the checked loop. `log` (a callable taking one line) reports each
    phase as it ends, so a run cut off mid-way (a device call's time limit) still shows where its time went.
    Every 10th control step samples its last physics step: contacts per world, and the solver's iteration count (its
    mean over worlds and the worst world's count per quarter of the checked run: on CUDA the solver loops until every
    world has converged).
    """
    def say(line: str) -> None:
        if log:
            log(f"{spec.task_id} x {num_envs}: {line}")

    t0 = time.perf_counter()
    scene = build_scene(spec, num_envs, device=device, settings=settings)
    build_s = time.perf_counter() - t0
    say(f"scene built in {build_s:.1f} s")
    t0 = time.perf_counter()
    sim = Simulator(scene, use_graph=use_graph, external_wrenches=object_force is not None)
    init_s = time.perf_counter() - t0
    say(f"solver initialised in {init_s:.1f} s")
    dev = sim.view(sim.state_0.body_q).device
    base_ids = torch.as_tensor(scene.robot_base_ids, device=dev)
    obj_ids = torch.as_tensor(scene.object_body_ids, device=dev)
    body_q = sim.view(sim.state_0.body_q)
    obj_start = body_q[obj_ids, :2].clone()

    steps = max(1, int(round(seconds / spec.control_dt)))
    h_min = torch.full((), math.inf, device=dev)
    h_max = torch.full((), -math.inf, device=dev)
    h_sum = torch.zeros((), device=dev)
    nan_resets = torch.zeros((), dtype=torch.long, device=dev)
    overflow_steps = torch.zeros((), dtype=torch.long, device=dev)
    solver_limit_steps = torch.zeros((), dtype=torch.long, device=dev)
    # MuJoCo-Warp's solver iterates (inside the CUDA graph's conditional loop) until the last world has converged,
    # so a step costs the worst world's iteration count: sampled at the control step's last physics step
    niter = sim.view(sim.solver.mjw_data.solver_niter)
    niter_mean = torch.zeros((), device=dev)
    niter_worst = torch.zeros(4, device=dev)  # sum of the worst world's count, per quarter of the checked run
    quarter_samples = [0, 0, 0, 0]
    contact_count = sim.view(sim.contacts.rigid_contact_count)  # (1,) all worlds' contacts of the last physics step
    contacts = torch.zeros((), dtype=torch.long, device=dev)

    wrench = sim.view(sim.body_wrench) if object_force is not None else None

    def one_step(k: int):
        if wrench is not None:
            on = float(k < steps // 2)
            wrench[obj_ids, 0], wrench[obj_ids, 1] = on * object_force[0], on * object_force[1]
        sim.step()

    t0 = time.perf_counter()
    one_step(0)
    wp.synchronize_device(sim.device)
    first_step_s = time.perf_counter() - t0
    say(f"first control step (kernel compile, graph capture) {first_step_s:.1f} s")

    t0 = time.perf_counter()
    for k in range(1, steps):
        one_step(k)
        bad = sim.nonfinite_worlds()
        nan_resets += bad.sum()
        overflowed, at_limit = sim.overflowed_worlds()
        overflow_steps += overflowed.sum()
        solver_limit_steps += at_limit.sum()
        if k % 10 == 0:
            base = body_q[base_ids]  # (E, n, 7)
            h = base[..., 2] - scene.height_at(base[..., :2])
            h = torch.where(bad[:, None], torch.nan, h)
            h_min = torch.minimum(h_min, h.nan_to_num(math.inf).min())
            h_max = torch.maximum(h_max, h.nan_to_num(-math.inf).max())
            h_sum += h.nan_to_num(0.0).mean()
            quarter = min(3, 4 * k // steps)
            niter_worst[quarter] += niter.max()
            quarter_samples[quarter] += 1
            niter_mean += niter.float().mean()
            contacts += contact_count[0]
        if k % 50 == 0:
            sim.reset_worlds(bad)  # no host sync: an all-false mask resets nothing
    wp.synchronize_device(sim.device)
    loop_s = time.perf_counter() - t0
    say(f"checked run of {steps} control steps in {loop_s:.1f} s")
    checked_rate = (steps - 1) * num_envs / max(loop_s, 1e-9)
    if timed_steps > 0:
        t0 = time.perf_counter()
        for _ in range(timed_steps):
            sim.step()
        wp.synchronize_device(sim.device)
        ctrl_steps_per_s = timed_steps * num_envs / (time.perf_counter() - t0)
    else:
        ctrl_steps_per_s = checked_rate
    samples = max(1, (steps - 1) // 10)
    obj_end = body_q[obj_ids, :2]
    disp = (obj_end - obj_start).norm(dim=-1)
    lift = body_q[obj_ids, 2] - spec.object.size[2] / 2  # height (m) of the object's bottom face when it rests flat
    obj_speed = sim.view(sim.state_0.body_qd)[obj_ids, :3].norm(dim=-1)  # (m/s) at the end
    return {
        "task": spec.task_id, "embodiment": spec.embodiment, "num_robots": spec.num_robots,
        "terrain": spec.terrain.kind,
        "device": str(sim.device), "device_name": _device_name(sim.device), "num_envs": num_envs, "seconds": seconds,
        "control_steps": steps, "cuda_graph": sim.graph is not None,
        "bodies_per_robot": scene.info["bodies_per_robot"], "joints_per_robot": scene.info["joints_per_robot"],
        "dofs_per_robot": scene.info["dofs_per_robot"], "object_mass_kg": round(scene.info["object_mass"], 4),
        "nconmax": sim.nconmax, "njmax": sim.njmax,
        "base_height_min": round(float(h_min), 4), "base_height_mean": round(float(h_sum) / samples, 4),
        "base_height_max": round(float(h_max), 4),
        "object_displacement_max": round(float(disp.nan_to_num(0).max()), 4),
        "object_displacement_mean": round(float(disp.nan_to_num(0).mean()), 4),
        "object_bottom_end_min": round(float(lift.nan_to_num(math.inf).min()), 4),
        "object_bottom_end_max": round(float(lift.nan_to_num(-math.inf).max()), 4),
        "object_speed_end_max": round(float(obj_speed.nan_to_num(0).max()), 4),
        "contacts_per_world": round(float(contacts) / samples / num_envs, 2),
        "solver_iterations_mean": round(float(niter_mean) / samples, 3),
        "solver_iterations_worst_world_by_quarter": [round(float(w) / max(c, 1), 3)
                                                     for w, c in zip(niter_worst, quarter_samples)],
        "nan_resets": int(nan_resets), "overflow_world_steps": int(overflow_steps),
        "solver_limit_world_steps": int(solver_limit_steps),
        "build_s": round(build_s, 3), "solver_init_s": round(init_s, 3), "first_step_s": round(first_step_s, 3),
        "checked_control_steps_per_s": round(checked_rate, 1), "timed_steps": timed_steps,
        "control_steps_per_s": round(ctrl_steps_per_s, 1),
        "robot_control_steps_per_s": round(ctrl_steps_per_s * spec.num_robots, 1),
        "physics_steps_per_s": round(ctrl_steps_per_s * spec.decimation, 1),
    }


def _device_name(device) -> str:
    d = wp.get_device(device)
    return d.name if d.is_cuda else "cpu"
