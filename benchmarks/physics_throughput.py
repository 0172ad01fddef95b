"""Physics-only throughput of the product's scenes (Go2 x R + object, default pose held by PD, CUDA graph).

A step is one world's control step (4 physics steps at 200 Hz); robot-steps = steps x robots. Each configuration
first runs 20 s of simulated time with NaN / overflow / base-height checks, then a timed loop without checks.

    python benchmarks/physics_throughput.py --device cuda --worlds 1024 4096 --robots 1 2 3 --terrain flat rough \
        --out benchmarks/results/physics_h100.json

`--gap` overrides the product's contact detection gap of a shape pair (`SolverSettings.gap`, 2 cm; 4 cm until stop
18): on rough terrain a foot sphere within the gap of several height-field triangles makes a contact with each
(`benchmarks/contact_gap_profile.py`). `--set FIELD=VALUE ...` overrides any other `SolverSettings` field.
"""

import argparse
import json
import os
import sys
import time

from conquer_sim import quiet_warp
from conquer_sim.check import hold_pose
from conquer_sim.scene import SolverSettings
from conquer_sim.tasks import make_task

TASK_FOR = {  # the canonical object of each team size
    1: ("cube", (1.0, 1.0, 0.8), 5.0), 2: ("cuboid", (2.0, 1.0, 0.6), 20.0), 3: ("cuboid", (2.4, 1.2, 0.6), 30.0),
}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--device", default="cuda")
    p.add_argument("--worlds", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--robots", type=int, nargs="+", default=[1, 2, 3])
    p.add_argument("--terrain", nargs="+", default=["flat", "rough"])
    p.add_argument("--seconds", type=float, default=20.0, help="checked simulated time per configuration")
    p.add_argument("--timed-steps", type=int, default=500)
    p.add_argument("--gap", type=float, default=None, help="contact detection gap (m) of a shape pair; default the product's")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="SolverSettings overrides, e.g. contacts_per_robot=12 (recorded in each result)")
    p.add_argument("--out", default=None)
    a = p.parse_args()
    quiet_warp()
    settings = (SolverSettings() if a.gap is None else SolverSettings(gap=a.gap)).overridden(a.set)
    results = []
    if a.out and os.path.exists(a.out):
        results = json.load(open(a.out))["results"]
    for terrain in a.terrain:
        for r in a.robots:
            for n in a.worlds:
                shape, size, mass = TASK_FOR[r]
                spec = make_task(r, shape, size, mass, terrain)
                t0 = time.time()
                rep = hold_pose(spec, n, a.seconds, a.device, settings=settings, timed_steps=a.timed_steps,
                                log=lambda line: print("PROGRESS", line, flush=True))
                rep["gap"] = settings.gap
                rep["settings_overrides"] = a.set
                rep["wall_s"] = round(time.time() - t0, 1)
                print("RESULT", json.dumps(rep), flush=True)
                results.append(rep)
                if a.out:
                    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
                    json.dump({"benchmark": "physics_throughput", "results": results}, open(a.out, "w"), indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
