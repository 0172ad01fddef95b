"""Observation terms against hand-computed values in a posed state (pure torch, no simulator)."""

import math

import torch

from conquer_sim.embodiment import GO2, POINT
from conquer_sim.mdp import observations as O
from conquer_sim.mdp import rewards as R
from conquer_sim.mdp import terminations as T
from conquer_sim.mdp.math import quat_rotate, yaw_quat


def test_token_dimensions_for_1_to_4_robots():
    assert (GO2.self_dim, GO2.ally_dim, GO2.goal_dim, GO2.action_dim) == (236, 25, 29, 12)
    assert [GO2.obs_dim(n) for n in (1, 2, 3, 4)] == [265, 290, 315, 340]
    assert POINT.action_dim == 3 and POINT.self_dim == 236 - 12 - 12 - 9 and POINT.ally_dim == 16


def _quat_axis_angle(axis, angle):
    a = torch.tensor(axis, dtype=torch.float32)
    a = a / a.norm()
    return torch.cat([a * math.sin(angle / 2), torch.tensor([math.cos(angle / 2)])])


def posed_state(n=2, base_quat=None):
    """World 0: robots at (-1, 0) and (0, 1.5) (heading +x and -y), a 1 x 1 x 0.8 m cube at the origin, target (2, 1)."""
    E = 1
    base_pos = torch.tensor([[[-1.0, 0.0, 0.3], [0.0, 1.5, 0.3]]])[:, :n]
    quats = torch.stack([yaw_quat(torch.tensor(0.0)), yaw_quat(torch.tensor(-math.pi / 2))])[None, :n]
    if base_quat is not None:
        quats = base_quat.expand(E, n, 4).clone()
    hx = hy = 0.5
    normals = torch.tensor([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    offsets = torch.tensor([hy, hx, hy, hx])
    z = torch.zeros(E, n, 3)
    return O.PushState(
        base_pos=base_pos, base_quat=quats, base_lin_vel=torch.tensor([[[0.5, 0.0, 0.0], [0.0, -0.2, 0.0]]])[:, :n],
        base_ang_vel=z.clone(), joint_pos_rel=torch.zeros(E, n, 12), joint_vel=torch.zeros(E, n, 12),
        prev_action=torch.zeros(E, n, 12), object_force=torch.tensor([[[30.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])[:, :n],
        object_pos=torch.tensor([[0.0, 0.0, 0.4]]), object_quat=torch.tensor([[0.0, 0.0, 0.0, 1.0]]),
        object_lin_vel=torch.tensor([[0.1, 0.0, 0.0]]), object_ang_vel=torch.zeros(E, 3),
        target_pos=torch.tensor([[2.0, 1.0, 0.4]]), in_tolerance=torch.tensor([False]), object_mass=torch.tensor([5.0]),
        half_extents=torch.tensor([0.5, 0.5, 0.4]), face_normals=normals, face_offsets=offsets,
        height_scan=torch.zeros(E, n, 187))


def test_projected_gravity_of_a_tilted_base():
    q = _quat_axis_angle((1.0, 0.0, 0.0), math.radians(30))  # rolled 30 deg about x
    st = posed_state(n=1, base_quat=q)
    g = O.self_token(st, GO2)[0, 0, 6:9]
    # gravity (0, 0, -1) seen from a frame rolled by +30 deg: (0, -sin 30, -cos 30)
    assert torch.allclose(g, torch.tensor([0.0, -0.5, -math.cos(math.radians(30))]), atol=1e-5)


def test_self_token_contact_fields():
    st = posed_state(n=1)
    tok = O.self_token(st, GO2)
    # robot 0 pushes the cube with 30 N along +x: the reaction on the robot points to -x in its body frame
    assert math.isclose(float(tok[0, 0, 33]), 30.0 * O.CONTACT_FORCE_SCALE, rel_tol=1e-5)
    assert torch.allclose(tok[0, 0, 34:37], torch.tensor([-1.0, 0.0, 0.0]))
    assert torch.allclose(tok[0, 0, 0:3], torch.tensor([0.5, 0.0, 0.0]))  # body-frame linear velocity


def test_goal_token_object_to_target_and_nearest_face():
    st = posed_state(n=2)
    g = O.goal_token(st)
    # robot 0 (heading +x at (-1, 0)): object at +1 m ahead; object->target (2, 1); planar distance sqrt(5)
    assert torch.allclose(g[0, 0, 0:3], torch.tensor([1.0, 0.0, 0.1]), atol=1e-6)
    assert torch.allclose(g[0, 0, 13:16], torch.tensor([2.0, 1.0, 0.0]), atol=1e-6)
    assert math.isclose(float(g[0, 0, 16]), math.sqrt(5), rel_tol=1e-6)
    # nearest face of robot 0 is the -x face: normal (-1, 0, 0), 0.5 m away
    assert torch.allclose(g[0, 0, 22:25], torch.tensor([-1.0, 0.0, 0.0]), atol=1e-6)
    assert math.isclose(float(g[0, 0, 25]), 0.5, rel_tol=1e-6)
    # robot 1 (heading -y at (0, 1.5)): nearest face +y, normal (0, 1, 0) world = (-1, 0, 0) in its ego frame
    assert torch.allclose(g[0, 1, 22:25], torch.tensor([-1.0, 0.0, 0.0]), atol=1e-6)
    assert math.isclose(float(g[0, 1, 25]), 1.0, rel_tol=1e-6)
    # object-to-target vector in robot 1's frame: world (2, 1) rotated by +90 deg -> (-1, 2)
    assert torch.allclose(g[0, 1, 13:16], torch.tensor([-1.0, 2.0, 0.0]), atol=1e-5)
    assert float(g[0, 0, 18]) == 5.0 and torch.allclose(g[0, 0, 19:22], torch.tensor([0.5, 0.5, 0.4]))


def test_ally_token_relative_pose():
    st = posed_state(n=2)
    a = O.ally_tokens(st, GO2)
    assert a.shape == (1, 2, 1, 25)
    assert torch.allclose(a[0, 0, 0, 0:3], torch.tensor([1.0, 1.5, 0.0]), atol=1e-6)  # ally 1 seen from robot 0
    # ally 0 seen from robot 1 (heading -y): world offset (-1, -1.5) -> ego (1.5, -1)
    assert torch.allclose(a[0, 1, 0, 0:3], torch.tensor([1.5, -1.0, 0.0]), atol=1e-5)
    # ally's nearest face normal in the ego frame: robot 1's face is +y (world) -> seen by robot 0 as (0, 1, 0)
    assert torch.allclose(a[0, 0, 0, 10:13], torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)


def test_hold_counter_and_success_rule():
    c = torch.zeros(1, dtype=torch.long)
    fired = []
    for k in range(60):
        c = T.update_hold_counter(c, torch.tensor([True]))
        fired.append(bool(T.success(c, 50)))
    assert fired.index(True) == 49 and not any(fired[:49])
    c = T.update_hold_counter(c, torch.tensor([False]))
    assert int(c) == 0


def _reward_inputs(st, progress=0.0, success=False, fall=False, remaining=900):
    E, n = st.base_pos.shape[:2]
    return R.RewardInputs(
        state=st, action=torch.zeros(E, n, 12), last_action=torch.zeros(E, n, 12), joint_acc=torch.zeros(E, n, 12),
        joint_torque=torch.zeros(E, n, 12), base_height=torch.full((E, n), 0.28),
        feet_first_contact=torch.zeros(E, n, 4, dtype=torch.bool), feet_air_time=torch.zeros(E, n, 4),
        progress=torch.tensor([progress]), success_event=torch.tensor([success]), fall_event=torch.tensor([fall]),
        progress_enabled=torch.tensor([True]), remaining_steps=torch.tensor([remaining]), coverage_radius=1.2, dt=0.02)


def test_reward_signs_and_event_compensation():
    cfg = R.RewardConfig()
    st = posed_state(n=2)
    closer = R.weighted(R.compute_terms(_reward_inputs(st, progress=0.5), cfg), cfg, 0.02)
    away = R.weighted(R.compute_terms(_reward_inputs(st, progress=-0.5), cfg), cfg, 0.02)
    assert (closer["box_to_target_progress"] > 0).all() and (away["box_to_target_progress"] < 0).all()
    assert torch.allclose(closer["box_to_target_progress"], torch.tensor(20.0 * 0.5 * 0.02))  # 20 per metre
    ev = R.weighted(R.compute_terms(_reward_inputs(st, success=True), cfg), cfg, 0.02)
    assert torch.allclose(ev["maintain_box"], torch.tensor(20.0)) and torch.allclose(ev["task_success"], torch.tensor(10.0))
    assert (ev["alive"] < 0).all()
    # robot 0 moves along +x at 0.5 m/s outside the coverage radius... it is at 1.0 m < 1.2: inside -> activity
    assert float(ev["adaptive_activity"][0, 0]) > 0 and float(ev["adaptive_heading"][0, 0]) == 0


def test_falling_early_never_pays_better_than_staying_up():
    """Falling at step t pays the fall event (which includes the remaining alive cost); staying up pays at best the
    standing reward (alive cost + capped height term; penalties only lower it) for the remaining steps."""
    cfg = R.RewardConfig()
    st = posed_state(n=1)
    dt, T_steps = 0.02, 1000
    stand = R.weighted(R.compute_terms(_reward_inputs(st), cfg), cfg, dt)
    best_stand_step = float(stand["alive"] + cfg.weights["encourage_robot_height"] * dt * cfg.height_cap
                            + cfg.weights["adaptive_activity"] * dt * cfg.speed_clip
                            + cfg.weights["lin_vel_heading_alignment"] * dt)
    for t in (1, 10, 500, 999):
        remaining = T_steps - t
        fall = R.weighted(R.compute_terms(_reward_inputs(st, fall=True, remaining=remaining), cfg), cfg, dt)
        fall_total = float(fall["robot_falling"][0, 0])
        stay_total = remaining * min(best_stand_step, 0.0) if best_stand_step < 0 else 0.0
        # staying up without progress: at worst the alive cost per remaining step; falling is worse than that
        assert fall_total < remaining * float(stand["alive"][0, 0]) - 9.9, (t, fall_total)
        assert fall_total < stay_total
