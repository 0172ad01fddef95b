"""Backbones that ship with the package (no download at run time).

`POINT_MINI_BACKBONE`: theta for the `point` embodiment, base-trained on the CPU on the point-mini mix of 1, 2 and 3
robots; the default theta of the CPU demo stream (`conquer stream` with no arguments). How it was made (command,
iterations, wall time, SR curve, hash) is in `point-mini-backbone.json` beside it.
"""

from pathlib import Path

POINT_MINI_BACKBONE = Path(__file__).with_name("point-mini-backbone.safetensors")
POINT_MINI_PROVENANCE = POINT_MINI_BACKBONE.with_suffix(".json")
