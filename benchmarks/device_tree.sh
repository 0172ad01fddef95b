#!/usr/bin/env bash
# Slim the working tree that every device call carries (64 MiB with the carried part; results/ alone was 49 MB at
# stop 51) to the code and the results a call needs, on a local branch, and back:
#   bash benchmarks/device_tree.sh slim [KEEP ...]   check out branch device-slim: HEAD less results/, but KEEP
#                                                    (paths under results/, e.g. the stream runs a call resumes)
#   bash benchmarks/device_tree.sh back              back to the branch `slim` left; device-slim deleted
# Staging calls go with no KEEP (the parts then take what the code leaves: rerun benchmarks/device_parts.sh there),
# stream calls with the runs they continue (`slim` again re-slims from the original branch). Nothing is lost: the
# held-back files are the original branch's, restored by `back`; extract what the calls return after `back` (a call
# that must start from the tree's copy of a run, on a fresh machine, needs that copy committed first: `back`,
# extract, commit, `slim` again). Refuses with uncommitted changes to tracked files.
set -euo pipefail
marker="$(git rev-parse --git-dir)/device-slim-from"
back() {
  [ -f "$marker" ] || { echo "not slimmed (no $marker)"; return 0; }
  git checkout -q "$(cat "$marker")" && git branch -q -D device-slim && rm "$marker"
  echo "back on $(git rev-parse --abbrev-ref HEAD)"
}
case "${1:-}" in
  slim)
    shift
    [ -z "$(git status --porcelain --untracked-files=no)" ] || { echo "commit or stash tracked changes first"; exit 1; }
    back >/dev/null
    from=$(git rev-parse --abbrev-ref HEAD)
    git checkout -q -B device-slim
    echo "$from" > "$marker"
    git rm -rq results
    for k in "$@"; do git checkout -q "$from" -- "$k"; done
    git commit -q --allow-empty -m "device-slim: $from less results/ but: ${*:-nothing}"
    tree=$(git ls-files -co --exclude-standard -z | du -cb --files0-from=- | tail -1 | cut -f1)
    echo "on device-slim ($from less results/, kept: ${*:-nothing}): the tree is $tree bytes"
    ;;
  back) back ;;
  *) sed -n 2,11p "$0"; exit 2 ;;
esac
