"""The project's USD assets (usd/go2.usda, generated objects) load into Newton as intended.

CPU only, no stepping: each test parses USD into a `newton.ModelBuilder` and checks what the importer made of it.
"""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pxr")
newton = pytest.importorskip("newton")

REPO = Path(__file__).resolve().parents[1]
try:
    from conquer_sim.usd import go2_params as P
    from conquer_sim.usd import make_assets as M
except ImportError:  # package not installed: import the modules from the source folder
    sys.path.insert(0, str(REPO / "usd"))
    import go2_params as P  # type: ignore[no-redef]
    import make_assets as M  # type: ignore[no-redef]

GO2_USDA = REPO / "usd" / "go2.usda"
_REF_CANDIDATES = [
    REPO / "shared" / "reference" / "unitree_go2" / "go2_primitives.xml",
    REPO.parent / "shared" / "reference" / "unitree_go2" / "go2_primitives.xml",
]
REF_XML = next((p for p in _REF_CANDIDATES if p.exists()), None)


def _quat_matrix(q) -> np.ndarray:
    """(w, x, y, z) -> rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _load(path: Path, **kwargs) -> tuple[newton.ModelBuilder, list]:
    builder = newton.ModelBuilder()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        builder.add_usd(str(path), **kwargs)
    return builder, [w for w in caught if issubclass(w.category, newton.NewtonWarning)]


def _dof_range(builder: newton.ModelBuilder, joint: int) -> range:
    start = builder.joint_qd_start[joint]
    end = builder.joint_qd_start[joint + 1] if joint + 1 < builder.joint_count else builder.joint_dof_count
    return range(start, end)


@pytest.fixture(scope="module")
def go2() -> newton.ModelBuilder:
    builder, newton_warnings = _load(GO2_USDA, floating=True, joint_ordering="bfs")
    assert not newton_warnings, [str(w.message) for w in newton_warnings]
    return builder


def _joint_index(builder: newton.ModelBuilder) -> dict[str, int]:
    return {label.rsplit("/", 1)[-1]: j for j, label in enumerate(builder.joint_label)}


# --------------------------------------------------------------------------------------------------------------------
# parameter table
# --------------------------------------------------------------------------------------------------------------------
def test_param_table_shape():
    assert len(P.LINKS) == 13
    assert P.JOINT_NAMES == (
        "FL_hip_joint", "FR_hip_joint", "RL_hip_joint", "RR_hip_joint",
        "FL_thigh_joint", "FR_thigh_joint", "RL_thigh_joint", "RR_thigh_joint",
        "FL_calf_joint", "FR_calf_joint", "RL_calf_joint", "RR_calf_joint",
    )  # fmt: skip
    assert set(P.DEFAULT_JOINT_POS) == set(P.JOINT_NAMES)
    assert P.DEFAULT_JOINT_POS["FL_hip_joint"] == 0.1 and P.DEFAULT_JOINT_POS["RR_hip_joint"] == -0.1
    assert P.DEFAULT_JOINT_POS["FR_thigh_joint"] == 0.8 and P.DEFAULT_JOINT_POS["RL_thigh_joint"] == 1.0
    assert all(P.DEFAULT_JOINT_POS[f"{leg}_calf_joint"] == -1.5 for leg in P.LEGS)
    assert P.TOTAL_MASS == pytest.approx(15.206, rel=1e-4)
    for spec in P.joints():  # the standing pose is inside the limits
        assert spec.lower < P.DEFAULT_JOINT_POS[spec.name] < spec.upper


@pytest.mark.skipif(REF_XML is None, reason="shared/reference/unitree_go2/go2_primitives.xml not found")
def test_param_table_matches_reference_xml():
    root = ET.parse(REF_XML).getroot()
    classes = {d.get("class"): d for d in root.iter("default") if d.get("class")}

    def joint_range(cls: str) -> tuple[float, float]:
        lo, hi = (float(v) for v in classes[cls].find("joint").get("range").split())
        return lo, hi

    bodies = {b.get("name"): b for b in root.iter("body")}
    assert set(bodies) == set(P.LINK_NAMES)
    for spec in P.LINKS:
        body = bodies[spec.name]
        inertial = body.find("inertial")
        assert spec.inertial.mass == pytest.approx(float(inertial.get("mass")), rel=1e-9)
        np.testing.assert_allclose(spec.inertial.com, [float(v) for v in inertial.get("pos").split()], atol=1e-9)
        np.testing.assert_allclose(
            spec.inertial.diag_inertia, [float(v) for v in inertial.get("diaginertia").split()], rtol=1e-9
        )
        np.testing.assert_allclose(spec.inertial.principal_axes, [float(v) for v in inertial.get("quat").split()])
        if spec.joint is None:
            assert body.find("freejoint") is not None
            continue
        np.testing.assert_allclose(spec.origin, [float(v) for v in body.get("pos").split()], atol=1e-9)
        joint = body.find("joint")
        assert joint.get("name") == spec.joint.name
        cls = joint.get("class")
        axis = classes[cls].find("joint").get("axis") or classes["go2"].find("joint").get("axis")
        np.testing.assert_allclose(spec.joint.axis, [float(v) for v in axis.split()])
        assert (spec.joint.lower, spec.joint.upper) == pytest.approx(joint_range(cls), abs=1e-9)
    foot = classes["foot"].find("geom")
    assert P.FOOT_RADIUS == float(foot.get("size"))
    np.testing.assert_allclose(P.FOOT_POS, [float(v) for v in foot.get("pos").split()])
    armature = float(classes["go2"].find("joint").get("armature"))
    assert P.DRIVE.armature == armature


# --------------------------------------------------------------------------------------------------------------------
# Go2 asset
# --------------------------------------------------------------------------------------------------------------------
def test_committed_go2_is_up_to_date(tmp_path):
    fresh = M.write_go2(tmp_path / "go2.usda")
    assert fresh.read_text() == GO2_USDA.read_text(), "usd/go2.usda is stale: run `python usd/make_assets.py`"
    assert (REPO / "usd" / "LICENSE.unitree-go2").read_text().startswith("Copyright")
    assert "LICENSE.unitree-go2" in GO2_USDA.read_text()


def test_go2_structure(go2):
    assert go2.body_count == 13
    assert [label.rsplit("/", 1)[-1] for label in go2.body_label] == list(P.LINK_NAMES)
    assert all(label.startswith("/go2/") for label in go2.body_label)
    names = [label.rsplit("/", 1)[-1] for label in go2.joint_label]
    assert names[1:] == list(P.JOINT_NAMES)  # joint_ordering="bfs" gives Isaac Lab's order
    assert go2.joint_type[0] == newton.JointType.FREE and go2.joint_parent[0] == -1
    assert all(t == newton.JointType.REVOLUTE for t in go2.joint_type[1:])
    assert go2.joint_dof_count == 18
    assert go2.joint_coord_count == 19
    assert len(set(go2.joint_articulation)) == 1
    # base at the stage origin, links at their zero-angle poses
    np.testing.assert_allclose(np.array(go2.body_q[0]), [0, 0, 0, 0, 0, 0, 1], atol=1e-7)
    hip = go2.body_label.index("/go2/RR_hip")
    np.testing.assert_allclose(np.array(go2.body_q[hip])[:3], [-0.1934, -0.0465, 0.0], atol=1e-6)
    calf = go2.body_label.index("/go2/FL_calf")
    np.testing.assert_allclose(np.array(go2.body_q[calf])[:3], [0.1934, 0.0465 + 0.0955, -0.213], atol=1e-6)


def test_go2_default_dfs_order_has_same_joints():
    builder, newton_warnings = _load(GO2_USDA, floating=True)
    assert not newton_warnings
    names = [label.rsplit("/", 1)[-1] for label in builder.joint_label[1:]]
    assert sorted(names) == sorted(P.JOINT_NAMES) and names[:3] == ["FL_hip_joint", "FL_thigh_joint", "FL_calf_joint"]


def test_go2_joint_axes_and_limits(go2):
    index = _joint_index(go2)
    for spec in P.joints():
        (dof,) = _dof_range(go2, index[spec.name])
        np.testing.assert_allclose(np.array(go2.joint_axis[dof]), spec.axis, atol=1e-7)
        assert go2.joint_limit_lower[dof] == pytest.approx(spec.lower, abs=1e-4)
        assert go2.joint_limit_upper[dof] == pytest.approx(spec.upper, abs=1e-4)


@pytest.mark.skipif(REF_XML is None, reason="shared/reference/unitree_go2/go2_primitives.xml not found")
def test_go2_limits_match_reference_xml(go2):
    root = ET.parse(REF_XML).getroot()
    ranges = {d.get("class"): d.find("joint").get("range") for d in root.iter("default") if d.find("joint") is not None}
    index = _joint_index(go2)
    for joint in root.iter("joint"):
        if not joint.get("name"):
            continue
        lo, hi = (float(v) for v in ranges[joint.get("class")].split())
        (dof,) = _dof_range(go2, index[joint.get("name")])
        assert go2.joint_limit_lower[dof] == pytest.approx(lo, abs=1e-4)
        assert go2.joint_limit_upper[dof] == pytest.approx(hi, abs=1e-4)


def test_go2_mass_properties(go2):
    total = float(sum(go2.body_mass))
    assert total == pytest.approx(15.206, rel=0.01)
    assert total == pytest.approx(P.TOTAL_MASS, rel=1e-6)
    for spec in P.LINKS:
        body = go2.body_label.index(f"/go2/{spec.name}")
        inert = spec.inertial
        assert go2.body_mass[body] == pytest.approx(inert.mass, rel=1e-6)
        np.testing.assert_allclose(np.array(go2.body_com[body]), inert.com, atol=1e-7)
        rot = _quat_matrix(inert.principal_axes)
        expected = rot @ np.diag(inert.diag_inertia) @ rot.T
        got = np.array(go2.body_inertia[body], dtype=np.float64).reshape(3, 3)
        np.testing.assert_allclose(got, expected, atol=1e-6 * max(inert.diag_inertia))
    # URDF full tensor of the base (Unitree go2_description): Ixx 0.02448, Iyy 0.098077, Izz 0.107, Ixz 0.0014849
    base = np.array(go2.body_inertia[0], dtype=np.float64).reshape(3, 3)
    np.testing.assert_allclose(np.diag(base), [0.02448, 0.098077, 0.107], rtol=2e-4)
    assert base[0, 2] == pytest.approx(0.0014849, rel=1e-3)


def test_go2_drives(go2):
    index = _joint_index(go2)
    for name in P.JOINT_NAMES:
        j = index[name]
        (dof,) = _dof_range(go2, j)
        assert go2.joint_target_ke[dof] == pytest.approx(25.0, rel=1e-5)
        assert go2.joint_target_kd[dof] == pytest.approx(0.5, rel=1e-5)
        assert go2.joint_effort_limit[dof] == pytest.approx(23.5, rel=1e-6)
        assert go2.joint_armature[dof] == pytest.approx(0.01, rel=1e-5)
        assert go2.joint_target_mode[dof] == int(newton.JointTargetMode.POSITION)
        # drive targets authored at the standing pose (joint_target_q uses the coordinate layout)
        assert go2.joint_target_q[go2.joint_q_start[j]] == pytest.approx(P.DEFAULT_JOINT_POS[name], abs=1e-5)
        assert go2.joint_q[go2.joint_q_start[j]] == 0.0  # rest pose: zero angles
    for dof in _dof_range(go2, 0):  # the floating base is not driven
        assert go2.joint_target_ke[dof] == 0.0 and go2.joint_armature[dof] == 0.0


def test_go2_collision_shapes(go2):
    labels = list(go2.shape_label)
    expected = {f"/go2/{spec.name}/{col.name}": (spec.name, col) for spec in P.LINKS for col in spec.collisions}
    assert sorted(labels) == sorted(expected)
    geo = {"box": newton.GeoType.BOX, "sphere": newton.GeoType.SPHERE, "cylinder": newton.GeoType.CYLINDER}
    for s, label in enumerate(labels):
        link_name, col = expected[label]
        assert go2.shape_body[s] == go2.body_label.index(f"/go2/{link_name}")
        assert go2.shape_type[s] == geo[col.kind]
        assert go2.shape_flags[s] & newton.ShapeFlags.COLLIDE_SHAPES
        np.testing.assert_allclose(np.array(go2.shape_transform[s])[:3], col.pos, atol=1e-6)
        np.testing.assert_allclose(np.array(go2.shape_scale[s])[: len(col.size)], col.size, rtol=1e-6)
    for leg in P.LEGS:
        s = labels.index(f"/go2/{leg}_calf/{leg}_foot")
        assert go2.shape_type[s] == newton.GeoType.SPHERE
        assert go2.shape_scale[s][0] == pytest.approx(0.022, rel=1e-6)
        np.testing.assert_allclose(np.array(go2.shape_transform[s])[:3], (-0.002, 0.0, -0.213), atol=1e-6)
    # the thigh box is turned 90 deg about y: its 0.213 m side runs down the thigh
    s = labels.index("/go2/FL_thigh/FL_thigh_box")
    q = np.array(go2.shape_transform[s])[3:]  # (x, y, z, w)
    long_axis = _quat_matrix([q[3], q[0], q[1], q[2]]) @ np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(np.abs(long_axis), [0.0, 0.0, 1.0], atol=1e-6)


def test_go2_self_collisions_filtered(go2):
    labels = list(go2.shape_label)
    pairs = {tuple(sorted(p)) for p in go2.shape_collision_filter_pairs}
    trunk, fl_foot, rl_foot = (
        labels.index(x) for x in ("/go2/base/trunk", "/go2/FL_calf/FL_foot", "/go2/RL_calf/RL_foot")
    )
    assert tuple(sorted((trunk, fl_foot))) in pairs
    assert tuple(sorted((fl_foot, rl_foot))) in pairs


# --------------------------------------------------------------------------------------------------------------------
# objects
# --------------------------------------------------------------------------------------------------------------------
OBJECT_CASES = [
    ("cube", (1.0, 1.0, 0.8), 5.0),
    ("cuboid", (1.2, 0.6, 0.5), 12.5),
    ("tri_prism", (1.2, 0.9, 0.6), 7.0),
]


@pytest.mark.parametrize(("shape", "size", "mass"), OBJECT_CASES)
def test_object_loads(tmp_path, shape, size, mass):
    path = M.write_object(tmp_path / f"{shape}.usda", shape, size, mass)
    builder, newton_warnings = _load(path, floating=True, load_visual_shapes=False)
    assert not newton_warnings, [str(w.message) for w in newton_warnings]
    assert builder.body_count == 1 and builder.body_label == [f"/{shape}"]
    assert builder.joint_count == 1 and builder.joint_type[0] == newton.JointType.FREE
    assert builder.body_mass[0] == pytest.approx(mass, rel=1e-4)
    com, diag = M.object_mass_properties(shape, size, mass)
    np.testing.assert_allclose(np.array(builder.body_com[0]), com, atol=1e-6)
    inertia = np.array(builder.body_inertia[0], dtype=np.float64).reshape(3, 3)
    np.testing.assert_allclose(inertia, np.diag(diag), rtol=1e-5, atol=1e-9)

    colliders = [s for s in range(builder.shape_count) if builder.shape_flags[s] & newton.ShapeFlags.COLLIDE_SHAPES]
    assert len(colliders) == 1
    (s,) = colliders
    assert builder.shape_label[s] == f"/{shape}/collision"
    np.testing.assert_allclose(np.array(builder.shape_transform[s]), [0, 0, 0, 0, 0, 0, 1], atol=1e-7)
    half = np.array(size) / 2.0
    if shape == "tri_prism":
        assert builder.shape_type[s] == newton.GeoType.CONVEX_MESH
        mesh = builder.shape_source[s]
        verts = np.array(mesh.vertices, dtype=np.float64) * np.array(builder.shape_scale[s])
        np.testing.assert_allclose(verts.min(axis=0), -half, atol=1e-6)
        np.testing.assert_allclose(verts.max(axis=0), half, atol=1e-6)
        L, W, H = size
        expected_verts = {(L / 2, 0.0, z) for z in (-H / 2, H / 2)}
        expected_verts |= {(-L / 2, y, z) for y in (-W / 2, W / 2) for z in (-H / 2, H / 2)}
        assert {tuple(np.round(v, 6)) for v in verts} == {tuple(np.round(v, 6)) for v in expected_verts}
        # the authored COM / inertia equal those Newton integrates over the hull at uniform density
        volume = L * W * H / 2.0
        m, c, i = newton.geometry.compute_inertia_shape(
            newton.GeoType.MESH, builder.shape_scale[s], mesh, density=mass / volume
        )
        assert m == pytest.approx(mass, rel=1e-4)
        np.testing.assert_allclose(np.array(c), com, atol=1e-5)
        np.testing.assert_allclose(np.array(i, dtype=np.float64).reshape(3, 3), np.diag(diag), rtol=1e-4, atol=1e-6)
        assert com[0] == pytest.approx(-L / 6.0)
    else:
        assert builder.shape_type[s] == newton.GeoType.BOX
        np.testing.assert_allclose(np.array(builder.shape_scale[s]), half, rtol=1e-6)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"shape": "sphere"}, "shape"),
        ({"shape": None}, "shape"),
        ({"size": (1.0, 0.0, 1.0)}, "size"),
        ({"size": (1.0, -1.0, 1.0)}, "size"),
        ({"size": (1.0, 1.0)}, "size"),
        ({"size": (1.0, math.inf, 1.0)}, "size"),
        ({"size": "big"}, "size"),
        ({"mass": 0.0}, "mass"),
        ({"mass": -2.0}, "mass"),
        ({"mass": math.nan}, "mass"),
        ({"mass": "heavy"}, "mass"),
        ({"color": (1.0, 2.0, 0.0)}, "color"),
        ({"color": (1.0, 0.0)}, "color"),
    ],
)
def test_object_bad_args(tmp_path, kwargs, field):
    args = {"shape": "cube", "size": (1.0, 1.0, 1.0), "mass": 1.0} | kwargs
    with pytest.raises(ValueError, match=field):
        M.write_object(tmp_path / "bad.usda", **args)
    assert not (tmp_path / "bad.usda").exists()


def test_object_filename():
    assert M.object_filename("cube", (1.0, 1.0, 0.8), 5.0) == "cube_1.0x1.0x0.8_5kg.usda"
    assert M.object_filename("tri_prism", (1.25, 0.5, 0.3), 2.5) == "tri_prism_1.25x0.5x0.3_2.5kg.usda"


def test_cli_script_mode(tmp_path):
    out = subprocess.run(
        [sys.executable, str(REPO / "usd" / "make_assets.py"), "--out", str(tmp_path)],
        capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    assert (tmp_path / "go2.usda").read_text() == GO2_USDA.read_text()
    assert (tmp_path / "LICENSE.unitree-go2").exists()
    example = tmp_path / "objects" / "cube_1.0x1.0x0.8_5kg.usda"
    assert example.exists() and str(example) in out.stdout
    assert example.read_text() == (REPO / "usd" / "objects" / example.name).read_text()
