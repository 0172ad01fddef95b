"""Headless RGB views of one world of a `PushEnv`: a side-oblique and a top (bird's-eye) camera, PNGs, rollout GIFs.

The images are ray traced by Newton's own camera sensor (`newton.sensors.SensorCamera`, Warp ray tracing over the
model's shapes and the shape BVH; it runs on CPU and CUDA, on the env's device) from the env's current `body_q`:
robots (each robot's collision shapes in its own colour), the object (yellow, the paper's "yellow box"), the ground
(grey plane or height field, a directional light with shadows, hemispheric ambient). Two overlays are computed here
from the same camera rays and Newton's depth / shape-index images: 1 m grid lines on the ground pixels (at the hit
points, so they follow the terrain) and the target, which is not a model shape: a red disc of the success
tolerance's radius on the terrain under it plus a thin red pole, ray cast and depth-tested against Newton's hits (so
whatever stands in front of it occludes it).

Camera convention (Newton's): a camera looks along its local -Z with +Y up and +X right; `Camera.project` maps world
points to pixel (column, row) with row 0 at the top. The top view has world +x to the right and +y up the image.

Colours are display/sRGB; the renderer swaps its own colour table into `model.shape_color` only for the duration of
a render, so the model keeps its own colours.
"""

from __future__ import annotations

import functools
import math
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

OBJECT_COLOR = (0.95, 0.80, 0.08)
"""The object: yellow."""
ROBOT_COLORS = ((0.12, 0.40, 0.90), (0.62, 0.25, 0.85), (0.05, 0.70, 0.70), (0.95, 0.40, 0.70))
"""One colour per robot (blue, purple, teal, pink), cycled past four."""
GROUND_COLOR = (0.62, 0.62, 0.62)
TARGET_COLOR = (0.90, 0.08, 0.08)
TARGET_RING_COLOR = (0.55, 0.02, 0.02)
SKY_COLOR = (0.62, 0.76, 0.92)
POLE_RADIUS = 0.025
POLE_HEIGHT = 0.6
"""The target marker: a red disc of the success tolerance's radius on the ground and a thin red pole (m)."""
VIEWS = ("side", "top")
DEFAULT_FOV = math.radians(50.0)
"""Vertical field of view of both cameras."""
SIDE_PITCH = math.radians(32.0)
"""Downward tilt of the side-oblique camera."""
SIDE_AZIMUTH = math.radians(-60.0)
LIGHT_DIRECTION = tuple(float(v) for v in np.array([-0.45, 0.35, -1.0]) / np.linalg.norm([-0.45, 0.35, -1.0]))
"""Direction the directional light travels (down, from +x -y)."""
"""Direction (from +x, counter-clockwise) from the scene centre to the side-oblique camera."""


def _pack_rgba(rgb) -> int:
    r, g, b = (int(round(255 * min(max(c, 0.0), 1.0))) for c in rgb)
    return (0xFF << 24) | (b << 16) | (g << 8) | r


def _unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """(..., ) uint32 RGBA (R in the low byte) -> (..., 3) uint8."""
    p = packed.astype(np.uint32)
    return np.stack([(p >> s) & 0xFF for s in (0, 8, 16)], axis=-1).astype(np.uint8)


def _quat_from_matrix(m: np.ndarray) -> tuple[float, float, float, float]:
    """Rotation matrix (3, 3) -> quaternion (x, y, z, w)."""
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return float(x), float(y), float(z), float(w)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: world position, camera-to-world rotation (columns: right, up, back), vertical fov, size."""

    position: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...]
    fov: float
    width: int
    height: int

    @classmethod
    def look_at(cls, eye, target, width: int, height: int, fov: float = DEFAULT_FOV, up=(0.0, 0.0, 1.0)) -> "Camera":
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
        fwd = target - eye
        fwd /= np.linalg.norm(fwd)
        if abs(float(fwd @ up)) > 0.999:  # looking straight down: image up is world +y
            up = np.array([0.0, 1.0, 0.0])
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        cam_up = np.cross(right, fwd)
        rot = np.stack([right, cam_up, -fwd], axis=1)
        return cls(tuple(float(v) for v in eye), tuple(tuple(float(v) for v in row) for row in rot), float(fov),
                   int(width), int(height))

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.rotation, dtype=np.float64)

    def rays(self) -> np.ndarray:
        """(H, W, 3) float32 unit ray directions in camera space through the pixel centres (Newton's pinhole layout)."""
        return _camera_rays(self.width, self.height, self.fov)

    def world_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Ray origin (3,) and world directions (H, W, 3) float32."""
        return np.asarray(self.position, dtype=np.float32), self.rays() @ self.matrix.T.astype(np.float32)

    def project(self, points) -> np.ndarray:
        """World points (..., 3) -> (..., 3) of pixel column, pixel row (row 0 at the top) and depth along the view
        axis (m; <= 0 behind the camera)."""
        p = (np.asarray(points, dtype=np.float64) - np.asarray(self.position)) @ self.matrix  # camera frame
        depth = -p[..., 2]
        t = math.tan(self.fov / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = p[..., 0] / depth / (2 * t * self.width / self.height)
            v = -p[..., 1] / depth / (2 * t)
        return np.stack([(u + 0.5) * self.width, (v + 0.5) * self.height, depth], axis=-1)


@functools.lru_cache(maxsize=8)
def _camera_rays(w: int, h: int, fov: float) -> np.ndarray:
    t = math.tan(fov / 2)
    u = (np.arange(w) + 0.5) / w - 0.5
    v = (np.arange(h) + 0.5) / h - 0.5
    d = np.empty((h, w, 3))
    d[..., 0] = (u * 2 * t * w / h)[None, :]
    d[..., 1] = (-v * 2 * t)[:, None]
    d[..., 2] = -1.0
    d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)
    d.flags.writeable = False
    return d


# --------------------------------------------------------------------------------------------------------------
def _check_world(env, world) -> None:
    if not (isinstance(world, (int, np.integer)) and 0 <= world < env.num_envs):
        raise ValueError(f"world={world!r}: this env has worlds 0..{env.num_envs - 1}")


def _world_points(env, world: int) -> dict[str, np.ndarray]:
    """Host copies of the positions that frame a world: robot bases (n, 3), object (3,), target (3,)."""
    _check_world(env, world)
    bq = env.body_q
    base = bq[env.base_ids[world], :3].detach().cpu().numpy().astype(np.float64)
    obj = bq[env.object_ids[world], :3].detach().cpu().numpy().astype(np.float64)
    tgt = env.target_pos[world].detach().cpu().numpy().astype(np.float64)
    return {"robots": base, "object": obj, "target": tgt}


def _ground_height(env, xy) -> float:
    import torch

    xy_t = torch.as_tensor(np.asarray(xy, dtype=np.float32)[None], device=env.device)
    return float(env.scene.height_at(xy_t)[0])


@dataclass(frozen=True)
class Framing:
    """What a view is centred on (world x, y, z) and the radius (m) it must show."""

    center: tuple[float, float, float]
    radius: float

    @classmethod
    def of(cls, env, world: int = 0, margin: float = 0.8) -> "Framing":
        pts = _world_points(env, world)
        xy = np.concatenate([pts["robots"][:, :2], pts["object"][None, :2], pts["target"][None, :2]])
        lo, hi = xy.min(0), xy.max(0)
        c = (lo + hi) / 2
        r = float(np.linalg.norm(xy - c, axis=1).max()) + margin + max(env.spec.object.half_extents[:2])
        return cls((float(c[0]), float(c[1]), _ground_height(env, c)), max(r, 1.5))

    def camera(self, view: str, width: int, height: int, fov: float = DEFAULT_FOV) -> Camera:
        cx, cy, cz = self.center
        t = math.tan(fov / 2)
        fit = self.radius / (t * min(1.0, width / height))  # distance at which the radius fills the short side
        if view == "top":
            return Camera.look_at((cx, cy, cz + fit + 0.5), (cx, cy, cz), width, height, fov)
        if view == "side":
            d = fit * 0.8 + 0.5
            eye = (cx + d * math.cos(SIDE_PITCH) * math.cos(SIDE_AZIMUTH),
                   cy + d * math.cos(SIDE_PITCH) * math.sin(SIDE_AZIMUTH), cz + 0.3 + d * math.sin(SIDE_PITCH))
            return Camera.look_at(eye, (cx, cy, cz + 0.3), width, height, fov)
        raise ValueError(f"view {view!r}: must be one of {VIEWS}")


# --------------------------------------------------------------------------------------------------------------
class EnvRenderer:
    """A Newton `SensorCamera` over an env's model plus this module's colour table; one per env (`renderer_for`)."""

    def __init__(self, env, shadows: bool = True):
        import warp as wp

        from . import quiet_warp

        quiet_warp()
        from newton import GeoType
        from newton.sensors import SensorCamera

        self.env_ref = weakref.ref(env)
        self.model = model = env.scene.model
        self.device = model.device
        self.timings: dict[str, float] = {}
        cfg = SensorCamera.RenderConfig(enable_shadows=shadows)
        clear = SensorCamera.ClearData(clear_color=_pack_rgba(SKY_COLOR))
        self.sensor = SensorCamera(model, default_render_config=cfg, default_clear_data=clear, load_textures=False)
        self.sensor.create_default_light(enable_shadows=shadows, direction=wp.vec3f(*LIGHT_DIRECTION))
        # colour table: robots by robot index, the object yellow, terrain grey
        colors = model.shape_color.numpy().copy() if model.shape_color is not None else np.ones((model.shape_count, 3))
        shape_body = model.shape_body.numpy()
        shape_type = model.shape_type.numpy()
        n, B = env.scene.robot_body_ids.shape[1:]
        robot_index = {int(b): (k // B) % n for k, b in enumerate(env.scene.robot_body_ids.reshape(-1))}
        objects = set(int(b) for b in env.scene.object_body_ids)
        for s in range(model.shape_count):
            b = int(shape_body[s])
            if b in robot_index:
                colors[s] = ROBOT_COLORS[robot_index[b] % len(ROBOT_COLORS)]
            elif b in objects:
                colors[s] = OBJECT_COLOR
            elif b < 0 and int(shape_type[s]) in (int(GeoType.PLANE), int(GeoType.HFIELD)):
                colors[s] = GROUND_COLOR
        self.shape_color = wp.array(colors.astype(np.float32), dtype=wp.vec3, device=self.device)
        self.ground_shape = int(env.scene.ground_shape)
        self._rays: dict[tuple, object] = {}

    def _camera_rays(self, cam: Camera):
        import warp as wp

        key = (cam.width, cam.height, cam.fov)
        if key not in self._rays:
            d = cam.rays().astype(np.float32)
            bundle = np.zeros((cam.height, cam.width, 1, 2, 3), dtype=np.float32)
            bundle[:, :, 0, 1] = d
            self._rays[key] = wp.array(bundle, dtype=wp.vec3f, device=self.device)
        return self._rays[key]

    def render(self, cams: list[Camera], world: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ray trace `cams` (same size) of `world` from the env's current state -> RGB (V, H, W, 3) uint8, ray
        depth (V, H, W) float32 (m, <= 0 where no hit) and the hit shape index (V, H, W) (0xFFFFFFFF: none)."""
        import warp as wp

        env = self.env_ref()
        w, h = cams[0].width, cams[0].height
        if any((c.width, c.height, c.fov) != (w, h, cams[0].fov) for c in cams):
            raise ValueError("cameras rendered together must share width, height and fov")
        _check_world(env, world)
        state = env.sim.state_0
        xforms = wp.array([wp.transformf(wp.vec3f(*c.position), wp.quatf(*_quat_from_matrix(c.matrix))) for c in cams],
                          dtype=wp.transformf, device=self.device)
        color = self.sensor.allocate_image_color(len(cams), w, h)
        depth = self.sensor.allocate_image_depth(len(cams), w, h)
        shape = self.sensor.allocate_image_shape_index(len(cams), w, h)
        worlds = wp.array([world] * len(cams), dtype=wp.int32, device=self.device)
        model = self.model
        own = model.shape_color
        model.shape_color = self.shape_color
        try:
            model.bvh_refit_shapes(state)
            self.sensor.update(state, xforms, self._camera_rays(cams[0]), color_image=color, depth_image=depth,
                               shape_index_image=shape, world_indices=worlds)
        finally:
            model.shape_color = own
        return _unpack_rgb(color.numpy()), depth.numpy(), shape.numpy()


_RENDERERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def renderer_for(env) -> EnvRenderer:
    """The cached `EnvRenderer` of `env` (built on first use: kernel compilation takes a while the first time)."""
    r = _RENDERERS.get(env)
    if r is None:
        r = _RENDERERS[env] = EnvRenderer(env)
    return r


def _draw_grid(cam: Camera, rays, rgb: np.ndarray, depth: np.ndarray, ground: np.ndarray, spacing: float = 1.0) -> None:
    """Darken the ground along world x/y lines every `spacing` m (anti-aliased over the pixel footprint), at the
    ground points Newton's ray hits give (o + depth * d), so the lines follow the terrain."""
    o, d = rays
    p = o[:2] + depth[..., None] * d[..., :2]
    foot = np.maximum(depth, 1e-3) * (2 * math.tan(cam.fov / 2) / cam.height)  # m per pixel at the hit
    dist = np.abs((p / spacing + 0.5) % 1.0 - 0.5) * spacing  # (H, W, 2) m to the nearest line
    line = np.clip(1.0 - dist / (0.6 * foot[..., None] + 0.01), 0.0, 1.0).max(-1)
    line = np.where(ground, line * np.clip((spacing / foot - 10.0) / 10.0, 0.0, 1.0), 0.0)  # fade where lines crowd
    rgb[:] = (rgb * (1.0 - 0.28 * line[..., None])).astype(np.uint8)  # lines on ground pixels only


def _draw_target(env, world: int, rays, rgb: np.ndarray, depth: np.ndarray) -> None:
    """Ray cast the target disc (radius = success tolerance, on the terrain under the target) into `rgb` in place,
    where it is nearer than Newton's hit along the same ray."""
    tgt = env.target_pos[world].detach().cpu().numpy().astype(np.float64)
    z = _ground_height(env, tgt[:2]) + 0.01
    r = float(env.spec.success.tolerance)
    o, d = rays
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (z - o[2]) / d[..., 2]
    hit = o + t[..., None] * d
    rho = np.hypot(hit[..., 0] - tgt[0], hit[..., 1] - tgt[1])
    visible = (t > 0) & ((depth <= 0) | (t <= depth + 0.03))
    rgb[visible & (rho <= 0.8 * r)] = np.array(TARGET_COLOR) * 255
    rgb[visible & (rho > 0.8 * r) & (rho <= r)] = np.array(TARGET_RING_COLOR) * 255
    # a thin vertical pole (radius POLE_RADIUS, POLE_HEIGHT tall) at the target, so it shows in oblique views too
    ox, oy = o[0] - tgt[0], o[1] - tgt[1]
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (ox * d[..., 0] + oy * d[..., 1])
    c = ox * ox + oy * oy - POLE_RADIUS ** 2
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        tp = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    zp = o[2] + tp * d[..., 2]
    pole = (disc > 0) & (tp > 0) & (zp >= z) & (zp <= z + POLE_HEIGHT) & ((depth <= 0) | (tp <= depth + 0.01))
    hx, hy = ox + tp * d[..., 0], oy + tp * d[..., 1]  # outward normal (x, y) * radius: lit side brighter
    lx, ly = LIGHT_DIRECTION[0], LIGHT_DIRECTION[1]
    shade = 0.65 + 0.35 * np.clip(-(lx * hx + ly * hy) / (POLE_RADIUS * math.hypot(lx, ly)), 0.0, 1.0)
    rgb[pole] = (np.array(TARGET_COLOR) * 255 * shade[pole][:, None]).astype(np.uint8)


def render_views(env, world: int = 0, width: int = 320, height: int = 240, views=VIEWS,
                 framing: Framing | None = None) -> dict[str, np.ndarray]:
    """RGB views {'side', 'top'} -> (height, width, 3) uint8 of `world`'s current state."""
    views = tuple(views)
    for v in views:
        if v not in VIEWS:
            raise ValueError(f"view {v!r}: must be one of {VIEWS}")
    framing = framing or Framing.of(env, world)
    cams = [framing.camera(v, width, height) for v in views]
    r = renderer_for(env)
    t0 = time.perf_counter()
    rgb, depth, shape = r.render(cams, world)
    out = {}
    for i, (v, cam) in enumerate(zip(views, cams)):
        img = rgb[i].copy()
        rays = cam.world_rays()
        _draw_grid(cam, rays, img, depth[i], shape[i] == r.ground_shape)
        _draw_target(env, world, rays, img, depth[i])
        out[v] = img
    r.timings["last_render_s"] = time.perf_counter() - t0
    r.timings["last_render_views"] = len(views)
    return out


def cameras(env, world: int = 0, width: int = 320, height: int = 240,
            framing: Framing | None = None) -> dict[str, Camera]:
    """The cameras `render_views` uses for this state (for projecting world points into the images)."""
    framing = framing or Framing.of(env, world)
    return {v: framing.camera(v, width, height) for v in VIEWS}


def save_views(env, out_dir, world: int = 0, width: int = 320, height: int = 240, prefix: str = "") -> dict[str, Path]:
    """Write `{prefix}side.png` and `{prefix}top.png` of `world` into `out_dir`; returns the paths."""
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for v, img in render_views(env, world, width, height).items():
        p = out / f"{prefix}{v}.png"
        Image.fromarray(img).save(p)
        paths[v] = p
    return paths


def record_rollout(env, policy_fn: Callable, steps: int, out_path, world: int = 0, every: int = 5, view: str = "top",
                   width: int = 320, height: int = 240, obs: dict | None = None, reset: bool = True) -> Path:
    """Step `env` `steps` times with `policy_fn(obs) -> actions (E, n, A)` and write a GIF of `view` ('top', 'side'
    or 'both' side by side) of `world`, one frame every `every` steps (played in real time). The camera is framed
    on the first frame (object, robots, target) and kept fixed. Resets the env first unless `reset=False` (then
    pass the current `obs`). Returns the path. (Pillow merges identical consecutive frames into one longer frame.)"""
    from PIL import Image

    if view not in VIEWS + ("both",):
        raise ValueError(f"view {view!r}: must be 'top', 'side' or 'both'")
    views = VIEWS if view == "both" else (view,)
    if reset or obs is None:
        obs = env.reset()
    every = max(1, int(every))
    base = Framing.of(env, world)
    framing = Framing(base.center, base.radius + 0.5)

    def frame():
        imgs = render_views(env, world, width, height, views=views, framing=framing)
        return np.concatenate([imgs[v] for v in views], axis=1)

    frames = [frame()]
    for k in range(1, int(steps) + 1):
        obs, *_ = env.step(policy_fn(obs))
        if k % every == 0:
            frames.append(frame())
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    pil = [Image.fromarray(f) for f in frames]
    ms = max(20, int(round(1000 * every * env.dt)))
    pil[0].save(out, save_all=True, append_images=pil[1:], duration=ms, loop=0, optimize=False)
    return out


# --------------------------------------------------------------------------------------------------------------
def scripted_push(env):
    """A hand-written team push for the point embodiment: each robot goes to a standoff behind the object (seen from
    the target, robots spread across the face), then pushes it toward the target. Actions (E, n, 3) in [-1, 1]."""
    import torch

    base = env.body_q[env.base_ids]  # (E, n, 7)
    obj = env.body_q[env.object_ids, :2][:, None]  # (E, 1, 2)
    to_tgt = env.target_pos[:, None, :2] - obj
    dist = to_tgt.norm(dim=-1, keepdim=True)
    dir_t = to_tgt / dist.clamp(min=1e-6)
    side = torch.stack([-dir_t[..., 1], dir_t[..., 0]], -1)
    n = env.num_robots
    spread = (torch.arange(n, device=env.device, dtype=torch.float32) - (n - 1) / 2)[None, :, None] * 0.5
    pos = base[..., :2]
    rel = pos - obj - spread * side
    along = -(rel * dir_t).sum(-1, keepdim=True)
    lateral_err = -(rel + along * dir_t)
    behind = along[..., 0] > 0.6
    aligned = behind & (lateral_err.norm(dim=-1) < 0.3)
    approach = obj + spread * side - dir_t * 1.0
    side_pt = obj + side * 1.3 * torch.sign((rel * side).sum(-1, keepdim=True) + 1e-3) - dir_t * 1.0
    v_world = torch.where(aligned[..., None], dir_t * 1.0 + 2.0 * lateral_err,
                          2.0 * (torch.where(behind[..., None], approach, side_pt) - pos))
    q = base[..., 3:7]
    yaw = torch.atan2(2 * (q[..., 3] * q[..., 2] + q[..., 0] * q[..., 1]), 1 - 2 * (q[..., 1] ** 2 + q[..., 2] ** 2))
    c, s = torch.cos(yaw), torch.sin(yaw)
    vx, vy = c * v_world[..., 0] + s * v_world[..., 1], -s * v_world[..., 0] + c * v_world[..., 1]
    des = torch.atan2(dir_t[..., 1], dir_t[..., 0])
    dyaw = torch.atan2(torch.sin(des - yaw), torch.cos(des - yaw))
    a = torch.stack([vx, vy, dyaw * 2.0], -1).clamp(-1, 1)
    return torch.where((dist < 0.15), a * 0.0, a)
