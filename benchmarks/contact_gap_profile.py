"""Where a physics step's time goes as the contact gap changes: contacts per world, `pipeline.collide` and
`solver.step` milliseconds per physics step (each synchronised), and the base height left after the run.

    python benchmarks/contact_gap_profile.py --task 1d-cube-rough --worlds 64 --gaps 0.04 0.02 0.01 [--device cpu]

A gap is a shape pair's (`SolverSettings.gap`, each shape gets half). Stop 18, CPU (2 cores), 64 worlds of
1d-cube-rough, 50 settling then 100 timed physics steps: 20.8 / 14.2 / 12.2 contacts per world, collide
5.63 / 3.56 / 3.04 ms, solver 9.49 / 9.83 / 10.14 ms at pair gaps 4 / 2 / 1 cm, base height 0.285 m in all three.
Stop 17 measured the same at what it took for 2 / 1 / 0.5 cm gaps, the gap then given whole to every shape (collide
5.67 / 3.53 / 2.75 ms): the product's pair gap was 4 cm until stop 18 made it the documented 2 cm. 1d-cube-flat
(stop 17, a 4 cm pair gap): 8.0 contacts per world, collide 0.64 ms, solver 7.61 ms. A GPU comparison of the gaps is
`GAP=0.04 bash benchmarks/device_physics.sh 4096 1 rough TAG`; on CUDA, `--kernels 25` adds the 25 kernels with the
most GPU time per physics step (the timed steps run without a CUDA graph, so launch gaps are not in these figures).
`--set FIELD=VALUE ...` overrides other `SolverSettings` fields (e.g. `contacts_per_robot=12` for smaller solver
buffers).
"""

import argparse
import json
import time

import torch
import warp as wp

from conquer_sim import quiet_warp
from conquer_sim.scene import SolverSettings, build_scene
from conquer_sim.sim import Simulator
from conquer_sim.tasks import get_task


def profile(task: str, worlds: int, gap: float, device: str, settle: int = 50, steps: int = 100,
            kernels: int = 0, overrides: tuple[str, ...] = ()) -> dict:
    """`kernels` > 0 on CUDA: also the `kernels` kernels with the most GPU time (Warp's activity timing over the
    timed steps), as (name, ms per physics step, launches per physics step)."""
    scene = build_scene(get_task(task), worlds, device=device, settings=SolverSettings(gap=gap).overridden(overrides))
    sim = Simulator(scene, use_graph=False)
    for _ in range(settle):
        sim.step()  # control steps: the pose settles and every kernel is compiled
    collide_s = solver_s = 0.0
    contacts = 0
    timing = kernels > 0 and wp.get_device(sim.device).is_cuda
    if timing:
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(steps):  # the simulator's own physics step, its two halves timed apart
        t0 = time.perf_counter()
        sim._collide()
        wp.synchronize_device(sim.device)
        t1 = time.perf_counter()
        sim._solve()
        wp.synchronize_device(sim.device)
        collide_s, solver_s = collide_s + t1 - t0, solver_s + time.perf_counter() - t1
        contacts += int(sim.contacts.rigid_contact_count.numpy()[0])
    top = []
    if timing:
        per_kernel = {}
        for r in wp.timing_end():
            ms, n = per_kernel.get(r.name, (0.0, 0))
            per_kernel[r.name] = (ms + r.elapsed, n + 1)
        top = sorted(((k, ms / steps, n / steps) for k, (ms, n) in per_kernel.items()), key=lambda x: -x[1])
        top = [("all kernels", sum(t[1] for t in top), sum(t[2] for t in top))] + top[:kernels]
    body_q = sim.view(sim.state_0.body_q)
    base = body_q[torch.as_tensor(scene.robot_base_ids, device=body_q.device)]
    height = base[..., 2] - scene.height_at(base[..., :2])
    return {"task": task, "worlds": worlds, "gap": gap, "settings_overrides": list(overrides),
            "nconmax": sim.nconmax, "njmax": sim.njmax, "contacts_per_world": contacts / steps / worlds,
            "collide_ms": 1e3 * collide_s / steps, "solver_ms": 1e3 * solver_s / steps,
            "base_height_min": float(height.min()), "base_height_max": float(height.max()), "kernels": top}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="1d-cube-rough")
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--gaps", type=float, nargs="+", default=[0.04, 0.02, 0.01])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--kernels", type=int, default=0, help="CUDA: print the N kernels with the most GPU time")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                    help="other SolverSettings overrides, e.g. contacts_per_robot=12")
    ap.add_argument("--out", default=None, help="JSON file of the results")
    a = ap.parse_args()
    quiet_warp()
    device_name, results = wp.get_device(a.device).name, []
    for gap in a.gaps:
        r = profile(a.task, a.worlds, gap, a.device, kernels=a.kernels, overrides=tuple(a.set))
        results.append(r)
        print(f"gap {gap} m: {r['contacts_per_world']:.1f} contacts per world, collide {r['collide_ms']:.2f} ms, "
              f"solver {r['solver_ms']:.2f} ms per physics step; base height {r['base_height_min']:.3f}-"
              f"{r['base_height_max']:.3f} m", flush=True)
        for name, ms, launches in r["kernels"]:
            print(f"  {ms:8.3f} ms {launches:6.1f} launches  {name}", flush=True)
        if a.out:  # after every gap, so a device call cut off still returns the gaps it finished
            json.dump({"benchmark": "contact_gap_profile", "device_name": device_name, "results": results},
                      open(a.out, "w"), indent=1)


if __name__ == "__main__":
    main()
