"""Fold rsl-rl's console block of each learning iteration (~30 lines, ~1.6 kB) into one line, passing every other
line through: a GPU stream's `stream.log` is committed and carried with every later device call, where 7,000
iterations of blocks would take 11 MB of the 64 MiB a call may carry. TensorBoard's event files keep every value.

    ... | python3 benchmarks/compact_log.py >> stream.log

An iteration's line: `[it 279/297] steps/s=170652 collect=1.096s learn=0.057s value_loss=12.0790 ... it_time=1.10s`
(`Metrics/` is dropped from metric names; total steps, elapsed time, the per-term `Episode_Reward/` values and rsl-rl's
ETA are left out: a stage trains in chunks of `learn()` calls, and rsl-rl 5.5 divides the time of every chunk so far
by the iterations of the current one, so its ETA read 2:59:53 for 25 iterations of 1.15 s at stop 46; the stream's
own progress line gives the stage's ETA).
"""

from __future__ import annotations

import re
import sys

NAMES = {"Steps per second": "steps/s", "Collection time": "collect", "Learning time": "learn",
         "Mean value loss": "value_loss", "Mean surrogate loss": "surrogate", "Mean entropy loss": "entropy",
         "Mean reward": "reward", "Mean episode length": "ep_len", "Mean action std": "std",
         "Iteration time": "it_time"}
"""rsl-rl's names of a block's values, as the compact line writes them."""
DROPPED = {"Total steps", "Time elapsed", "Computation", "ETA"}
HEADER = re.compile(r"Learning iteration (\d+/\d+)")
RULE = re.compile(r"^\s*[#-]{20,}\s*$")
VALUE = re.compile(r"^\s*([^:]+?):\s+(.*?)\s*$")


def compact(lines):
    """Yield the lines of `lines` (each ending in a newline), an iteration's block as one line."""
    block: list[str] | None = None
    closed = False  # a block just ended: the blank line rsl-rl prints after it goes too
    for line in lines:
        header = HEADER.search(line)
        if header:
            block = [f"[it {header.group(1)}]"]
            continue
        if block is None:
            if not RULE.match(line) and not (closed and not line.strip()):
                yield line
            closed = False
            continue
        value = VALUE.match(line)
        if value:
            key, v = value.groups()
            if key not in DROPPED and not key.startswith("Episode_Reward/"):
                block.append(f"{NAMES.get(key, key.removeprefix('Metrics/'))}={v.replace(' ', '')}")
            if key == "ETA":  # rsl-rl's last value of a block
                yield " ".join(block) + "\n"
                block, closed = None, True
        elif line.strip() and not RULE.match(line):  # something else inside a block: end it, keep the line
            yield " ".join(block) + "\n"
            block = None
            yield line
    if block:
        yield " ".join(block) + "\n"


if __name__ == "__main__":
    for out in compact(sys.stdin):
        sys.stdout.write(out)
        sys.stdout.flush()
