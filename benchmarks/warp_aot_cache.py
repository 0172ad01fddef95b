"""Compile on this CPU-only machine the CUDA binaries (sm_90: H100 and H200) of the Warp modules that the given
tasks' scenes load, and pack them as kernel-cache parts in the format of `benchmarks/device_cache.sh save` (Warp
part only), so a fresh device machine loads them instead of compiling them (its first training iteration took
206 s uncached against 30.8 s with an earlier machine's cache restored, stop 10).

A scene is built and stepped on the CPU with 2 worlds, which creates every kernel its modules hold (Newton and
MuJoCo-Warp generate some per model) and loads those modules; each loaded module is then compiled for sm_90 with
Warp's NVRTC (`wp.compile_aot_module`, no GPU needed) at its CUDA block size. A module whose kernels differ on CUDA
(device-dependent code) has another hash there: only a cache miss, compiled on the device as before. Checked at
stop 14 against an H100's saved cache: the modules compiled here for 1d-cube-flat (62) and 2d/3d-cuboid-flat (69)
are all in it under the same hashes; the device also built 27 that no CPU scene loads (Newton's narrow phase at
CUDA block sizes, MuJoCo-Warp's tiled solver kernels), which only a device's own cache (`KCACHE=save`) carries.

    python benchmarks/warp_aot_cache.py --out .device-wheels/kc [--tasks 1d-cube-flat ...]   (default: the 14)
then `bash benchmarks/device_parts.sh` carries the parts to the device machine, which restores them first.
"""

import argparse
import io
import lzma
import pathlib
import tarfile
import time

import torch
import warp as wp

from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv
from conquer_sim.tasks import CANONICAL_TASK_IDS, get_task

ARCH = 90
PART_BYTES = 15 * 1024 * 1024
"""The part size of device_cache.sh (`split -b 15M`)."""


def load_scene_modules(task_id: str) -> None:
    env = PushEnv(get_task(task_id), num_envs=2, device="cpu", seed=0, compile=False)
    for _ in range(2):
        env.step(torch.zeros(env.num_envs, env.num_robots, env.action_dim))


def loaded_modules() -> list:
    """The Warp modules loaded so far (on the CPU, by the scenes)."""
    from warp._src.context import user_modules

    return [m for m in list(user_modules.values()) if m.execs]


def compile_for_device(modules) -> list[pathlib.Path]:
    """sm_90 binaries of `modules` in Warp's kernel cache, at each module's CUDA block size."""
    return [p for m in modules for p in wp.compile_aot_module(m, arch=ARCH)]


def pack(binaries: list[pathlib.Path], out_dir: pathlib.Path) -> list[pathlib.Path]:
    """warp/<module dir>/{binary, meta} as one xz-packed tar, split into kcache.0, kcache.1, ..."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        for b in binaries:
            for f in (b, b.parent / (b.parent.name + ".meta")):
                if f.is_file():
                    tar.add(f, arcname=f"warp/{b.parent.name}/{f.name}")
    packed = lzma.compress(buf.getvalue(), preset=6)
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in out_dir.glob("kcache.*"):
        old.unlink()
    parts = []
    for i in range(0, len(packed), PART_BYTES):
        p = out_dir / f"kcache.{i // PART_BYTES}"
        p.write_bytes(packed[i:i + PART_BYTES])
        parts.append(p)
    return parts


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tasks", nargs="+", default=list(CANONICAL_TASK_IDS))
    ap.add_argument("--out", default=".device-wheels/kc")
    a = ap.parse_args()
    quiet_warp()
    wp.init()
    t0 = time.perf_counter()
    for t in a.tasks:
        load_scene_modules(t)
        print(f"{t}: scene modules loaded ({time.perf_counter() - t0:.0f} s)", flush=True)
    binaries = sorted(set(compile_for_device(loaded_modules())))
    parts = pack(binaries, pathlib.Path(a.out))
    print(f"{len(binaries)} sm_{ARCH} modules in {time.perf_counter() - t0:.0f} s -> "
          + ", ".join(f"{p} ({p.stat().st_size} bytes)" for p in parts))


if __name__ == "__main__":
    main()
