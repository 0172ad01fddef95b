"""Copy a point-mini base run's backbone into the package (conquer_rl/pretrained/) with its provenance: the command
that made it, its config, SR curve, wall time and backbone hash. Used once per retraining of the shipped theta.

    python3 examples/ship_backbone.py runs/point-mini-base
"""

import json
import shutil
import sys
from pathlib import Path

from conquer_rl.pretrained import POINT_MINI_BACKBONE, POINT_MINI_PROVENANCE
from conquer_rl.skills import BACKBONE_FORMAT, read_artifact


def main(run: Path) -> None:
    summary = json.loads((run / "summary.json").read_text())
    config = json.loads((run / "config.json").read_text())
    _, meta = read_artifact(run / "backbone.safetensors", BACKBONE_FORMAT)  # verifies the file
    shutil.copyfile(run / "backbone.safetensors", POINT_MINI_BACKBONE)
    provenance = {
        "command": f"bash examples/pretrain_point_backbone.sh {summary['iterations']}",
        "backbone_hash": meta["backbone_hash"], "config": config, "card": summary["card"],
        "iterations": summary["iterations"], "env_steps": summary["env_steps"], "wall_s": round(summary["wall_s"], 1),
        "sr_curve": summary["sr_curve"],
        "final_eval": {t: {k: r[k] for k in ("sr", "successes", "episodes", "mean_return")}
                       for t, r in summary["evaluations"][-1]["per_task"].items()},
    }
    POINT_MINI_PROVENANCE.write_text(json.dumps(provenance, indent=1) + "\n")
    print(f"shipped {POINT_MINI_BACKBONE} (hash {meta['backbone_hash']}); provenance {POINT_MINI_PROVENANCE}")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
