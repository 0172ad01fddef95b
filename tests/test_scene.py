"""Scenes on CPU: the Go2 holds its default pose on flat and rough terrain, objects react to pushes, every canonical
task builds."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from conquer_sim.check import hold_pose
from conquer_sim.scene import SolverSettings, build_scene, physics_fingerprint
from conquer_sim.tasks import CANONICAL_TASK_IDS, get_task, make_task


@pytest.mark.parametrize("task, num_envs, contacts", [
    ("1d-cube-flat", 16, (7.5, 8.5)), ("1d-cube-rough", 16, (21.5, 26.5)), ("3d-cuboid-flat", 4, (15.5, 16.5)),
    ("3d-tri-rough", 4, (48.0, 58.0)),
])
def test_go2_holds_default_pose_for_5_s(task, num_envs, contacts):
    r = hold_pose(get_task(task), num_envs, 5.0, "cpu")
    # contacts per world: 4 feet per robot + 4 box corners on flat; on a height field a foot meets each triangle
    # within the 2 cm pair gap, every one kept since stop 21 turned Newton's contact reduction off (23.9 and 53.3 per
    # world; reduced, stop 18 had 17.3 and 41.4, and the 4 cm pair gap before it 21.1 and 62.3)
    assert contacts[0] <= r["contacts_per_world"] <= contacts[1], r
    assert r["solver_iterations_mean"] >= 1 and len(r["solver_iterations_worst_world_by_quarter"]) == 4
    assert r["nan_resets"] == 0 and r["overflow_world_steps"] == 0 and r["solver_limit_world_steps"] == 0
    assert r["bodies_per_robot"] == 13 and r["dofs_per_robot"] == 18
    # base height above the local terrain: PD at stiffness 25 sags a little, collapsed is below 0.15 m
    assert 0.22 <= r["base_height_min"] and r["base_height_max"] <= 0.40, r
    assert r["object_displacement_max"] < 0.05, r  # nobody pushes: the object stays put


def test_solver_limits_are_counted_apart_from_overflow():
    # one solver iteration cannot converge: MuJoCo-Warp sets its ITERATIONS bit, an accuracy note, not a buffer
    # overflow (a walking Go2 on rough terrain meets the line-search limit now and then, stop 18)
    r = hold_pose(get_task("1d-cube-flat"), 2, 1.0, "cpu", settings=SolverSettings(iterations=1))
    assert r["solver_limit_world_steps"] > 0 and r["overflow_world_steps"] == 0 and r["nan_resets"] == 0, r


def test_object_pushed_by_external_force_moves_then_rests():
    # 56 N for 1 s at the COM of the 5 kg, 1 x 1 x 0.8 m cube: above sliding friction (0.95 * 5 kg * 9.81 = 46.6 N),
    # below tipping (F * 0.4 m > 49 N * 0.5 m needs 61 N) -> it slides about 1 m, then friction stops it
    r = hold_pose(get_task("1d-cube-flat"), 1, 2.0, "cpu", object_force=(56.0, 0.0))
    assert 0.3 < r["object_displacement_max"] < 2.0, r
    assert r["object_speed_end_max"] < 0.05, r
    # 30 N stays below static friction: the cube must not slide
    r = hold_pose(get_task("1d-cube-flat"), 1, 1.0, "cpu", object_force=(30.0, 0.0))
    assert r["object_displacement_max"] < 0.02, r


def test_rough_objects_rest_on_the_fields_top_level_and_slide():
    # 1 x 1 m cube: its own support plane at the field's top level (6 cm); robots keep the field.
    spec = get_task("1d-cube-rough")
    s = build_scene(spec, 2, device="cpu")
    labels = s.model.shape_label
    plane = labels.index("object_support")
    pairs = {tuple(sorted(p)) for p in s.model.shape_collision_filter_pairs}
    shape_body = s.model.shape_body.numpy()
    object_bodies, robot_bodies = set(s.object_body_ids.tolist()), set(s.robot_body_ids.reshape(-1).tolist())
    obj = [k for k, b in enumerate(shape_body) if b in object_bodies]
    rob = [k for k, b in enumerate(shape_body) if b in robot_bodies]
    assert all(tuple(sorted((k, s.ground_shape))) in pairs and tuple(sorted((k, plane))) not in pairs for k in obj)
    assert all(tuple(sorted((k, plane))) in pairs and tuple(sorted((k, s.ground_shape))) not in pairs for k in rob)
    # pushed with 56 N (friction 1.0 x 49 N to overcome), the cube slides and rests flat on the 6 cm level
    r = hold_pose(spec, 2, 2.0, "cpu", object_force=(56.0, 0.0))
    assert 0.1 < r["object_displacement_max"] < 2.0 and r["object_speed_end_max"] < 0.05, r
    assert 0.055 < r["object_bottom_end_min"] <= r["object_bottom_end_max"] < 0.065, r
    # a 0.3 m cube is too small to be carried by the top level alone: it keeps the height field
    small = build_scene(make_task(1, "cube", (0.3, 0.3, 0.3), 2.0, "rough"), 1, device="cpu")
    assert "object_support" not in small.model.shape_label


def test_physics_fingerprint_names_what_the_simulation_is_made_of():
    """Stable for the same physics; another task, another solver setting or another robot asset changes it."""
    import dataclasses

    cube = get_task("1d-cube-flat")
    prints = {physics_fingerprint(cube), physics_fingerprint(get_task("1d-cube-rough")),
              physics_fingerprint(get_task("1d-cube-flat-point")),
              physics_fingerprint(cube, dataclasses.replace(SolverSettings(), gap=0.04)),
              physics_fingerprint(dataclasses.replace(cube, episode_length_s=10.0))}
    assert len(prints) == 5 and physics_fingerprint(cube) == physics_fingerprint(get_task("1d-cube-flat"))


def test_point_embodiment_holds_still():
    phases = []
    r = hold_pose(get_task("2d-cuboid-flat-point"), 2, 1.0, "cpu", log=phases.append)
    # the phase lines a cut-off device call leaves behind, in order
    assert [p.split(": ")[1].split(" ")[0] for p in phases] == ["scene", "solver", "first", "checked"], phases
    assert r["nan_resets"] == 0 and r["bodies_per_robot"] == 1 and r["dofs_per_robot"] == 3
    assert math.isclose(r["base_height_min"], 0.25, abs_tol=1e-3) and r["object_displacement_max"] < 0.01


@pytest.mark.parametrize("task", CANONICAL_TASK_IDS)
def test_every_canonical_task_builds(task):
    spec = get_task(task)
    s = build_scene(spec, 2, device="cpu")
    n = spec.num_robots
    assert s.robot_body_ids.shape == (2, n, 13) and s.object_body_ids.shape == (2,)
    assert s.model.world_count == 2
    assert math.isclose(s.info["object_mass"], spec.object.mass, rel_tol=1e-4)
    assert s.model.body_count == 2 * (13 * n + 1)
    assert (s.terrain_heights is None) == (spec.terrain.kind == "flat")


def test_check_env_command_prints_a_report_that_parses():
    # a fresh process, as a newcomer runs it: Warp's module-load lines must not reach stdout
    out = subprocess.run([sys.executable, "-m", "conquer_rl.cli", "check-env", "--task", "2d-cuboid-flat-point",
                          "--num-envs", "2", "--seconds", "0.5", "--device", "cpu", "--json"],
                         capture_output=True, text=True, check=True, cwd=Path(__file__).parent.parent)
    r = json.loads(out.stdout)
    assert r["task"] == "2d-cuboid-flat-point" and r["num_envs"] == 2 and r["control_steps"] == 25
    assert r["nan_resets"] == 0 and r["control_steps_per_s"] > 0


def test_solver_settings_overrides_are_typed_and_checked():
    s = SolverSettings().overridden(["contacts_per_robot=12", "gap=0.01", "cone=elliptic", "reduce_contacts=true"])
    assert (s.contacts_per_robot, s.gap, s.cone, s.reduce_contacts) == (12, 0.01, "elliptic", True)
    assert SolverSettings().overridden(["reduce_contacts=False"]).reduce_contacts is False
    assert s.njmax(3, rough=True) == 4 * (12 * 3 + 40) * 2 + 96
    for bad in (["no_such_field=1"], ["gap"], ["iterations=ten"], ["reduce_contacts=yes"]):
        with pytest.raises(ValueError):
            SolverSettings().overridden(bad)


def test_json_output_keeps_native_prints_off_stdout(tmp_path):
    """`--json` commands print only the JSON on stdout: text that native code writes to descriptor 1 (MuJoCo-Warp's
    solver warnings come from Warp kernels through C stdio, and broke a backtest's JSON) goes to stderr."""
    script = ("import ctypes, json\n"
              "from conquer_rl.cli import native_output_to_stderr\n"
              "with native_output_to_stderr():\n"
              "    ctypes.CDLL(None).printf(b'solver iterations limit reached\\n')\n"
              "    print(json.dumps({'hits': 42}))\n"
              "print('after')\n"
              "ctypes.CDLL(None).printf(b'native again\\n')\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert out.stdout.splitlines()[0] == '{"hits": 42}' and json.loads(out.stdout.splitlines()[0]) == {"hits": 42}
    assert "solver iterations limit reached" in out.stderr and "solver" not in out.stdout
    assert out.stdout.splitlines()[1:] == ["after", "native again"]  # descriptor 1 is restored afterwards
