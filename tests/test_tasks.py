"""Task factory: the paper's 14 canonical tasks, variants, validation errors (pure Python, no Warp)."""

import math

import pytest

from conquer_sim.tasks import (CANONICAL_TASK_IDS, ObjectSpec, TaskSpec, TaskSpecError, get_task, list_tasks,
                               make_task, spawn_layout, ROBOT_FOOTPRINT)

# The paper's Table "Canonical 14-task stream": id -> (robots, shape, size, mass, terrain)
PAPER = {
    "1d-cube-flat": (1, "cube", (1.0, 1.0, 0.8), 5, "flat"),
    "1d-cube-rough": (1, "cube", (1.0, 1.0, 0.8), 5, "rough"),
    "1d-cuboid-flat": (1, "cuboid", (1.5, 0.8, 0.6), 5, "flat"),
    "1d-cuboid-rough": (1, "cuboid", (1.5, 0.8, 0.6), 5, "rough"),
    "1d-tri-flat": (1, "tri_prism", (1.2, 1.2, 0.8), 5, "flat"),
    "1d-tri-rough": (1, "tri_prism", (1.2, 1.2, 0.8), 5, "rough"),
    "2d-cuboid-flat": (2, "cuboid", (2.0, 1.0, 0.6), 20, "flat"),
    "2d-cuboid-rough": (2, "cuboid", (2.0, 1.0, 0.6), 20, "rough"),
    "2d-tri-flat": (2, "tri_prism", (1.5, 1.5, 0.8), 20, "flat"),
    "2d-tri-rough": (2, "tri_prism", (1.5, 1.5, 0.8), 20, "rough"),
    "3d-cuboid-flat": (3, "cuboid", (2.4, 1.2, 0.6), 30, "flat"),
    "3d-cuboid-rough": (3, "cuboid", (2.4, 1.2, 0.6), 30, "rough"),
    "3d-tri-flat": (3, "tri_prism", (1.8, 1.8, 1.0), 30, "flat"),
    "3d-tri-rough": (3, "tri_prism", (1.8, 1.8, 1.0), 30, "rough"),
}


def test_canonical_tasks_match_the_paper_table():
    assert list(CANONICAL_TASK_IDS) == list(PAPER)
    assert [s.task_id for s in list_tasks(canonical_only=True)] == list(PAPER)
    for tid, (n, shape, size, mass, terrain) in PAPER.items():
        s = get_task(tid)
        assert (s.num_robots, s.object.shape, s.object.size, s.object.mass, s.terrain.kind) == (n, shape, size, mass, terrain)
        assert s.embodiment == "go2" and s.canonical
        assert s.max_episode_steps == 1000 and math.isclose(s.control_dt, 0.02)
        assert s.success.tolerance == 0.2 and s.success.hold_steps == 50
        assert s.default_num_envs == (4096 if n <= 2 else 2048)
        assert s.target.kind == ("ring" if n == 1 else "box")
        if terrain == "flat":
            assert (s.terrain.static_friction, s.terrain.dynamic_friction) == (1.0, 0.95)
        else:
            assert (s.terrain.static_friction, s.terrain.dynamic_friction) == (1.0, 1.0)
            assert s.terrain.size == 8.0 and s.terrain.noise_range == (0.01, 0.06)


def test_instructions_are_the_papers_words():
    assert get_task("1d-cube-flat").instruction == "One robot dog on flat terrain pushes a yellow cube box toward the goal."
    assert get_task("2d-tri-rough").instruction == (
        "Two robot dogs on rough terrain push a yellow triangular-prism box toward the goal.")
    assert get_task("3d-cuboid-flat").instruction == (
        "Three robot dogs on flat terrain surround and push a yellow cuboid box toward the goal.")


def test_specs_are_frozen_and_round_trip():
    s = get_task("3d-tri-rough")
    with pytest.raises(Exception):
        s.num_robots = 2
    assert TaskSpec.from_dict(s.to_dict()) == s


def test_parametric_variants():
    deploy = get_task("4d-cuboid-flat-deploy")
    assert deploy.num_robots == 4 and deploy.object.size == (2.10, 1.40, 0.50) and deploy.object.mass == 60.0
    v = get_task("2d-cube-rough-1.2x1.2x0.8-12kg")
    assert (v.num_robots, v.object.shape, v.object.size, v.object.mass, v.terrain.kind) == (2, "cube", (1.2, 1.2, 0.8), 12, "rough")
    p = get_task("3d-tri-flat-point")
    assert p.embodiment == "point" and p.object.size == (1.8, 1.8, 1.0)
    m = make_task(4, "tri_prism", (2.0, 2.0, 0.8), 40.0, "rough")
    assert m.num_robots == 4 and m.instruction.startswith("Four robot dogs on rough terrain surround and push")


def test_episode_length_suffix_changes_only_the_episode():
    """`<id>-<L>s` is the task with L-second episodes (any registered or parametric id), never canonical; its
    canonical twin and point-mini kind are those of the id it extends."""
    from conquer_sim.tasks import canonical_twin, is_point_mini

    base, short = get_task("1d-cube-flat-point-mini"), get_task("1d-cube-flat-point-mini-2s")
    assert short.episode_length_s == 2.0 and short.max_episode_steps == 100 and base.max_episode_steps == 400
    assert short.replace(task_id=base.task_id, episode_length_s=base.episode_length_s) == base
    assert canonical_twin(short.task_id) == "1d-cube-flat" and is_point_mini(short.task_id)
    assert not is_point_mini("1d-cube-flat-point-2s")
    canon = get_task("3d-tri-rough-12.5s")
    assert canon.episode_length_s == 12.5 and not canon.canonical and canon.object == get_task("3d-tri-rough").object
    assert get_task("2d-cube-rough-1.2x1.2x0.8-12kg-3s").object.mass == 12
    with pytest.raises(KeyError, match="1d-cube-flat-10s"):  # an unknown base is an unknown id
        get_task("1d-cube-flot-2s")


def _inside(poly, px, py):
    # the footprints are convex and counter-clockwise
    return all((x1 - x0) * (py - y0) - (y1 - y0) * (px - x0) > 0 for (x0, y0), (x1, y1) in zip(poly, poly[1:] + poly[:1]))


def _robot_overlaps_object(spec, x, y, yaw):
    length, width = ROBOT_FOOTPRINT[spec.embodiment]
    poly = spec.object.footprint_polygon()
    c, s = math.cos(yaw), math.sin(yaw)
    for i in range(21):
        for j in range(21):
            u, v = (i / 20 - 0.5) * length, (j / 20 - 0.5) * width
            if _inside(poly, x + c * u - s * v, y + s * u + c * v):
                return True
    return False


def test_spawn_ring_does_not_interpenetrate():
    for s in list_tasks():
        poses = spawn_layout(s)
        assert len(poses) == s.num_robots
        for i, (x, y, yaw) in enumerate(poses):
            # facing the object centre, outside its footprint bounding circle's inscribed part
            d = math.atan2(-y, -x) - yaw
            assert math.isclose(math.atan2(math.sin(d), math.cos(d)), 0.0, abs_tol=1e-6)
            assert not _robot_overlaps_object(s, x, y, yaw)
            for xj, yj, _ in poses[i + 1:]:
                assert math.hypot(x - xj, y - yj) > 0.9


@pytest.mark.parametrize("kwargs, field", [
    (dict(num_robots=1, shape="cube", size=(1, 1, 1), mass=-5.0), "object.mass"),
    (dict(num_robots=0, shape="cube", size=(1, 1, 1), mass=5.0), "num_robots"),
    (dict(num_robots=5, shape="cube", size=(1, 1, 1), mass=5.0), "num_robots"),
    (dict(num_robots=1, shape="sphere", size=(1, 1, 1), mass=5.0), "object.shape"),
    (dict(num_robots=1, shape="cuboid", size=(1, 0, 1), mass=5.0), "object.size"),
    (dict(num_robots=1, shape="cube", size=(1, 2, 1), mass=5.0), "object.size"),
    (dict(num_robots=4, shape="cube", size=(0.1, 0.1, 0.5), mass=5.0), "num_robots"),  # cannot place 4 around it
    (dict(num_robots=2, shape="cuboid", size=(7.0, 1.0, 0.5), mass=5.0), "object.size"),  # leaves the 8 m patch
])
def test_bad_specs_name_the_field(kwargs, field):
    with pytest.raises(TaskSpecError, match=field.replace(".", r"\.")):
        make_task(kwargs.pop("num_robots"), kwargs.pop("shape"), kwargs.pop("size"), kwargs.pop("mass"))
    with pytest.raises(ValueError):  # TaskSpecError is a ValueError
        ObjectSpec("cube", (1, 1, 1), 0.0)


def test_bad_terrain_and_embodiment():
    with pytest.raises(TaskSpecError, match="terrain.kind"):
        make_task(1, "cube", (1, 1, 0.8), 5, "icy")
    with pytest.raises(TaskSpecError, match="embodiment"):
        get_task("1d-cube-flat").replace(embodiment="wheeled")


def test_unknown_task_lists_close_matches():
    with pytest.raises(KeyError, match="1d-cube-flat") as e:
        get_task("1d-cub-flat")
    assert "Close matches" in str(e.value)
