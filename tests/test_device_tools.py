"""The device-call tools that run here: CUDA binaries compiled on this CPU-only machine restore like a kernel cache
saved on a device machine."""

import os
import pathlib
import subprocess
import sys

import warp as wp

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import warp_aot_cache  # noqa: E402


@wp.kernel
def _double(x: wp.array(dtype=float)):
    i = wp.tid()
    x[i] = 2.0 * x[i]


def test_aot_parts_restore_like_a_device_cache(tmp_path):
    x = wp.array([1.0, 2.0], dtype=float, device="cpu")
    wp.launch(_double, dim=2, inputs=[x], device="cpu")  # loads the module, as a scene step does
    assert _double.module in warp_aot_cache.loaded_modules()
    binaries = warp_aot_cache.compile_for_device([_double.module])
    assert [b.name.endswith(".sm90.cubin") for b in binaries] == [True] and binaries[0].stat().st_size > 0
    parts = warp_aot_cache.pack(binaries, tmp_path / "kc")
    assert [p.name for p in parts] == ["kcache.0"]
    cache = tmp_path / "restored"
    env = {**os.environ, "WARP_CACHE_PATH": str(cache), "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    out = subprocess.run(["bash", "benchmarks/device_cache.sh", "restore", str(tmp_path / "kc")], cwd=ROOT, env=env,
                         capture_output=True, text=True, check=True).stdout
    assert "kernel cache restored: 1 Warp modules" in out
    restored = list(cache.rglob("*.sm90.cubin"))
    assert [p.read_bytes() for p in restored] == [binaries[0].read_bytes()]
    assert (restored[0].parent / (restored[0].parent.name + ".meta")).is_file()
