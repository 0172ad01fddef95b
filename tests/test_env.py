"""PushEnv on CPU: shapes, success after exactly 50 steps, a scripted point robot pushing to the goal, per-world
reset, bad input, NaN isolation and the rsl-rl adapter."""

import math

import pytest
import torch

from conquer_sim.env import PushEnv
from conquer_sim.mdp import rewards as rew
from conquer_sim.mdp.events import EventConfig
from conquer_sim.rsl import RslPushEnv

RANDOM_EVENTS = EventConfig(friction_range=(0.6, 1.2), base_mass_offset_range=(-1.0, 2.0),
                            object_mass_scale_range=(0.8, 1.3))
"""Startup and reset events that redraw friction and masses (the same-steps tests compare envs through them)."""


@pytest.fixture(scope="module")
def point_env():
    env = PushEnv("1d-cube-flat-point", num_envs=2, device="cpu", seed=1)
    yield env


@pytest.fixture(scope="module")
def go2_team_env():
    return PushEnv("2d-cuboid-flat", num_envs=2, device="cpu", seed=2)


def test_go2_team_observation_shapes(go2_team_env):
    env = go2_team_env
    obs, r, te, tr, info = env.step(env.zero_actions())
    assert obs["policy"].shape == (2, 2, 290) and obs["self"].shape == (2, 2, 236)
    assert obs["ally"].shape == (2, 2, 1, 25) and obs["goal"].shape == (2, 2, 29)
    assert r.shape == (2, 2) and te.shape == (2,) and tr.shape == (2,)
    assert set(k.split("/")[1] for k in info["log"] if k.startswith("Episode_Reward/")) >= {"alive", "robot_falling"}
    # flat vector = [self, ally, goal]
    assert torch.equal(obs["policy"][..., :236], obs["self"]) and torch.equal(obs["policy"][..., -29:], obs["goal"])


def test_bad_actions_raise(go2_team_env):
    env = go2_team_env
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(2, 2, 3))
    with pytest.raises(TypeError, match="floating"):
        env.step(torch.zeros(2, 2, 12, dtype=torch.long))
    with pytest.raises(TypeError):
        env.step([[0.0] * 12] * 4)
    with pytest.raises(ValueError, match="meta"):
        env.step(torch.zeros(2, 2, 12, device="meta"))
    bad = env.zero_actions()
    bad[0, 1, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)
    env.check_actions = "deferred"  # training's mode: counted on the device, raised once per iteration
    try:
        before = int(env.bad_action_steps)
        obs, *_ = env.step(bad)
        assert torch.isfinite(obs["policy"]).all() and int(env.bad_action_steps) == before + 1
        with pytest.raises(ValueError, match="NaN or inf"):
            env.raise_on_bad_actions()
    finally:
        env.check_actions = True
        env.bad_action_steps.zero_()


def test_success_fires_after_exactly_50_steps_and_resets_on_leaving(point_env):
    env = point_env
    env.reset()
    obj = env.body_q[env.object_ids, :3]
    env.target_pos.copy_(obj)  # the object already sits on its target, nobody moves
    env.prev_distance.zero_()
    for k in range(49):
        _, _, te, _, info = env.step(env.zero_actions())
        assert not te.any(), k
    assert (env.hold_counter == 49).all()
    _, r, te, _, info = env.step(env.zero_actions())
    assert te.all() and info["episode_success"].all()
    # the success step pays maintain_box + task_success (+20 + 10) to every robot
    assert (r > 29.0).all()
    assert float(info["log"]["Metrics/success_rate"]) == 1.0
    # after the auto-reset the counter restarts; an object off target keeps it at 0
    assert (env.hold_counter == 0).all()
    env.target_pos[:, 0] += 5.0
    env.step(env.zero_actions())
    assert (env.hold_counter == 0).all()


def _scripted_push(env):
    """Go behind the object (seen from the target), then push it toward the target."""
    base = env.body_q[env.base_ids]  # (E, n, 7)
    obj = env.body_q[env.object_ids, :2]
    to_tgt = env.target_pos[:, :2] - obj
    dir_t = to_tgt / to_tgt.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    standoff = 1.0
    approach = obj - dir_t * standoff  # (E, 2)
    pos = base[:, 0, :2]
    rel = pos - obj
    along = -(rel * dir_t).sum(-1, keepdim=True)  # distance behind the object's centre
    lateral_err = -(rel + along * dir_t)  # back onto the push line through the centre
    behind = along[:, 0] > 0.6
    aligned = behind & (lateral_err.norm(dim=-1) < 0.3)
    # detour around the object when not behind it: aim for a point beside and behind it first
    side = torch.stack([-dir_t[:, 1], dir_t[:, 0]], -1)
    side_pt = obj + side * 1.3 * torch.sign((rel * side).sum(-1, keepdim=True) + 1e-3) - dir_t * 1.0
    v_world = torch.where(aligned[:, None], dir_t * 1.0 + 2.0 * lateral_err,
                          2.0 * (torch.where(behind[:, None], approach, side_pt) - pos))
    yaw = torch.atan2(2 * (base[:, 0, 6] * base[:, 0, 5] + base[:, 0, 3] * base[:, 0, 4]),
                      1 - 2 * (base[:, 0, 4] ** 2 + base[:, 0, 5] ** 2))
    c, s = torch.cos(yaw), torch.sin(yaw)
    vx, vy = c * v_world[:, 0] + s * v_world[:, 1], -s * v_world[:, 0] + c * v_world[:, 1]
    des_yaw = torch.atan2(dir_t[:, 1], dir_t[:, 0])
    dyaw = torch.atan2(torch.sin(des_yaw - yaw), torch.cos(des_yaw - yaw))
    a = torch.stack([vx, vy, dyaw * 2.0], -1).clamp(-1, 1)
    near = to_tgt.norm(dim=-1) < 0.15  # close enough: stop pushing and let the hold counter run
    a = torch.where(near[:, None], a * 0.0, a)
    return a[:, None, :]


def test_scripted_point_robot_pushes_object_to_goal(point_env):
    env = point_env
    env.reset()
    succeeded = torch.zeros(env.num_envs, dtype=torch.bool)
    progress = torch.zeros(env.num_envs)
    for _ in range(env.max_episode_steps):
        _, _, _, _, info = env.step(_scripted_push(env))
        progress += info["reward_terms"]["box_to_target_progress"]
        succeeded |= info["episode_success"]
        if succeeded.all():
            break
    assert succeeded.all(), "the scripted pusher should finish inside one episode"
    assert (progress > 0).all()  # progress pays while the object approaches its target


def test_reset_of_one_world_leaves_the_others_untouched(point_env):
    env = point_env
    env.reset()
    for _ in range(5):
        env.step(_scripted_push(env))
    bodies_per_world = env.scene.bodies_per_world
    before = env.body_q.clone().view(env.num_envs, bodies_per_world, 7)
    steps_before = env.episode_step.clone()
    env._reset_worlds(torch.tensor([True, False]))
    after = env.body_q.view(env.num_envs, bodies_per_world, 7)
    assert torch.equal(after[1], before[1]) and int(env.episode_step[1]) == int(steps_before[1])
    assert not torch.equal(after[0], before[0]) and int(env.episode_step[0]) == 0


def test_nan_in_one_world_resets_only_that_world(point_env):
    env = point_env
    env.reset()
    env.step(env.zero_actions())
    n0 = int(env.nan_resets)
    env.joint_qd[env.scene.robot_dof_start[0, 0]] = float("nan")
    obs, r, te, tr, info = env.step(env.zero_actions())
    assert int(info["nan_resets"]) == n0 + 1
    assert te[0] and not te[1]
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(r).all()
    assert int(env.episode_step[1]) == 2 and int(env.episode_step[0]) == 0


def test_step_after_close_raises():
    env = PushEnv("1d-cube-flat-point", num_envs=1, device="cpu")
    env.close()
    with pytest.raises(RuntimeError, match="close"):
        env.step(env.zero_actions())


def test_rsl_adapter_flattens_agents(go2_team_env):
    vec = RslPushEnv(go2_team_env)
    assert vec.num_envs == 4 and vec.num_actions == 12
    td = vec.get_observations()
    assert td["policy"].shape == (4, 290) and td["critic"].shape[0] == 4
    # agent one-hot at the end of the critic row
    assert torch.equal(td["critic"][:, -2:], torch.eye(2).repeat(2, 1))
    td, rew, dones, extras = vec.step(torch.zeros(4, 12))
    assert rew.shape == (4,) and dones.shape == (4,) and extras["time_outs"].shape == (4,)
    assert "Metrics/success_rate" in extras["log"]
    assert math.isfinite(float(rew.sum()))


def test_first_observation_of_an_episode_carries_no_stale_contact(point_env):
    """Found in stop 2: after a reset the contact buffers still held the last episode's robot-object contact."""
    env = point_env
    env.reset()
    touched = torch.zeros(env.num_envs, dtype=torch.bool)
    for _ in range(150):
        obs, *_ = env.step(_scripted_push(env))
        touched |= obs["self"][:, 0, 9] > 0  # contact_force_norm of the self token
    assert touched.any(), "the scripted pusher should touch the object"
    obs = env.reset()
    assert (obs["self"][:, 0, 9:13] == 0).all()  # force norm and contact normal
    obs, *_ = env.step(_scripted_push(env))  # the next physics step measures contacts again
    assert torch.isfinite(obs["self"]).all()


def _step_alike(env_a, env_b, steps: int, g: torch.Generator):
    """Step two envs with the same random actions; at every step their observations, rewards, terminations, logged
    reward terms and body states must be equal bit for bit."""
    for k in range(steps):
        a = torch.rand(env_a.num_envs, env_a.num_robots, env_a.action_dim, generator=g) * 2 - 1
        (o0, r0, te0, tr0, i0), (o1, r1, te1, tr1, i1) = env_a.step(a), env_b.step(a)
        for key in o0:
            assert torch.equal(o0[key], o1[key]), (k, key)
        assert torch.equal(r0, r1) and torch.equal(te0, te1) and torch.equal(tr0, tr1), k
        for key in i0["log"]:
            assert torch.equal(i0["log"][key], i1["log"][key]), (k, key)
        assert torch.equal(env_a.body_q, env_b.body_q), k


@pytest.mark.parametrize("task", ["2d-cuboid-flat-point-mini", "1d-cube-rough-point-mini", "2d-cuboid-flat"])
def test_compiled_step_matches_eager(task):
    """`torch.compile` of the work around the physics (the CUDA default) captures each unit whole, with no graph break,
    and changes nothing over steps with resets. The eager backend runs Dynamo's capture without code generation
    (fast on 2 cores); the generated kernels are compared on the GPU by `benchmarks/env_throughput.py`."""
    import torch._dynamo

    torch._dynamo.reset()
    envs = [PushEnv(task, num_envs=3, seed=3, compile=False) for _ in range(2)]
    for e in envs:
        e.max_episode_steps = 4  # time-outs, so resets happen between the compared steps
    twin = envs[1]
    twin._evaluate_step = torch.compile(twin._evaluate, backend="eager", fullgraph=True)
    twin._observe_all = torch.compile(twin._observe, backend="eager", fullgraph=True)
    twin._start_episodes = torch.compile(twin._new_episodes, backend="eager", fullgraph=True)
    twin._record_episode_ends = torch.compile(twin._episode_bookkeeping, backend="eager", fullgraph=True)
    _step_alike(envs[0], twin, 9, torch.Generator().manual_seed(0))
    assert int(envs[0].episodes_done) == int(twin.episodes_done) >= 6
    assert set(envs[0].term_names) == set(rew.WEIGHTS)


@pytest.mark.parametrize("task", ["2d-cuboid-flat-point-mini", "2d-cuboid-flat"])
def test_reseeded_env_replays_a_fresh_env(task):
    """`reseed(s)` after other episodes restarts an env exactly as one built with seed s (evaluation envs are
    reused this way, `conquer_rl.train.EvalEnvs`), startup and reset events included: every model change they make
    is absolute, so redrawing them does not accumulate."""
    fresh, reused = (PushEnv(task, num_envs=3, seed=s, events=RANDOM_EVENTS, compile=False) for s in (5, 6))
    for e in (fresh, reused):
        e.max_episode_steps = 6  # resets (and mass redraws) inside the compared steps
    g = torch.Generator().manual_seed(1)
    for _ in range(8):  # the reused env has run episodes of its own
        reused.step(torch.rand(3, reused.num_robots, reused.action_dim, generator=g) * 2 - 1)
    obs_r = reused.reseed(5)
    obs_f = fresh._observe_all()
    for key in obs_f:
        assert torch.equal(obs_f[key], obs_r[key]), key
    _step_alike(fresh, reused, 10, g)
    assert torch.equal(fresh.object_mass, reused.object_mass)
    model_f, model_r = fresh.sim.model, reused.sim.model
    for name in ("body_mass", "body_inertia", "shape_material_mu"):
        assert torch.equal(fresh.sim.view(getattr(model_f, name)), reused.sim.view(getattr(model_r, name))), name


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a GPU"))])
def test_host_draws_give_the_cpu_episodes_of_a_seed(device):
    """`host_draws`: an env on `device` starts from the episodes (robot and object poses, target, redrawn masses)
    that a CPU env draws from the same seed. Torch's CUDA generator draws other numbers from a seed than its CPU
    one, so without it a CPU and a CUDA evaluation with one seed run different episodes."""
    cpu = PushEnv("2d-cuboid-flat-point-mini", num_envs=5, seed=7, events=RANDOM_EVENTS, compile=False)
    env = PushEnv("2d-cuboid-flat-point-mini", num_envs=5, device=device, seed=7, events=RANDOM_EVENTS,
                  compile=False, host_draws=True)
    assert env.generator.device.type == "cpu"
    for name in ("target_pos", "body_q", "object_mass"):
        a, b = getattr(cpu, name), getattr(env, name).cpu()
        assert torch.allclose(a, b, atol=1e-5), name
    assert not torch.equal(cpu.target_pos, PushEnv("2d-cuboid-flat-point-mini", num_envs=5, seed=8,
                                                   compile=False).target_pos)  # the draws do depend on the seed


@pytest.mark.parametrize("task", ["3d-tri-rough-point-mini", "2d-cuboid-flat"])
def test_cpu_graph_steps_as_eager(task):
    """On CPU each control step is replayed from Warp's CPU capture (`Simulator.step`), as on CUDA from a CUDA
    graph: the first step (warm-up and capture) is exactly one step, and over resets and reset events the replays
    give eager stepping's observations, rewards and states bit for bit."""
    eager, graphed = (PushEnv(task, num_envs=3, seed=4, events=RANDOM_EVENTS, use_graph=g, compile=False)
                      for g in (False, True))
    for e in (eager, graphed):
        e.max_episode_steps = 5  # resets (and their events) between the compared steps
    _step_alike(eager, graphed, 12, torch.Generator().manual_seed(2))
    assert eager.sim.graph is None and graphed.sim.graph is not None
    assert int(eager.episodes_done) == int(graphed.episodes_done) >= 6


def test_compiled_rough_env_stays_compiled_under_inference_mode():
    """rsl-rl collects under `torch.inference_mode`; the rough terrain's height grid must not make Dynamo guard on
    a numpy-backed tensor there (that guard failed, and the compiled units fell back to eager with a warning, which
    cost the CUDA stream its compiled rough-terrain stages at stop 41). Compiled and eager steps also agree."""
    import warnings

    compiled, eager = (PushEnv("1d-cube-rough-point-mini", num_envs=4, seed=0, compile=c) for c in (True, False))
    a = compiled.zero_actions()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        outs = [env.step(a) for env in (compiled, eager)]
        with torch.inference_mode():
            for _ in range(3):
                outs = [env.step(a) for env in (compiled, eager)]
    assert not [w for w in caught if "torch.compile" in str(w.message)]
    (obs_c, r_c, *_), (obs_e, r_e, *_) = outs
    assert torch.allclose(obs_c["policy"], obs_e["policy"], atol=1e-5) and torch.allclose(r_c, r_e, atol=1e-5)
