"""One world (n robots + one object + terrain) replicated into `num_envs` Newton worlds, and the solver settings.

All worlds overlap at the origin (Newton keeps separate worlds from colliding) and share one global ground: a plane
(flat) or one random height field (rough). Index maps into Newton's flat arrays are fixed strides per world and are
checked against `model.body_world` at build time.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np
import warp as wp

import newton

from . import assets
from .tasks import TaskSpec, spawn_layout


@dataclass(frozen=True)
class SolverSettings:
    """MuJoCo-Warp settings (Isaac Lab's Newton preset for the Go2, Newton collision pipeline)."""

    iterations: int = 10
    ls_iterations: int = 20
    cone: str = "pyramidal"
    integrator: str = "implicitfast"
    impratio: float = 1.0
    substeps: int = 1
    """Solver steps per physics step of `TaskSpec.sim_dt` (Isaac Lab's newer rough preset uses 2)."""
    contact_ke: float = 1.6e5
    contact_kd: float = 1100.0
    """Contact stiffness (N/m) and damping (N s/m) of every shape, Isaac Lab's rough preset."""
    margin: float = 0.0
    gap: float = 0.02
    """Contact detection gap (m) of a shape pair: pairs closer than this become (speculative) contacts. Newton adds
    the two shapes' own gaps, so every shape gets half of it. 2 cm covers a 4 m/s approach at 200 Hz; a foot sphere
    on a height field makes a contact with each triangle within the gap (until stop 18 every shape had the whole
    2 cm, a 4 cm pair gap: 20.8 contacts per rough world instead of 14.2, `benchmarks/contact_gap_profile.py`)."""
    reduce_contacts: bool = False
    """Newton's global reduction of height-field (and mesh) triangle contacts through a hash table; flat scenes have
    none to reduce. Off since stop 21: on an H100 (3 Go2, 4096 rough worlds, `benchmarks/contact_gap_profile.py
    --kernels 25`) the reducer's kernels took 3.7 of a physics step's 6.5 ms of GPU time, to thin 2-6 contacts per foot
    sphere; unreduced, a rough world of 3 Go2 standing has 65.0 contacts instead of 44.9 and on CPU (64 worlds) the
    collision half of a step takes 7.7-7.8 instead of 13.9-14.7 ms, the solver the same within run-to-run noise
    (24.3-25.2 ms; `benchmarks/results/contact_reduction_cpu_*.json`)."""
    contacts_per_robot: int = 24
    contacts_extra: int = 40
    """nconmax per world = contacts_per_robot * n + contacts_extra (rough terrain doubles it)."""
    rows_per_contact: int = 4
    """njmax per world = rows_per_contact * nconmax + 32 per robot (pyramidal cones: 4 rows per condim-3 contact)."""
    object_support_side: float = 0.5
    """Rough terrain: an object whose footprint's shorter side is at least this (m) rests on an invisible plane at the
    height field's top level instead of on the field itself; 0 disables this. A flat-bottomed object spanning >= 5
    cells of 1-6 cm bumps is carried by the cells at the top level (one in six cells: the chance that none lies under
    a 0.5 m square is (5/6)^36 = 0.14%, under a 0.5 m prism's triangle about 2%; the smallest canonical prism,
    1.2 m, covers ~80 cells), so the plane is the same support, while the object-vs-field triangle tests
    (~290 triangle pairs per 1 m cube per physics step) were most of a rough step's collision time. Robots still
    walk on the height field."""

    @property
    def shape_gap(self) -> float:
        """Gap (m) given to every shape, terrain included: half the pair's."""
        return self.gap / 2

    def object_on_support_plane(self, spec: TaskSpec) -> bool:
        return (spec.terrain.kind == "rough" and self.object_support_side > 0
                and min(spec.object.size[:2]) >= self.object_support_side)

    def nconmax(self, num_robots: int, rough: bool) -> int:
        return (self.contacts_per_robot * num_robots + self.contacts_extra) * (2 if rough else 1)

    def njmax(self, num_robots: int, rough: bool) -> int:
        return self.rows_per_contact * self.nconmax(num_robots, rough) + 32 * num_robots

    def overridden(self, assignments: list[str]) -> "SolverSettings":
        """A copy with `FIELD=VALUE` assignments applied (benchmarks' `--set`), each value read as its field's type.
        Raises ValueError for an unknown field or a malformed assignment."""
        types = {f.name: type(getattr(self, f.name)) for f in fields(self)}
        changes = {}
        for item in assignments:
            name, sep, value = item.partition("=")
            if not sep or name not in types:
                raise ValueError(f"expected FIELD=VALUE with FIELD one of {sorted(types)}, got {item!r}")
            if types[name] is bool:
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(f"{name} takes true or false, got {value!r}")
                changes[name] = value.lower() in ("true", "1")
            else:
                changes[name] = types[name](value)
        return replace(self, **changes)


@dataclass
class Scene:
    """A finalized Newton model of `num_envs` worlds plus the index maps the env needs."""

    spec: TaskSpec
    model: newton.Model
    num_envs: int
    settings: SolverSettings
    bodies_per_world: int
    robot_body_ids: np.ndarray
    """(E, n, B) global body indices of each robot's bodies (B = 13 for go2: base first, then per leg)."""
    robot_base_ids: np.ndarray
    """(E, n) global body index of each robot's base."""
    object_body_ids: np.ndarray
    """(E,) global body index of the object."""
    robot_coord_start: np.ndarray
    """(E, n) start of each robot's joint coordinates in `joint_q` (go2: 7 free-joint coords then 12 joints)."""
    robot_dof_start: np.ndarray
    """(E, n) start of each robot's DoFs in `joint_qd` / `joint_target_*`."""
    object_coord_start: np.ndarray
    object_dof_start: np.ndarray
    body_names: list[str]
    """Body names of one robot, in its body order."""
    joint_coord_offsets: np.ndarray
    """(A,) offset of each actuated joint (go2: Isaac Lab order `assets.GO2_JOINT_NAMES`; point: x, y, yaw) in a
    robot's coordinates (add `robot_coord_start`)."""
    joint_dof_offsets: np.ndarray
    """(A,) the same in a robot's DoFs (add `robot_dof_start`)."""
    spawn_poses: list[tuple[float, float, float]]
    """Nominal (x, y, yaw) of each robot at yaw offset 0, around the object at the origin."""
    terrain_heights: np.ndarray | None
    """(ncol, nrow) height grid (m) of the rough terrain, indexed [x, y]; None for flat."""
    terrain_extent: float
    """Half side (m) of the terrain grid."""
    ground_shape: int
    build_s: float = 0.0
    info: dict = field(default_factory=dict)
    _height_grid: dict = field(default_factory=dict, repr=False)

    @property
    def num_robots(self) -> int:
        return self.spec.num_robots

    def height_at(self, xy: "torch.Tensor") -> "torch.Tensor":
        """Terrain height (m) under world points `xy` (..., 2): 0 on flat; on rough, bilinear in the height grid
        (equal to the simulator's triangulated surface at the grid nodes), clamped at the patch border."""
        import torch

        # the cached grid is looked up first: inside torch.compile, touching the numpy array makes Dynamo guard on
        # a `from_numpy` tensor, a guard that fails under inference mode (the env's rough-terrain units then fell
        # back to eager on CUDA: stop 41)
        grid = self._height_grid.get(xy.device)
        if grid is None:
            if self.terrain_heights is None:
                return torch.zeros(xy.shape[:-1], device=xy.device)
            grid = self._height_grid[xy.device] = torch.as_tensor(self.terrain_heights, device=xy.device)
        n = grid.shape[0]
        res = 2 * self.terrain_extent / (n - 1)
        u = ((xy + self.terrain_extent) / res).clamp(0, n - 1 - 1e-4)
        i0 = u.floor().long()
        f = u - i0
        ix, iy, fx, fy = i0[..., 0], i0[..., 1], f[..., 0], f[..., 1]
        h00, h10, h01, h11 = grid[ix, iy], grid[ix + 1, iy], grid[ix, iy + 1], grid[ix + 1, iy + 1]
        return (h00 * (1 - fx) + h10 * fx) * (1 - fy) + (h01 * (1 - fx) + h11 * fx) * fy


def rough_heights(spec: TaskSpec) -> np.ndarray:
    """Isaac Lab-style random_rough grid: heights drawn from {lo, lo+step, ..., hi} (m) per cell, shape (N, N)."""
    t = spec.terrain
    n = int(round(t.size / t.resolution)) + 1
    levels = np.arange(t.noise_range[0], t.noise_range[1] + 1e-9, t.noise_step)
    rng = np.random.default_rng(t.seed)
    return levels[rng.integers(0, len(levels), size=(n, n))].astype(np.float32)


def _add_object_support_plane(scene: newton.ModelBuilder, field: int, cfg, top: float, num_envs: int,
                               shapes_per_world: int, first_object_shape: int) -> None:
    """Invisible plane at height `top` (m) that only the objects touch; the objects stop touching the field `field`."""
    object_body = scene.shape_body[first_object_shape]  # world 0's object: its shapes close every world's block
    assert all(scene.shape_body[k] == object_body for k in range(first_object_shape, shapes_per_world))
    cfg = cfg.copy()
    cfg.is_visible = False
    plane = scene.add_ground_plane(height=top, cfg=cfg, label="object_support")
    for w in range(num_envs):
        base = w * shapes_per_world
        for k in range(shapes_per_world):
            scene.add_shape_collision_filter_pair(base + k, field if k >= first_object_shape else plane)


def physics_fingerprint(spec: TaskSpec, settings: SolverSettings | None = None) -> str:
    """16 hex digits over what a task's simulation is made of: its spec, the solver settings and the robot (the Go2's
    USD file, or the point robot's constants). A stream keys its memoised evaluations with it, so an SR measured
    under other physics (e.g. before stop 18 halved the pair contact gap) is re-measured instead of reused."""
    robot = (assets.GO2_USD.read_bytes() if spec.embodiment == "go2" else
             repr((assets.POINT_SIZE, assets.POINT_MASS, assets.POINT_HOVER_Z, assets.POINT_MAX_SPEED,
                   assets.POINT_DRIVE_KD, assets.POINT_EFFORT)).encode())
    return hashlib.sha256(repr((spec, settings or SolverSettings())).encode() + robot).hexdigest()[:16]


def robot_template(spec: TaskSpec, shape_cfg) -> newton.ModelBuilder:
    return assets.go2_builder(shape_cfg) if spec.embodiment == "go2" else assets.point_builder()


def build_scene(spec: TaskSpec, num_envs: int, device: str | None = None,
                settings: SolverSettings | None = None) -> Scene:
    """Build and finalize the replicated model of a task on `device` ('cpu' or 'cuda')."""
    settings = settings or SolverSettings()
    if not (isinstance(num_envs, int) and num_envs >= 1):
        raise ValueError(f"num_envs={num_envs!r}: must be an int >= 1")
    t0 = time.perf_counter()
    rough = spec.terrain.kind == "rough"
    shape_cfg = newton.ModelBuilder.ShapeConfig(ke=settings.contact_ke, kd=settings.contact_kd, margin=settings.margin,
                                                mu=spec.terrain.dynamic_friction)
    robot = robot_template(spec, shape_cfg)
    obj = assets.object_builder(spec.object, mu=spec.terrain.dynamic_friction)
    for k in range(obj.shape_count):  # USD-loaded colliders: the solver's contact stiffness and margin
        obj.shape_material_ke[k], obj.shape_material_kd[k] = settings.contact_ke, settings.contact_kd
        obj.shape_margin[k] = settings.margin

    poses = spawn_layout(spec)
    lift = spec.terrain.noise_range[1] if rough else 0.0
    world = assets.new_builder()
    for i, (x, y, yaw) in enumerate(poses):
        if spec.embodiment == "go2":
            rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), float(yaw))
            world.add_builder(robot, xform=wp.transform((x, y, assets.GO2_STAND_HEIGHT + lift), rot),
                              label_prefix=f"robot{i}")
        else:  # planar joint at the world origin: its coordinates (x, y, yaw) are the robot's world pose
            c0 = world.joint_coord_count
            world.add_builder(robot, xform=wp.transform_identity(), label_prefix=f"robot{i}")
            world.joint_q[c0:c0 + 3] = [x, y, yaw]
    world.add_builder(obj, xform=wp.transform((0.0, 0.0, spec.object.size[2] / 2 + lift + 0.002), wp.quat_identity()),
                      label_prefix="object")

    for k in range(world.shape_count):
        world.shape_gap[k] = settings.shape_gap
    scene = assets.new_builder()
    scene.replicate(world, num_envs)
    ground_cfg = newton.ModelBuilder.ShapeConfig(mu=spec.terrain.dynamic_friction, ke=settings.contact_ke,
                                                 kd=settings.contact_kd, margin=settings.margin, gap=settings.shape_gap)
    heights = None
    if rough:
        heights = rough_heights(spec)  # [row=y, col=x] as Newton's Heightfield
        half = spec.terrain.size / 2
        hf = newton.Heightfield(data=heights, nrow=heights.shape[0], ncol=heights.shape[1], hx=half, hy=half,
                                min_z=float(heights.min()), max_z=float(heights.max()))
        ground = scene.add_shape_heightfield(heightfield=hf, cfg=ground_cfg, label="terrain")
        if settings.object_on_support_plane(spec):
            _add_object_support_plane(scene, ground, ground_cfg, float(heights.max()), num_envs, world.shape_count,
                                      first_object_shape=world.shape_count - obj.shape_count)
    else:
        ground = scene.add_ground_plane(cfg=ground_cfg, label="terrain")
    model = scene.finalize(device=device)

    n, bpw = spec.num_robots, world.body_count
    rb = robot.body_count
    jpw, cpw, dpw = world.joint_count, world.joint_coord_count, world.joint_dof_count
    e = np.arange(num_envs)[:, None]
    robot_body_ids = (e[:, :, None] * bpw + (np.arange(n)[:, None] * rb + np.arange(rb))[None]).astype(np.int64)
    object_body_ids = np.arange(num_envs) * bpw + n * rb
    body_world = model.body_world.numpy()
    assert (body_world[robot_body_ids] == e[:, :, None]).all() and (body_world[object_body_ids] == e[:, 0]).all()
    rc, rd = robot.joint_coord_count, robot.joint_dof_count
    body_names = [lbl.split("/")[-1] for lbl in robot.body_label]
    base_local = body_names.index("base")
    joint_names = [lbl.split("/")[-1] for lbl in robot.joint_label]
    if spec.embodiment == "go2":
        js = [joint_names.index(nm) for nm in assets.GO2_JOINT_NAMES]
        coord_off = np.array([robot.joint_q_start[j] for j in js], dtype=np.int64)
        dof_off = np.array([robot.joint_qd_start[j] for j in js], dtype=np.int64)
    else:  # the planar joint's three coordinates x, y, yaw
        coord_off = dof_off = np.arange(3, dtype=np.int64)
    return Scene(
        spec=spec, model=model, num_envs=num_envs, settings=settings, bodies_per_world=bpw,
        robot_body_ids=robot_body_ids, robot_base_ids=robot_body_ids[:, :, base_local],
        object_body_ids=object_body_ids,
        robot_coord_start=(e * cpw + np.arange(n)[None] * rc).astype(np.int64),
        robot_dof_start=(e * dpw + np.arange(n)[None] * rd).astype(np.int64),
        object_coord_start=(np.arange(num_envs) * cpw + n * rc).astype(np.int64),
        object_dof_start=(np.arange(num_envs) * dpw + n * rd).astype(np.int64),
        body_names=body_names, joint_coord_offsets=coord_off, joint_dof_offsets=dof_off, spawn_poses=poses,
        terrain_heights=None if heights is None else np.ascontiguousarray(heights.T),
        terrain_extent=spec.terrain.size / 2, ground_shape=ground,
        build_s=time.perf_counter() - t0,
        info=dict(joints_per_world=jpw, coords_per_world=cpw, dofs_per_world=dpw, bodies_per_robot=rb,
                  joints_per_robot=robot.joint_count, dofs_per_robot=rd, shapes_per_world=world.shape_count,
                  object_mass=float(sum(obj.body_mass))),
    )
