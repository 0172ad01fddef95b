"""Install the device machine's packages from the staging parts that have arrived so far.

`benchmarks/device_parts.sh` cuts the packed blobs (the installed site directory, an earlier machine's kernel cache
when there is one, Warp's CPU JIT, the offline MiniLM embedder), laid end to end, into equal parts small enough for
one device call each (the working tree plus what a call carries must stay under 64 MiB). Each call copies its part
to /tmp/gw and runs this script, which installs every blob whose bytes are now all present and not installed yet,
so the site directory is usable from the call that completes it on (later calls add the JIT and the embedder).
    python3 benchmarks/device_unpack.py MANIFEST.json
"""
import json
import lzma
import os
import pathlib
import subprocess
import sys
import tarfile

GW = pathlib.Path("/tmp/gw")
SITE = pathlib.Path("/tmp/site")
ENV_SH = GW / "env.sh"


class ByteRange:
    """Read-only file object over bytes [start, start + length) of the parts laid end to end."""

    def __init__(self, parts: list[pathlib.Path], start: int, length: int):
        self.parts, self.pos, self.end = parts, start, start + length
        self.sizes = [p.stat().st_size for p in parts]

    def read(self, n: int = -1) -> bytes:
        n = self.end - self.pos if n is None or n < 0 else min(n, self.end - self.pos)
        out, offset = bytearray(), 0
        for p, size in zip(self.parts, self.sizes):
            if n > 0 and offset + size > self.pos:
                with open(p, "rb") as f:
                    f.seek(self.pos - offset)
                    chunk = f.read(min(n, offset + size - self.pos))
                out += chunk
                self.pos += len(chunk)
                n -= len(chunk)
            offset += size
        return bytes(out)


def install(blob: dict, reader: ByteRange) -> None:
    if blob["kind"] == "site":
        SITE.mkdir(parents=True, exist_ok=True)
        tarfile.open(fileobj=reader, mode="r|xz").extractall(SITE, filter="data")
        ENV_SH.write_text(f"export PYTHONPATH={SITE}:${{PYTHONPATH:-}} PYTHONUNBUFFERED=1\n")
        check = "import warp, newton, mujoco_warp, pxr, rsl_rl.runners, tensordict; print('installed warp', warp.__version__, 'newton', newton.__version__)"
    elif blob["kind"] == "kcache":  # an earlier machine's compiled kernels (benchmarks/device_cache.sh save)
        kc = GW / "kc"
        kc.mkdir(exist_ok=True)
        with open(kc / "kcache.0", "wb") as dst:
            while chunk := reader.read(1 << 20):
                dst.write(chunk)
        subprocess.run(["bash", "benchmarks/device_cache.sh", "restore", str(kc)], check=True,
                       env={**os.environ, "PYTHONPATH": str(SITE)})  # HOME etc.: the cache dirs the runs use
        check = "print('installed the kernel cache')"
    elif blob["kind"] == "warp-clang":
        with lzma.open(reader) as src, open(SITE / "warp" / "bin" / "warp-clang.so", "wb") as dst:
            while chunk := src.read(1 << 20):
                dst.write(chunk)
        check = "print('installed warp-clang')"
    elif blob["kind"] == "tree":
        tarfile.open(fileobj=reader, mode="r|xz").extractall(SITE, filter="data")
        check = blob["check"]
    else:
        raise SystemExit(f"unknown blob kind {blob['kind']!r}")
    env = {"PYTHONPATH": str(SITE), "PATH": "/usr/bin:/bin:/usr/local/bin"}
    subprocess.run([sys.executable, "-c", check], check=True, env=env)


def main() -> None:
    manifest = json.loads(pathlib.Path(sys.argv[1]).read_text())
    parts = sorted(GW.glob("part.*"), key=lambda p: int(p.suffix[1:]))
    have = [int(p.suffix[1:]) for p in parts]
    present = 0
    for i, p in enumerate(parts):  # only a contiguous run of parts from the first one is usable
        if have[i] != i:
            break
        present += p.stat().st_size
    print(f"device staging: parts {have} of {manifest['parts']} present ({present} of {manifest['total_bytes']} bytes)")
    start = 0
    for blob in manifest["blobs"]:
        done = GW / f"done.{blob['name']}"
        if start + blob["bytes"] <= present and not done.exists():
            install(blob, ByteRange(parts, start, blob["bytes"]))
            done.touch()
        start += blob["bytes"]
    print("device staging: installed", sorted(p.name[5:] for p in GW.glob("done.*")))


if __name__ == "__main__":
    main()
