"""Task factory: the typed, frozen `TaskSpec`, its validation, and the registry of tasks.

The 14 canonical tasks are the paper's Table "Canonical 14-task stream" (sizes L x W x H in m, masses in kg,
terrains) with the instructions of its Table "Pre-execution retrieval instructions", word for word.
Parametric variants (any embodiment, 1-4 robots, any object/terrain mix) come from `make_task` or from a
variant id of the form ``{n}d-{shape}-{terrain}[-{L}x{W}x{H}][-{mass}kg][-point]`` (see `get_task`).

Pure Python: this module imports neither newton nor warp, so `conquer tasks` is instant.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
from dataclasses import dataclass, field

SHAPES = ("cube", "cuboid", "tri_prism")
TERRAINS = ("flat", "rough")
EMBODIMENTS = ("go2", "point")
MAX_ROBOTS = 4
"""Largest team the token layout and spawn ring support (the paper runs 1-3, its deployment recipes 4)."""

SHAPE_WORDS = {"cube": "cube", "cuboid": "cuboid", "tri_prism": "triangular-prism"}
SHAPE_IDS = {"cube": "cube", "cuboid": "cuboid", "tri_prism": "tri"}
COUNT_WORDS = {1: "One", 2: "Two", 3: "Three", 4: "Four"}

ROBOT_FOOTPRINT = {"go2": (0.70, 0.31), "point": (0.60, 0.30)}
"""Planar footprint (length x, width y) in m of one robot, used for spawn placement checks."""
SPAWN_CLEARANCE = 0.15
"""Gap in m between the object's surface and the nearest point of a spawned robot."""
ROBOT_SEPARATION = 0.15
"""Minimum gap in m between the footprint circles of two spawned robots."""


class TaskSpecError(ValueError):
    """A `TaskSpec` field has a bad value; the message names the field and the fix."""


def _fail(field_name: str, value, why: str) -> None:
    raise TaskSpecError(f"TaskSpec.{field_name}={value!r}: {why}")


@dataclass(frozen=True)
class ObjectSpec:
    """The single movable object of a task."""

    shape: str
    """One of `SHAPES`: 'cube', 'cuboid' or 'tri_prism' (isosceles triangle footprint, vertical faces)."""
    size: tuple[float, float, float]
    """Length along x, width along y, height along z (m); the prism's footprint is L x W, extruded by H."""
    mass: float
    """Mass (kg)."""

    def __post_init__(self):
        if self.shape not in SHAPES:
            close = difflib.get_close_matches(str(self.shape), SHAPES, n=3, cutoff=0.3)
            hint = f" (close: {close})" if close else ""
            _fail("object.shape", self.shape, f"unknown shape; use one of {SHAPES}{hint}")
        positive = all(isinstance(s, (int, float)) and math.isfinite(s) and s > 0 for s in self.size)
        if len(self.size) != 3 or not positive:
            _fail("object.size", self.size, "needs three positive finite lengths (L, W, H) in m")
        if not (isinstance(self.mass, (int, float)) and math.isfinite(self.mass) and self.mass > 0):
            _fail("object.mass", self.mass, "must be a positive finite mass in kg")
        if self.shape == "cube" and not (self.size[0] == self.size[1]):
            _fail("object.size", self.size, "a 'cube' needs L == W (the paper's cube is 1.0 x 1.0 x 0.8); use 'cuboid'")
        object.__setattr__(self, "size", tuple(float(s) for s in self.size))
        object.__setattr__(self, "mass", float(self.mass))

    @property
    def half_extents(self) -> tuple[float, float, float]:
        """Half of the bounding box (m)."""
        return (self.size[0] / 2, self.size[1] / 2, self.size[2] / 2)

    def footprint_polygon(self) -> list[tuple[float, float]]:
        """Counter-clockwise footprint vertices in the object frame (m); the frame's origin is the bbox centre."""
        hx, hy, _ = self.half_extents
        if self.shape == "tri_prism":
            return [(-hx, -hy), (hx, 0.0), (-hx, hy)]
        return [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]


@dataclass(frozen=True)
class TerrainSpec:
    """Ground of every world: a plane or a shared random height field."""

    kind: str = "flat"
    """'flat' (plane) or 'rough' (random height field)."""
    static_friction: float = 1.0
    dynamic_friction: float = 0.95
    """Coulomb coefficients. MuJoCo has one sliding coefficient; the simulator uses `dynamic_friction`."""
    size: float = 8.0
    """Side of the square rough patch (m)."""
    resolution: float = 0.1
    """Height-field cell size (m), Isaac Lab's horizontal scale."""
    noise_range: tuple[float, float] = (0.01, 0.06)
    """Cell heights are drawn uniformly from this range in steps of `noise_step` (m), as Isaac Lab's random_rough."""
    noise_step: float = 0.01
    seed: int = 0
    """Seed of the height field (the terrain is part of the task, not of an episode)."""

    def __post_init__(self):
        if self.kind not in TERRAINS:
            _fail("terrain.kind", self.kind, f"unknown terrain; use one of {TERRAINS}")
        for name in ("static_friction", "dynamic_friction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                _fail(f"terrain.{name}", v, "must be a finite coefficient >= 0")
        lo, hi = self.noise_range
        if not (0 <= lo <= hi < 0.5):
            _fail("terrain.noise_range", self.noise_range, "needs 0 <= low <= high < 0.5 m")
        if not (self.size > 1.0 and 0 < self.resolution < self.size / 4):
            _fail("terrain.size", (self.size, self.resolution), "needs size > 1 m and 0 < resolution < size / 4")


@dataclass(frozen=True)
class TargetSpec:
    """How the goal of the object's centre is sampled at each reset (relative to the object's start)."""

    kind: str = "ring"
    """'ring': uniform angle on a circle of `radius` around the object (the paper's 1-robot 3 m cylinder);
    'box': x, y uniform in [-half_range, half_range] (the paper's team tasks)."""
    radius: float = 3.0
    """Ring radius (m)."""
    half_range: float = 3.0
    """Half side of the square of the 'box' sampler (m)."""

    def __post_init__(self):
        if self.kind not in ("ring", "box"):
            _fail("target.kind", self.kind, "use 'ring' or 'box'")
        if not (self.radius > 0 and self.half_range > 0):
            _fail("target.radius", (self.radius, self.half_range), "radius and half_range must be positive (m)")


@dataclass(frozen=True)
class SuccessSpec:
    """The paper's maintained-success rule."""

    tolerance: float = 0.2
    """Planar distance (m) between object centre and target that counts as in tolerance."""
    hold_steps: int = 50
    """Consecutive in-tolerance control steps that make a success (50 at 50 Hz = 1 s)."""

    def __post_init__(self):
        if not (self.tolerance > 0):
            _fail("success.tolerance", self.tolerance, "must be positive (m)")
        if not (isinstance(self.hold_steps, int) and self.hold_steps >= 1):
            _fail("success.hold_steps", self.hold_steps, "must be an int >= 1 (control steps)")


@dataclass(frozen=True)
class TaskSpec:
    """One push-to-goal task: who pushes what, where, for how long, and what counts as success."""

    task_id: str
    num_robots: int
    object: ObjectSpec
    terrain: TerrainSpec = field(default_factory=TerrainSpec)
    target: TargetSpec = field(default_factory=TargetSpec)
    success: SuccessSpec = field(default_factory=SuccessSpec)
    embodiment: str = "go2"
    """'go2' (12-D joint-position actions, the paper's benchmark) or 'point' (one rigid body per robot, planar
    velocity commands; cheap enough to learn on a CPU)."""
    episode_length_s: float = 20.0
    """Episode time limit (s); 1000 control steps at 50 Hz."""
    sim_dt: float = 0.005
    """Physics step (s): 200 Hz."""
    decimation: int = 4
    """Physics steps per control step (policy at 50 Hz)."""
    instruction: str = ""
    """Pre-execution retrieval instruction (the paper's table for canonical tasks; generated for variants)."""
    num_envs: int | None = None
    """Default parallel worlds for training; None gives the paper's 4096 (1-2 robots) / 2048 (3+ robots)."""
    canonical: bool = False
    """True for the paper's 14 tasks."""

    def __post_init__(self):
        if not isinstance(self.task_id, str) or not self.task_id:
            _fail("task_id", self.task_id, "must be a non-empty string")
        if self.embodiment not in EMBODIMENTS:
            _fail("embodiment", self.embodiment, f"unknown embodiment; use one of {EMBODIMENTS}")
        if not (isinstance(self.num_robots, int) and 1 <= self.num_robots <= MAX_ROBOTS):
            _fail("num_robots", self.num_robots, f"must be an int in 1..{MAX_ROBOTS}")
        decimation_ok = isinstance(self.decimation, int) and self.decimation >= 1
        if not (self.episode_length_s > 0 and self.sim_dt > 0 and decimation_ok):
            _fail("episode_length_s", (self.episode_length_s, self.sim_dt, self.decimation),
                  "episode length and dt must be positive and decimation an int >= 1")
        if self.num_envs is not None and not (isinstance(self.num_envs, int) and self.num_envs >= 1):
            _fail("num_envs", self.num_envs, "must be None or an int >= 1")
        if not self.instruction:
            object.__setattr__(self, "instruction",
                               default_instruction(self.num_robots, self.terrain.kind, self.object.shape))
        spawn_layout(self)  # raises TaskSpecError naming num_robots / object.size when the scene cannot place them

    @property
    def control_dt(self) -> float:
        """Policy step (s)."""
        return self.sim_dt * self.decimation

    @property
    def max_episode_steps(self) -> int:
        """Control steps per episode."""
        return int(round(self.episode_length_s / self.control_dt))

    @property
    def default_num_envs(self) -> int:
        """The paper's env counts: 4096 for 1-2 robots, 2048 for 3 (and 4)."""
        if self.num_envs is not None:
            return self.num_envs
        return 4096 if self.num_robots <= 2 else 2048

    def replace(self, **changes) -> "TaskSpec":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "TaskSpec":
        d = dict(d)
        d["object"] = ObjectSpec(**{**d["object"], "size": tuple(d["object"]["size"])})
        d["terrain"] = TerrainSpec(**{**d["terrain"], "noise_range": tuple(d["terrain"]["noise_range"])})
        d["target"] = TargetSpec(**d["target"])
        d["success"] = SuccessSpec(**d["success"])
        return TaskSpec(**d)


def default_instruction(num_robots: int, terrain: str, shape: str) -> str:
    """The paper's instruction pattern: 'Two robot dogs on flat terrain push a yellow cuboid box toward the goal.'"""
    dogs = "robot dog" if num_robots == 1 else "robot dogs"
    verb = "pushes" if num_robots == 1 else ("surround and push" if num_robots >= 3 else "push")
    return (f"{COUNT_WORDS[num_robots]} {dogs} on {terrain} terrain {verb} a yellow {SHAPE_WORDS[shape]} box "
            "toward the goal.")


def _ray_to_boundary(polygon: list[tuple[float, float]], angle: float) -> float:
    """Distance (m) from the origin to the polygon boundary along `angle` (origin inside the polygon)."""
    dx, dy = math.cos(angle), math.sin(angle)
    best = math.inf
    for (x0, y0), (x1, y1) in zip(polygon, polygon[1:] + polygon[:1]):
        ex, ey = x1 - x0, y1 - y0
        den = dx * ey - dy * ex
        if abs(den) < 1e-12:
            continue
        t = (x0 * ey - y0 * ex) / den
        u = (x0 * dy - y0 * dx) / den
        if t > 0 and -1e-9 <= u <= 1 + 1e-9:
            best = min(best, t)
    return best


def spawn_layout(spec: TaskSpec, yaw_offset: float = 0.0) -> list[tuple[float, float, float]]:
    """Ring-style start poses (x, y, yaw) of the robots around the object at the origin, facing its centre.

    Robot i sits on the ray at angle yaw_offset + pi + 2 pi i / n (so a single robot starts behind the object, on
    -x), at the object's boundary plus `SPAWN_CLEARANCE` plus half the robot's length. Raises `TaskSpecError` when
    robots would overlap each other or leave the 8 m terrain patch.
    """
    length, width = ROBOT_FOOTPRINT[spec.embodiment]
    robot_radius = 0.5 * math.hypot(length, width)
    polygon = spec.object.footprint_polygon()
    n = spec.num_robots
    poses = []
    for i in range(n):
        angle = yaw_offset + math.pi + 2 * math.pi * i / n
        r = _ray_to_boundary(polygon, angle) + SPAWN_CLEARANCE + length / 2
        poses.append((r * math.cos(angle), r * math.sin(angle), math.atan2(-math.sin(angle), -math.cos(angle))))
    for i in range(n):
        for j in range(i + 1, n):
            d = math.dist(poses[i][:2], poses[j][:2])
            if d < 2 * robot_radius + ROBOT_SEPARATION:
                _fail("num_robots", n, f"robots {i} and {j} would start {d:.2f} m apart around a "
                      f"{spec.object.size} m {spec.object.shape}; fewer robots or a larger object are needed")
    reach = max(math.hypot(x, y) for x, y, _ in poses) + robot_radius
    if reach > spec.terrain.size / 2:
        _fail("object.size", spec.object.size, f"the spawn ring reaches {reach:.2f} m from the centre, beyond the "
              f"{spec.terrain.size} m terrain patch; use a smaller object")
    return poses


# ----------------------------------------------------------------------------------------------------------
# Registry
# ----------------------------------------------------------------------------------------------------------

_CANONICAL_ROWS = [
    # task id, robots, shape, size (m), mass (kg), terrain   -- the paper's Table "Canonical 14-task stream"
    ("1d-cube-flat", 1, "cube", (1.0, 1.0, 0.8), 5.0, "flat"),
    ("1d-cube-rough", 1, "cube", (1.0, 1.0, 0.8), 5.0, "rough"),
    ("1d-cuboid-flat", 1, "cuboid", (1.5, 0.8, 0.6), 5.0, "flat"),
    ("1d-cuboid-rough", 1, "cuboid", (1.5, 0.8, 0.6), 5.0, "rough"),
    ("1d-tri-flat", 1, "tri_prism", (1.2, 1.2, 0.8), 5.0, "flat"),
    ("1d-tri-rough", 1, "tri_prism", (1.2, 1.2, 0.8), 5.0, "rough"),
    ("2d-cuboid-flat", 2, "cuboid", (2.0, 1.0, 0.6), 20.0, "flat"),
    ("2d-cuboid-rough", 2, "cuboid", (2.0, 1.0, 0.6), 20.0, "rough"),
    ("2d-tri-flat", 2, "tri_prism", (1.5, 1.5, 0.8), 20.0, "flat"),
    ("2d-tri-rough", 2, "tri_prism", (1.5, 1.5, 0.8), 20.0, "rough"),
    ("3d-cuboid-flat", 3, "cuboid", (2.4, 1.2, 0.6), 30.0, "flat"),
    ("3d-cuboid-rough", 3, "cuboid", (2.4, 1.2, 0.6), 30.0, "rough"),
    ("3d-tri-flat", 3, "tri_prism", (1.8, 1.8, 1.0), 30.0, "flat"),
    ("3d-tri-rough", 3, "tri_prism", (1.8, 1.8, 1.0), 30.0, "rough"),
]

CANONICAL_TASK_IDS: tuple[str, ...] = tuple(row[0] for row in _CANONICAL_ROWS)
"""The paper's 14 tasks in stream order."""


def terrain_for(kind: str) -> TerrainSpec:
    """The paper's terrains: flat plane with friction 1.0 / 0.95; rough height field with 1.0 / 1.0."""
    if kind == "flat":
        return TerrainSpec(kind="flat", static_friction=1.0, dynamic_friction=0.95)
    return TerrainSpec(kind="rough", static_friction=1.0, dynamic_friction=1.0)


def make_task(num_robots: int, shape: str, size, mass: float, terrain: str = "flat", *, embodiment: str = "go2",
              task_id: str | None = None, **overrides) -> TaskSpec:
    """A task of any robot count / object / terrain, with the paper's target sampler for that team size."""
    if terrain not in TERRAINS:
        _fail("terrain.kind", terrain, f"unknown terrain; use one of {TERRAINS}")
    target = TargetSpec(kind="ring") if num_robots == 1 else TargetSpec(kind="box")
    if task_id is None:
        task_id = variant_id(num_robots, shape, size, mass, terrain, embodiment)
    return TaskSpec(task_id=task_id, num_robots=num_robots, object=ObjectSpec(shape, tuple(size), mass),
                    terrain=terrain_for(terrain), target=target, embodiment=embodiment, **overrides)


def variant_id(num_robots, shape, size, mass, terrain, embodiment="go2") -> str:
    """`{n}d-{shape}-{terrain}-{L}x{W}x{H}-{mass}kg[-point]`."""
    dims = "x".join(f"{s:g}" for s in size)
    suffix = "" if embodiment == "go2" else f"-{embodiment}"
    return f"{num_robots}d-{SHAPE_IDS.get(shape, shape)}-{terrain}-{dims}-{mass:g}kg{suffix}"


def _canonical() -> dict[str, TaskSpec]:
    tasks = {}
    for tid, n, shape, size, mass, terrain in _CANONICAL_ROWS:
        tasks[tid] = make_task(n, shape, size, mass, terrain, task_id=tid, canonical=True)
    return tasks


REGISTRY: dict[str, TaskSpec] = _canonical()
"""Canonical tasks plus named variants (register more with `register`)."""


def register(spec: TaskSpec, *, overwrite: bool = False) -> TaskSpec:
    """Add a task to the registry under its id."""
    if spec.task_id in REGISTRY and not overwrite:
        raise TaskSpecError(f"task id {spec.task_id!r} is already registered; pass overwrite=True to replace it")
    REGISTRY[spec.task_id] = spec
    return spec


# Named variants: the deployment recipes' 4-robot 2.10 x 1.40 x 0.50 m, 60 kg cuboid, and point-embodiment twins of
# the canonical tasks (same scenes, one rigid body per robot) for CPU learning tests and demos.
register(make_task(4, "cuboid", (2.10, 1.40, 0.50), 60.0, "flat", task_id="4d-cuboid-flat-deploy"))
TWINS: dict[str, str] = {}
"""Registered point twin id -> the canonical task it was made from (same scene and instruction)."""
for _tid in CANONICAL_TASK_IDS:
    _base = REGISTRY[_tid]
    register(_base.replace(task_id=f"{_tid}-point", embodiment="point", canonical=False))
    # "-mini": the same scene with the target 1 m away and 8 s episodes, so a 2-core CPU learns it in minutes
    # (the CPU learning tests and the default `conquer stream`).
    register(_base.replace(task_id=f"{_tid}-point-mini", embodiment="point", canonical=False, episode_length_s=8.0,
                           target=dataclasses.replace(_base.target, radius=1.0, half_range=1.0), num_envs=64))
    TWINS[f"{_tid}-point"] = TWINS[f"{_tid}-point-mini"] = _tid


def canonical_twin(task_id: str | None) -> str | None:
    """The canonical task a registered twin was made from (`1d-cube-flat-point-mini` -> `1d-cube-flat`, also with an
    episode-length suffix: `1d-cube-flat-point-mini-2s`); any other id unchanged."""
    if task_id is None:
        return None
    base = without_episode_length(task_id)
    return TWINS.get(base, base)


_EPISODE_RE = re.compile(r"^(?P<base>.+)-(?P<seconds>[0-9]+(?:\.[0-9]+)?)s$")
"""`<task id>-<L>s`: that task with `episode_length_s` = L (Isaac Lab's `episode_length_s` override, as an id)."""


def without_episode_length(task_id: str) -> str:
    """The id without an episode-length suffix (`2d-cube-rough-2.5s` -> `2d-cube-rough`)."""
    m = _EPISODE_RE.match(task_id)
    return m["base"] if m else task_id


def is_point_mini(task_id: str) -> bool:
    """A `-point-mini` twin (the CPU demo's and tests' tasks), whatever its episode length."""
    return without_episode_length(task_id).endswith("-point-mini")


_VARIANT_RE = re.compile(
    r"^(?P<n>[1-4])d-(?P<shape>cube|cuboid|tri)-(?P<terrain>flat|rough)"
    r"(?:-(?P<size>[0-9.]+x[0-9.]+x[0-9.]+))?(?:-(?P<mass>[0-9.]+)kg)?(?:-(?P<emb>point|go2))?$"
)


def get_task(task_id: str) -> TaskSpec:
    """Look up a registered task, or build a parametric variant from its id.

    Variant ids: ``2d-cube-rough-1.2x1.2x0.8-12kg`` or ``3d-tri-flat-point`` (size and mass default to the
    canonical task of the same shape and robot count, or to the nearest robot count that has one); any id with an
    episode-length suffix ``-<L>s`` (``1d-cube-flat-point-mini-2s``) is that task with L-second episodes (a variant,
    never canonical: the CPU stream tests use 2 s episodes, a quarter of the evaluation steps of 8 s).
    Unknown ids raise `KeyError` listing the close matches.
    """
    spec = _registered_or_variant(task_id)
    timed = _EPISODE_RE.match(task_id)
    if spec is None and timed and (base := _registered_or_variant(timed["base"])) is not None:
        spec = base.replace(task_id=task_id, episode_length_s=float(timed["seconds"]), canonical=False)
    if spec is not None:
        return spec
    close = difflib.get_close_matches(task_id, list(REGISTRY), n=5, cutoff=0.5)
    hint = f" Close matches: {', '.join(close)}." if close else ""
    raise KeyError(f"unknown task id {task_id!r}.{hint} `conquer tasks` lists all; variant ids look like "
                   f"'2d-cube-rough-1.2x1.2x0.8-12kg', '3d-tri-flat-point' or '1d-cube-flat-10s'.")


def _registered_or_variant(task_id: str) -> TaskSpec | None:
    """The registered task of that id, or the parametric variant its id spells, or None."""
    if task_id in REGISTRY:
        return REGISTRY[task_id]
    m = _VARIANT_RE.match(task_id)
    if m is None:
        return None
    n, shape_id, terrain = int(m["n"]), m["shape"], m["terrain"]
    shape = {"cube": "cube", "cuboid": "cuboid", "tri": "tri_prism"}[shape_id]
    base = _nearest_canonical(n, shape)
    size = tuple(float(v) for v in m["size"].split("x")) if m["size"] else base.object.size
    mass = float(m["mass"]) if m["mass"] else base.object.mass
    return make_task(n, shape, size, mass, terrain, embodiment=m["emb"] or "go2", task_id=task_id)


def _nearest_canonical(num_robots: int, shape: str) -> TaskSpec:
    candidates = [REGISTRY[t] for t in CANONICAL_TASK_IDS if REGISTRY[t].object.shape == shape]
    return min(candidates, key=lambda s: abs(s.num_robots - num_robots))


def list_tasks(canonical_only: bool = False) -> list[TaskSpec]:
    """Registered tasks, canonical first in stream order."""
    specs = list(REGISTRY.values())
    return [s for s in specs if s.canonical] if canonical_only else specs
