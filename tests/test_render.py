"""Rendering: Newton's ray-traced views show the simulated state (object yellow where the object is, robots, target)."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conquer_sim import render
from conquer_sim.env import PushEnv


@pytest.fixture(scope="module")
def point_env():
    return PushEnv("1d-cube-flat-point", num_envs=2, device="cpu", seed=0)


@pytest.fixture(scope="module")
def go2_env():
    return PushEnv("1d-cube-flat", num_envs=2, device="cpu", seed=0)


def _mask(img, rgb, tol=60):
    """Pixels whose hue matches `rgb` (0..1) within a shading factor: direction close and channels ordered alike."""
    x = img.astype(np.float32)
    c = np.asarray(rgb, dtype=np.float32) * 255
    norm = np.linalg.norm(x, axis=-1) + 1e-6
    cn = np.linalg.norm(c)
    cos = (x @ c) / (norm * cn)
    return (cos > 0.985) & (norm > 0.35 * cn) & (np.abs(x - c * norm[..., None] / cn).max(-1) < tol)


def _yellow(img):
    return _mask(img, render.OBJECT_COLOR)


def _object_radius_px(env, cam, obj_xyz):
    """Projected radius (px) of the object's circumscribed sphere seen from `cam` (an upper bound on its extent)."""
    r = float(np.linalg.norm(env.spec.object.half_extents))
    centre = cam.project(obj_xyz)
    edge = cam.project(obj_xyz + np.array([r, 0.0, 0.0]))
    return float(np.hypot(*(edge[:2] - centre[:2]))) * 1.15 + 2


@pytest.mark.parametrize("world", [0, 1])
def test_yellow_is_at_the_objects_projection_in_the_top_view(point_env, world):
    env = point_env
    env.reset()
    cams = render.cameras(env, world)
    imgs = render.render_views(env, world)
    obj = env.body_q[env.object_ids[world], :3].numpy().astype(np.float64)
    for view in ("top", "side"):
        y = _yellow(imgs[view])
        assert y.sum() > 100, f"{view}: the yellow object should cover many pixels"
        rows, cols = np.nonzero(y)
        u, v, depth = cams[view].project(obj)
        assert depth > 0
        radius = _object_radius_px(env, cams[view], obj)
        dist = np.hypot(cols + 0.5 - u, rows + 0.5 - v)
        assert dist.max() <= radius, f"{view}: yellow {dist.max():.1f} px from the object's projection (> {radius:.1f})"
        if view == "top":  # straight down: the top face is centred on the projection of the centre's column
            top = cams[view].project(obj + np.array([0.0, 0.0, env.spec.object.size[2] / 2]))
            assert np.hypot(cols.mean() + 0.5 - top[0], rows.mean() + 0.5 - top[1]) < 6
    # robots in their colour at their projections, the target's red marker at the target's
    top = imgs["top"]
    base = env.body_q[env.base_ids[world, 0], :3].numpy().astype(np.float64)
    u, v, _ = cams["top"].project(base)
    rows, cols = np.nonzero(_mask(top, render.ROBOT_COLORS[0]))
    assert len(rows) > 20 and np.hypot(cols.mean() + 0.5 - u, rows.mean() + 0.5 - v) < 15
    tgt = env.target_pos[world].numpy().astype(np.float64)
    u, v, _ = cams["top"].project(tgt * np.array([1.0, 1.0, 0.0]))
    rows, cols = np.nonzero(_mask(top, render.TARGET_COLOR) | _mask(top, render.TARGET_RING_COLOR))
    assert len(rows) > 20 and np.hypot(cols.mean() + 0.5 - u, rows.mean() + 0.5 - v) < 4


def test_top_view_follows_the_object_when_it_moves(point_env):
    env = point_env
    env.reset()
    framing = render.Framing.of(env, 0, margin=2.0)  # fixed camera for both renders
    cam = framing.camera("top", 320, 240)
    before = render.render_views(env, 0, views=("top",), framing=framing)["top"]
    oid = int(env.object_ids[0])
    old = env.body_q[oid].clone()
    env.body_q[oid, 0] += 0.9  # teleport the object 0.9 m along +x and 0.4 m along -y
    env.body_q[oid, 1] -= 0.4
    try:
        after = render.render_views(env, 0, views=("top",), framing=framing)["top"]
    finally:
        env.body_q[oid] = old
    assert (before != after).any(axis=-1).sum() > 500
    c0 = np.argwhere(_yellow(before)).mean(0)
    c1 = np.argwhere(_yellow(after)).mean(0)
    p0 = cam.project(old[:3].numpy().astype(np.float64))
    p1 = cam.project(old[:3].numpy().astype(np.float64) + np.array([0.9, -0.4, 0.0]))
    moved, expected = c1 - c0, np.array([p1[1] - p0[1], p1[0] - p0[0]])  # (row, col)
    assert np.linalg.norm(expected) > 20  # the motion is well resolved
    assert np.linalg.norm(moved - expected) < 4, (moved, expected)
    assert expected[1] > 0 and expected[0] > 0  # +x is right and -y is down in the top view
    # the other world's render is untouched by world 0's object
    env.body_q[oid, 0] += 0.9
    try:
        w1 = render.render_views(env, 1, views=("top",))["top"]
    finally:
        env.body_q[oid] = old
    assert np.array_equal(w1, render.render_views(env, 1, views=("top",))["top"])


@pytest.mark.parametrize("env_name", ["point_env", "go2_env"])
def test_views_are_non_trivial(request, env_name):
    env = request.getfixturevalue(env_name)
    env.reset()
    imgs = render.render_views(env, 0)
    assert set(imgs) == {"side", "top"}
    for view, img in imgs.items():
        assert img.shape == (240, 320, 3) and img.dtype == np.uint8
        colours = np.unique(img.reshape(-1, 3) // 16, axis=0)
        assert len(colours) >= 8, f"{view}: only {len(colours)} colour bins"
        assert img.reshape(-1, 3).std(0).min() > 10
        for name, rgb in [("object", render.OBJECT_COLOR), ("robot", render.ROBOT_COLORS[0]),
                          ("target", render.TARGET_COLOR)]:
            assert _mask(img, rgb).sum() >= (3 if name == "target" and view == "side" else 10), f"{view}: no {name}"
        grey = (np.ptp(img.astype(int), axis=-1) < 12) & (img.mean(-1) > 60)
        assert grey.mean() > 0.3, f"{view}: the grey ground should fill much of the image"
        assert len(np.unique(img[grey].mean(-1).astype(int))) > 5, f"{view}: the ground should be shaded"
    small = render.render_views(env, 1, width=160, height=100)
    assert small["top"].shape == (100, 160, 3) and small["side"].shape == (100, 160, 3)


def test_png_and_gif_are_written_and_readable(point_env, tmp_path):
    env = point_env
    paths = render.save_views(env, tmp_path / "views", world=1)
    for view in ("side", "top"):
        with Image.open(paths[view]) as im:
            assert im.format == "PNG" and im.size == (320, 240)
            assert np.array_equal(np.asarray(im.convert("RGB")), render.render_views(env, 1)[view])
    gif = render.record_rollout(env, lambda obs: render.scripted_push(env), steps=30, out_path=tmp_path / "r.gif",
                                world=0, every=10, view="top", width=160, height=120)
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.n_frames == 4 and im.size == (160, 120)
        frames = []
        for k in range(im.n_frames):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB")))
    assert not np.array_equal(frames[0], frames[-1])  # the robot (and then the object) moved
    both = render.record_rollout(env, lambda obs: env.zero_actions(), steps=5, out_path=tmp_path / "b.gif",
                                 every=5, view="both", width=80, height=60)
    with Image.open(both) as im:  # side | top; Pillow merges identical consecutive frames (a robot at rest)
        assert im.format == "GIF" and im.size == (160, 60) and im.n_frames in (1, 2)


def test_scripted_push_moves_the_object(point_env):
    env = point_env
    env.reset()
    start = env.body_q[env.object_ids, :2].clone()
    for _ in range(150):
        env.step(render.scripted_push(env))
    moved = (env.body_q[env.object_ids, :2] - start).norm(dim=-1)
    assert (moved > 0.3).all(), moved


def test_render_cli(tmp_path):
    from conquer_rl import render_cli

    # a fresh process, as a user runs it: stdout is the JSON result alone (Warp's banner and module lines quiet)
    out = subprocess.run([sys.executable, "-m", "conquer_rl.cli", "render", "--task", "1d-cube-flat-point", "--out",
                          str(tmp_path), "--steps", "10", "--gif", "--policy", "push", "--width", "96", "--height",
                          "72", "--view", "top"], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).parent.parent)
    result = json.loads(out.stdout)
    for name in ("side", "top", "gif"):
        with Image.open(result[name]) as im:
            assert im.size == (96, 72)
    parser = argparse.ArgumentParser()
    render_cli.register(parser.add_subparsers(dest="cmd"))
    with pytest.raises(SystemExit):
        parser.parse_args(["render"])  # --task is required


def test_render_rejects_bad_arguments(point_env):
    with pytest.raises(ValueError):
        render.render_views(point_env, world=5)
    with pytest.raises(ValueError):
        render.render_views(point_env, views=("front",))
    with pytest.raises(ValueError):
        render.record_rollout(point_env, lambda o: point_env.zero_actions(), 1, "x.gif", view="front")
