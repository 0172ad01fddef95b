"""Seconds per PPO iteration of a GPU stream, call by call, from its `stream.log` (or the packed `stream.log.xz`):
the figures behind docs/gpu_stream_log.md's per-call medians (e.g. two streams sharing one GPU at stops 51-52).

Each stretch of the log that one device call trained of one stage (from a `[stream] stage k/N NAME` line to the next)
gives its stage, the iterations it trained, and the median and range of rsl-rl's logged `it_time` over them. The card
is not in the log: the stage's cards are in the run's `state.json` (`stage_cards`), printed beside it.

    python benchmarks/stream_it_times.py results/gpu/canonical14-finetune-std03-s0 [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import lzma
import re
import statistics
from pathlib import Path

STAGE = re.compile(r"^\[stream\] stage \d+/\d+ (\S+) ")
ITERATION = re.compile(r"^\[it (\d+)/\d+\].* it_time=([\d.]+)s")


def read_log(run: Path) -> str:
    plain, packed = run / "stream.log", run / "stream.log.xz"
    return plain.read_text() if plain.is_file() else lzma.decompress(packed.read_bytes()).decode()


def stretches(log: str) -> list[dict]:
    """One record per stretch of a stage's training in one call: stage, iterations [first, last], it_time stats (s)."""
    out, stage, times, its = [], None, [], []

    def close():
        if times:
            out.append({"stage": stage, "iterations": [its[0], its[-1]], "n": len(times),
                        "median_it_s": statistics.median(times), "min_it_s": min(times), "max_it_s": max(times)})

    for line in log.splitlines():
        if m := STAGE.match(line):
            close()
            stage, times, its = m.group(1), [], []
        elif (m := ITERATION.match(line)) and stage is not None:
            its.append(int(m.group(1)))
            times.append(float(m.group(2)))
    close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="stream run directories")
    ap.add_argument("--json", help="also write the records here")
    a = ap.parse_args()
    records = {}
    for run in map(Path, a.runs):
        cards = json.loads((run / "state.json").read_text()).get("stage_cards", {})
        records[str(run)] = rows = stretches(read_log(run))
        print(run)
        for r in rows:
            print(f"  {r['stage']:<22} it {r['iterations'][0]:>3}-{r['iterations'][1]:<3} median {r['median_it_s']:.3f} s "
                  f"({r['min_it_s']:.2f}-{r['max_it_s']:.2f}, n {r['n']})  {cards.get(r['stage'], '')}")
    if a.json:
        Path(a.json).write_text(json.dumps(records, indent=1) + "\n")


if __name__ == "__main__":
    main()
