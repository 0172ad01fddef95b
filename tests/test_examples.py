"""examples/ double as smoke tests: each runs end to end on the CPU with small settings. Also the backbone that
ships with the package (the CPU demo's theta): it is the file its provenance names, and it still solves the
point-mini tasks it was trained on (a change to the env or the policy that breaks it fails here)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MIN_SHIPPED_SR = 0.75
"""The shipped theta's zero-shot SR on 1d-cube-flat-point-mini was 29/32 (0.906) at its last training evaluation."""


def run(cmd, **env) -> str:
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900,
                       env={**os.environ, "PYTHONUNBUFFERED": "1", **env})
    assert p.returncode == 0, (p.stdout[-2000:], p.stderr[-3000:])
    return p.stdout


def test_env_tour_prints_the_sag_token_layout():
    out = run([sys.executable, "examples/env_tour.py", "--task", "2d-cuboid-flat", "--num-envs", "2", "--steps", "5"])
    for line in ("obs['policy']: (2, 2, 290)", "obs['self']: (2, 2, 236)", "obs['ally']: (2, 2, 1, 25)",
                 "obs['goal']: (2, 2, 29)", "NaN resets: 0"):
        assert line in out, out


def test_skill_on_the_shipped_backbone_trains_evaluates_and_exports(tmp_path):
    task = "1d-cube-flat-point-mini-2s"  # 2 s episodes: the smoke test checks the steps, not the SR
    out = run(["bash", "examples/skill_on_shipped_backbone.sh", task, "2", str(tmp_path / "s")], EPISODES="4", ENVS="8")
    assert out.count(f"{task}: SR ") == 2, out
    assert (tmp_path / "s" / "export" / "policy.onnx").is_file() and (tmp_path / "s" / "export" / "policy.pt").is_file()


def test_custom_stream_file_lists_registered_tasks():
    from conquer_rl.continual.stream import resolve_stream
    from conquer_sim.tasks import get_task

    ids = resolve_stream(str(ROOT / "examples" / "custom_stream.txt"))
    assert ids == ("1d-cube-flat-point-mini", "2d-cuboid-flat-point-mini", "2d-tri-flat-point-mini")
    assert [get_task(i).num_robots for i in ids] == [1, 2, 2]
    assert resolve_stream("2d-cube-rough-1.2x1.2x0.8-12kg") == ("2d-cube-rough-1.2x1.2x0.8-12kg",)  # one task
    with pytest.raises(ValueError, match="a task id, a comma-separated list"):
        resolve_stream("no-such-task")


def test_shipped_point_backbone_matches_its_provenance_and_solves_its_tasks():
    from conquer_rl.pretrained import POINT_MINI_BACKBONE, POINT_MINI_PROVENANCE
    from conquer_rl.skills import BACKBONE_FORMAT, load_backbone, read_artifact
    from conquer_rl.train import build_actor, run_episodes

    prov = json.loads(POINT_MINI_PROVENANCE.read_text())
    _, meta = read_artifact(POINT_MINI_BACKBONE, BACKBONE_FORMAT)
    assert meta["backbone_hash"] == prov["backbone_hash"]
    task = "1d-cube-flat-point-mini"
    recorded = prov["final_eval"][task]
    actor = build_actor(task, "cpu", mode="adapter")
    load_backbone(POINT_MINI_BACKBONE, actor)  # a fresh adapter: the backbone's own zero-shot policy
    r = run_episodes(actor.merged_net(), task, recorded["episodes"], "cpu", prov["config"]["eval_seed"])
    # the training-time evaluation ran the padded multi-task actor; the compact one may round differently, so allow
    # two episodes either way (a fresh theta solves 0-1 of 32)
    assert abs(r["successes"] - recorded["successes"]) <= 2, (r, recorded)
    assert r["sr"] >= MIN_SHIPPED_SR, r
