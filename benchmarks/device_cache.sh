#!/usr/bin/env bash
# Carry compiled kernels between device machines. Every fresh machine otherwise recompiles Warp's CUDA modules (a
# rough-terrain scene: 44 s solver init + 147 s first step on an H200) and Torch Inductor's kernels. H100 and H200
# are both sm_90, so one cache serves both; a stale or foreign entry is only a cache miss (Warp and Inductor key
# their entries by source hash, options and architecture).
#   bash benchmarks/device_cache.sh save      # end of a device command: $OUT/kcache.0, kcache.1, ... (15 MiB parts)
#   bash benchmarks/device_cache.sh restore D # start of a device command: unpack the parts found in folder D
# Here, after a save: mkdir -p .device-wheels/kc && cp /work/.device/<call>/kcache.* .device-wheels/kc/  (ignored),
# then carry .device-wheels/kc in a later call and start it with `bash benchmarks/device_cache.sh restore .device-wheels/kc`.
set -euo pipefail
WARP_DIR=$(python3 -c "import warp, warp.config as c; warp.init(); print(c.kernel_cache_dir)" 2>/dev/null | tail -1)
INDUCTOR_DIR=${TORCHINDUCTOR_CACHE_DIR:-/tmp/torchinductor_$(whoami)}
case "${1:-}" in
  save)
    # Warp's CUDA binaries and their metadata (its generated sources and CPU objects are not needed to load), then the
    # Inductor cache unless the two together would pass CAP_MIB (what comes back from a call is limited to 64 MiB)
    T=$(mktemp -d); mkdir -p "$T/warp"
    ( cd "$WARP_DIR" && find . \( -name '*.cubin' -o -name '*.ptx' -o -name '*.meta' \) -exec cp --parents {} "$T/warp/" \; )
    tar cf - -C "$T" warp | xz -T0 -6 > "$T/all.xz"
    if [ -d "$INDUCTOR_DIR" ]; then
      cp -r "$INDUCTOR_DIR" "$T/inductor" && tar cf - -C "$T" inductor | xz -T0 -6 > "$T/ind.xz"
      if [ $(( $(stat -c %s "$T/all.xz") + $(stat -c %s "$T/ind.xz") )) -le $(( ${CAP_MIB:-40} * 1048576 )) ]; then
        cat "$T/ind.xz" >> "$T/all.xz"
      else
        echo "Inductor cache left out: $(stat -c %s "$T/ind.xz") bytes packed"
      fi
    fi
    split -b 15M -d -a 1 "$T/all.xz" "$OUT/kcache."
    rm -rf "$T"; ls -la "$OUT"/kcache.* ;;
  restore)
    D=${2:?folder with kcache.* parts}
    if ls "$D"/kcache.* >/dev/null 2>&1; then
      T=$(mktemp -d); cat "$D"/kcache.* | xz -d | tar xif - -C "$T"  # -i: two archives back to back
      mkdir -p "$WARP_DIR" "$INDUCTOR_DIR"
      [ -d "$T/warp" ] && cp -rn "$T/warp/." "$WARP_DIR/"
      [ -d "$T/inductor" ] && cp -rn "$T/inductor/." "$INDUCTOR_DIR/"
      echo "kernel cache restored: $(find "$T/warp" -name '*.cubin' | wc -l) Warp modules, $(du -sh "$T/inductor" 2>/dev/null | cut -f1) Inductor"
      rm -rf "$T"
    else
      echo "no kernel cache parts in $D"
    fi ;;
  *) echo "usage: $0 save | restore DIR" >&2; exit 2 ;;
esac
