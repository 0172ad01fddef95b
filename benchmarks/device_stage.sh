#!/usr/bin/env bash
# Repack the GPU machine's wheels (from ../shared/device/stage.sh, 4 calls of 56 MiB) as an installed, xz-packed
# site directory in 2 calls: the device tool often takes a machine back while it is being staged, so fewer staging
# calls mean fewer lost starts. Warp's CPU JIT (warp-clang.so, 69 MB) goes in a third part: Warp loads it only if
# present, 1-robot scenes on CUDA never need it, but scenes with several articulations do (Newton's builder colours
# them with a CPU kernel: "'NoneType' object has no attribute 'wp_compile_cpp'" without it, seen on an H100).
#   bash ../shared/device/stage.sh && bash benchmarks/device_stage.sh
# Then, back to back:  carry [".device-wheels/s1"]  bash .device-wheels/s1/stage.sh
#                      carry [".device-wheels/s2"]  bash .device-wheels/s2/stage.sh && source /tmp/gw/env.sh && CMD
#                      carry [".device-wheels/clang"]  bash .device-wheels/clang/stage.sh   (multi-robot scenes)
set -euo pipefail
ROOT=$(pwd); DW="$ROOT/.device-wheels"; WORK=$(mktemp -d)
PART_MIB=${PART_MIB:-56}
mkdir -p "$WORK/wheels" && cat "$DW"/p*/chunk.* | tar xf - -C "$WORK/wheels"
python3 -m pip install -q --no-deps --no-index --no-compile --only-binary=:all: --python-version 3.12 \
  --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --target "$WORK/site" "$WORK"/wheels/*.whl
rm -rf "$WORK/site/warp/tests" "$WORK/site/warp/examples" "$WORK/site/newton/tests" "$WORK/site/bin"
find "$WORK/site" -name __pycache__ -prune -exec rm -rf {} +
mkdir -p "$WORK/clang" && mv "$WORK/site/warp/bin/warp-clang.so" "$WORK/clang/"
rm -rf "$DW"/s* "$DW/clang" && mkdir -p "$DW/clang"
tar cf - -C "$WORK/site" . | xz -T2 -9 > "$WORK/site.tar.xz"
( cd "$WORK" && split -b "${PART_MIB}M" -d -a 1 site.tar.xz chunk. )
N=$(ls "$WORK"/chunk.* | wc -l); i=0
for c in "$WORK"/chunk.*; do
  i=$((i+1)); d="$DW/s$i"; mkdir -p "$d"; mv "$c" "$d/"
  cat > "$d/stage.sh" <<STAGE
#!/usr/bin/env bash
# part $i of $N of the packed site directory; the last one present unpacks it into /tmp/site.
set -e
mkdir -p /tmp/gw && cp "\$(dirname "\$0")"/chunk.* /tmp/gw/
have=\$(ls /tmp/gw/chunk.* | wc -l); echo "device staging: \$have of $N parts present"
if [ "\$have" -eq $N ]; then
  mkdir -p /tmp/site && cat /tmp/gw/chunk.* | python3 -c "import sys, tarfile; tarfile.open(fileobj=sys.stdin.buffer, mode='r|xz').extractall('/tmp/site', filter='data')"
  echo 'export PYTHONPATH=/tmp/site:\${PYTHONPATH:-} PYTHONUNBUFFERED=1' > /tmp/gw/env.sh
  . /tmp/gw/env.sh && python3 -c "import warp, newton, mujoco_warp, pxr, rsl_rl.runners, tensordict; print('device staging: installed warp', warp.__version__, 'newton', newton.__version__)"
fi
STAGE
  chmod +x "$d/stage.sh"
done
xz -T2 -9 -c "$WORK/clang/warp-clang.so" > "$DW/clang/warp-clang.so.xz"
cat > "$DW/clang/stage.sh" <<'STAGE'
#!/usr/bin/env bash
# optional part: Warp's CPU kernel compiler, for runs that launch CPU kernels on the GPU machine.
set -e
python3 -c "import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open('/tmp/site/warp/bin/warp-clang.so', 'wb'))" "$(dirname "$0")/warp-clang.so.xz"
echo "device staging: warp-clang installed"
STAGE
chmod +x "$DW/clang/stage.sh"
rm -rf "$WORK"
du -sh "$DW"/s* "$DW/clang"
