"""Render one task's reset state on each device and compare the images (issue 5: views on CPU and GPU).

For each device: build the env and reset it, render the side and top views at WxH, time a second render (the first
compiles), and save the PNGs. Torch's CPU and CUDA generators draw different reset states from the same seed, so every
device after the first takes the first one's body poses and target before rendering: the images then differ only by
the renderer (stop 40's H100 JSON predates this and compares two different states). With two devices the JSON gives,
per view, the share of pixels whose RGB differs by more than 8 (of 255) between them and the mean absolute
difference.
  python benchmarks/render_devices.py --devices cpu cuda --task 2d-cuboid-flat --out DIR
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", nargs="+", default=["cpu"])
    ap.add_argument("--task", default="2d-cuboid-flat")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--out", required=True, help="directory for the PNGs and render_devices.json")
    a = ap.parse_args()

    from PIL import Image

    from conquer_sim import quiet_warp, render
    from conquer_sim.env import PushEnv
    from conquer_rl.train import card_name

    quiet_warp()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, images, first_env = {}, {}, None
    for dev in a.devices:
        t0 = time.perf_counter()
        env = PushEnv(a.task, num_envs=1, device=dev, seed=0)
        env.reset()
        if first_env is None:
            first_env = env
        else:  # the first device's state: body_q is a view of the simulator's state that the renderer reads
            env.body_q.copy_(first_env.body_q.to(env.body_q.device))
            env.target_pos.copy_(first_env.target_pos.to(env.target_pos.device))
        built = time.perf_counter() - t0
        t0 = time.perf_counter()
        render.render_views(env, 0, a.width, a.height)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        imgs = render.render_views(env, 0, a.width, a.height)  # numpy arrays: each render ends synchronised
        again = time.perf_counter() - t0
        images[dev] = imgs
        for view, img in imgs.items():
            Image.fromarray(img).save(out / f"{view}_{dev.replace(':', '')}.png")
        rows[dev] = {"card": card_name(dev), "env_build_s": round(built, 2), "first_render_s": round(first, 3),
                     "render_s": round(again, 4), "views": sorted(imgs)}
        print(f"RESULT {dev}: {json.dumps(rows[dev])}", flush=True)
    result = {"task": a.task, "width": a.width, "height": a.height, "devices": rows}
    if len(a.devices) == 2:
        d0, d1 = a.devices
        result["difference"] = {}
        for view in images[d0]:
            diff = np.abs(images[d0][view].astype(int) - images[d1][view].astype(int))
            result["difference"][view] = {"pixels_over_8": round(float((diff.max(axis=-1) > 8).mean()), 5),
                                          "mean_abs": round(float(diff.mean()), 4)}
        print(f"RESULT difference: {json.dumps(result['difference'])}", flush=True)
    (out / "render_devices.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
