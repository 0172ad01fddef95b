"""Shrink a `conquer stream` run directory to what a resumed stream needs and the results keep, before a device call
archives it (`gpu_stream.sh`; every tracked file rides along with each later device call, under 64 MiB in all).

- rsl-rl checkpoints: none for a finished stage (its skill is its output), the newest one for the unfinished stage;
- a finished stage's copy of the skill it was initialised from (the library has it);
- `stages/routing/` (the stream regenerates those files byte for byte);
- the unfinished stage's library backup (`library.before-<stage>`) while it equals the library, i.e. before the stage
  wrote its entry (it trains first): the resumed stage takes the same backup again (about 0.5 MB per library entry);
  likewise the marker backup of a stream with no library (`finetune`, `ewc`), and `ewc`'s copy of its consolidated
  Fisher (`ewc.before-<stage>.safetensors`, 1 MB on the Go2) while it equals `ewc.safetensors`, i.e. before the stage
  folded its own Fisher in;
- a finished stage's TensorBoard event files packed into one `tfevents.tar.xz` beside them (about 1/5.5 of their
  size; `tar xJf tfevents.tar.xz` in that directory before pointing TensorBoard at it).

    python benchmarks/compact_stream.py RUN_DIR
"""

import filecmp
import json
import re
import shutil
import sys
import tarfile
from pathlib import Path

EVENTS = "events.out.tfevents.*"
PACK = "tfevents.tar.xz"


def stage_of(run: Path, d: Path) -> str | None:
    """The stage a directory under `run` belongs to (stages/<stage>/...), else None."""
    parts = d.relative_to(run).parts
    return parts[1] if len(parts) > 1 and parts[0] == "stages" else None


def same_tree(a: Path, b: Path) -> bool:
    """Whether folders `a` and `b` hold the same files, byte for byte."""
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    return files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file()) and all(
        filecmp.cmp(a / p, b / p, shallow=False) for p in files)


def pack_events(d: Path) -> None:
    """Move `d`'s event files into `d/tfevents.tar.xz` (joining what an earlier pack holds), atomically."""
    loose = sorted(d.glob(EVENTS))
    tmp = d / (PACK + ".tmp")
    with tarfile.open(tmp, "w:xz") as out:
        if (d / PACK).is_file():
            with tarfile.open(d / PACK) as old:
                for m in old.getmembers():
                    out.addfile(m, old.extractfile(m))
        for p in loose:
            out.add(p, arcname=p.name)
    tmp.replace(d / PACK)
    for p in loose:
        p.unlink()


def compact(run: Path) -> None:
    state = run / "state.json"
    done = set(json.loads(state.read_text())["done"]) if state.is_file() else set()
    for d in {p.parent for p in run.rglob("model_*.pt")}:
        cks = sorted(d.glob("model_*.pt"), key=lambda p: int(re.findall(r"\d+", p.name)[0]))
        for p in cks if stage_of(run, d) in done else cks[:-1]:
            p.unlink()
    for p in run.glob("stages/*/init_skill.safetensors"):
        if p.parent.name in done:
            p.unlink()
    shutil.rmtree(run / "stages" / "routing", ignore_errors=True)
    for backup in run.glob("library.before-*"):
        lib = run / "library"
        unchanged = same_tree(backup, lib) if lib.is_dir() else [p.name for p in backup.iterdir()] == ["NO_LIBRARY"]
        if unchanged:
            shutil.rmtree(backup)
    ewc = run / "ewc.safetensors"
    for backup in run.glob("ewc.before-*.safetensors"):
        if ewc.is_file() and filecmp.cmp(backup, ewc, shallow=False):
            backup.unlink()
    for d in {p.parent for p in run.rglob(EVENTS)}:
        if stage_of(run, d) in done:
            pack_events(d)


if __name__ == "__main__":
    compact(Path(sys.argv[1]))
