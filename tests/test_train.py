"""`conquer train / eval / export` end to end on the point embodiment (CPU): learning, resume, refusal of changed
configs, held-out evaluation, exports checked numerically, and the padded multi-task batch."""

import json

import pytest
import torch

from conquer_rl.cli import main as cli
from conquer_rl.mappo import MappoConfig
from conquer_rl.train import TrainConfig, evaluate_skill, export_skill, train, wilson_interval

TASK = "1d-cube-flat-point-mini-2s"
"""The plumbing tests' task: 2 s episodes, a quarter of the 8 s evaluation steps (the learning test keeps 8 s)."""
LEARN_TASK = "1d-cube-flat-point-mini"
SMALL = MappoConfig(num_steps_per_env=8, save_interval=1)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "base"
    cfg = TrainConfig(tasks=(TASK,), mode="base", num_envs=8, iterations=2, eval_episodes=4, mappo=SMALL)
    return cfg, out, train(cfg, out)


def test_run_directory_holds_everything(small_run):
    cfg, out, summary = small_run
    for name in ("config.json", "summary.json", "backbone.safetensors", "skill.safetensors"):
        assert (out / name).is_file(), name
    assert list(out.glob("events.out.tfevents.*")), "TensorBoard events"
    assert list(out.glob("model_*.pt")), "rsl-rl checkpoints"
    s = json.loads((out / "summary.json").read_text())
    assert s["iterations"] == 2 and s["env_steps"] == 2 * 8 * 8
    assert s["env_steps_per_s"] > 0 and 0 < s["collect_share"] < 1
    assert s["final_sr"] == s["evaluations"][-1]["sr"] and len(s["backbone_hash"]) == 16
    assert {"card", "wall_s", "sr_curve", "chunks"} <= set(s)


def test_resume_continues_and_changed_config_is_refused(small_run, monkeypatch):
    cfg, out, _ = small_run
    with pytest.raises(FileExistsError, match="--resume"):
        train(cfg, out)
    with pytest.raises(ValueError, match="num_envs was 8, now 4"):
        train(TrainConfig(**{**cfg.__dict__, "num_envs": 4}), out, resume=True)
    more = TrainConfig(**{**cfg.__dict__, "iterations": 3})
    s = train(more, out, resume=True)
    assert s["iterations"] == 3 and s["env_steps"] == 3 * 8 * 8
    assert [e["iteration"] for e in s["evaluations"]] == [2, 3]
    # resuming a finished run returns its summary without building an env (a GPU call would spend a minute on it)
    import conquer_rl.train as train_mod

    monkeypatch.setattr(train_mod, "make_vec_env", lambda *a, **k: pytest.fail("a finished run built its envs"))
    assert train(more, out, resume=True) == s


def test_sigterm_ends_training_after_the_iteration_checkpointed_and_resumable(tmp_path, monkeypatch):
    """SIGTERM during training (the device tool's call limit sends one through `timeout`) ends the run after the
    iteration in flight with exit status 143: that iteration checkpointed and counted, the outputs written, the
    previous handler back, and --resume continues from the next iteration."""
    import os
    import signal

    import conquer_rl.train as train_mod

    original = train_mod.ConquerRunner._log_iteration

    def log_then_signal(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        if kwargs["it"] == 1:
            os.kill(os.getpid(), signal.SIGTERM)
        return result

    monkeypatch.setattr(train_mod.ConquerRunner, "_log_iteration", log_then_signal)
    before = signal.getsignal(signal.SIGTERM)
    cfg = TrainConfig(tasks=(TASK,), mode="base", num_envs=4, iterations=4, eval_episodes=0,
                      mappo=MappoConfig(num_steps_per_env=4, save_interval=100))
    out = tmp_path / "stopped"
    with pytest.raises(SystemExit) as stop:
        train(cfg, out)
    assert stop.value.code == 143 and signal.getsignal(signal.SIGTERM) is before
    s = json.loads((out / "summary.json").read_text())
    assert s["iterations"] == 2 and s["env_steps"] == 2 * 4 * 4
    assert (out / "model_1.pt").is_file() and (out / "skill.safetensors").is_file()
    monkeypatch.undo()
    lines = []
    s = train(cfg, out, resume=True, log=lines.append)
    assert lines[0].startswith("[train] 4 worlds of 1 task(s) built in "), lines  # the call's start-up cost
    assert "resuming" in lines[1] and "(iteration 2)" in lines[1], lines
    assert s["iterations"] == 4 and s["env_steps"] == 4 * 4 * 4


def test_resume_counts_iterations_of_a_checkpoint_newer_than_the_summary(tmp_path, monkeypatch):
    """rsl-rl checkpoints the first iteration of a chunk; a run killed later in that chunk resumes from it, and the
    summary counts that iteration's env steps too (every trained iteration exactly once)."""
    import conquer_rl.train as train_mod

    original = train_mod.ConquerRunner._log_iteration

    def log_then_crash(self, *args, **kwargs):
        if kwargs["it"] == 5:
            raise RuntimeError("killed")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(train_mod.ConquerRunner, "_log_iteration", log_then_crash)
    cfg = TrainConfig(tasks=(TASK,), mode="base", num_envs=4, iterations=8, eval_every=4, eval_episodes=0,
                      mappo=MappoConfig(num_steps_per_env=4, save_interval=2))
    out = tmp_path / "killed"
    with pytest.raises(RuntimeError, match="killed"):
        train(cfg, out)
    assert json.loads((out / "summary.json").read_text())["iterations"] == 4 and (out / "model_4.pt").is_file()
    monkeypatch.undo()
    lines = []
    s = train(cfg, out, resume=True, log=lines.append)
    assert "(iteration 5)" in lines[1], lines  # after the start-up line
    assert s["iterations"] == 8 and s["env_steps"] == 8 * 4 * 4


def test_evaluation_in_a_reused_env_equals_one_in_a_fresh_env(small_run):
    """`EvalEnvs` (a stream's evaluations) reuses one env per task: after another policy's episodes, the same
    evaluation gives exactly what a fresh env gives, facts included."""
    from conquer_rl.train import EvalEnvs, load_policy, run_episodes

    _, out, _ = small_run
    policy = load_policy(str(out / "skill.safetensors"), TASK).merged_net()
    short = "1d-cube-flat-point-mini-1.5s"  # 75 steps: time-outs end every episode
    fresh = run_episodes(policy, short, 6, "cpu", seed=10_000, facts=True)
    envs = EvalEnvs("cpu")
    other = run_episodes(lambda x: torch.ones(x.shape[0], 3), short, 6, "cpu", seed=3, envs=envs)
    reused = run_episodes(policy, short, 6, "cpu", seed=10_000, facts=True, envs=envs)
    assert len(envs._envs) == 1 and reused == fresh and other != fresh
    # host draws are the CPU's draws: on CPU the same evaluation; reused envs draw on the device, so they refuse
    assert run_episodes(policy, short, 6, "cpu", seed=10_000, facts=True, host_draws=True) == fresh
    with pytest.raises(ValueError, match="fresh env"):
        run_episodes(policy, short, 6, "cpu", seed=10_000, envs=envs, host_draws=True)


def test_eval_and_export(small_run, tmp_path, capsys):
    _, out, _ = small_run
    skill = str(out / "skill.safetensors")
    r = evaluate_skill(skill, TASK, episodes=4)
    assert r["episodes"] == 4 and 0.0 <= r["sr"] <= 1.0 and r["ci95"][0] <= r["sr"] <= r["ci95"][1]
    assert cli(["eval", "--skill", skill, "--task", TASK, "--episodes", "4"]) == 0
    assert "95% CI" in capsys.readouterr().out
    assert cli(["eval", "--skill", skill, "--task", TASK, "--episodes", "4", "--host-draws", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["successes"] == r["successes"]
    x = export_skill(skill, "2d-cuboid-flat-point-mini", tmp_path / "export")  # one skill, any team size
    assert x["jit_max_abs_diff"] < 1e-5
    assert x["onnx_max_abs_diff"] is not None and x["onnx_max_abs_diff"] < 1e-4
    assert (tmp_path / "export" / "policy.onnx").is_file() and (tmp_path / "export" / "policy.pt").is_file()


def test_adapter_mode_needs_a_backbone_and_keeps_it_frozen(small_run, tmp_path):
    _, out, _ = small_run
    with pytest.raises(ValueError, match="--backbone"):
        train(TrainConfig(tasks=(TASK,), mode="adapter", num_envs=4, iterations=1), tmp_path / "a")
    cfg = TrainConfig(tasks=("2d-cuboid-flat-point-mini-2s",), mode="adapter", num_envs=4, iterations=1,
                      eval_episodes=2, backbone=str(out / "backbone.safetensors"),
                      init_skill=str(out / "skill.safetensors"), mappo=SMALL)
    s = train(cfg, tmp_path / "adapter")
    assert s["backbone_hash"] == json.loads((out / "summary.json").read_text())["backbone_hash"]
    base = (out / "backbone.safetensors").read_bytes()
    assert (tmp_path / "adapter" / "backbone.safetensors").read_bytes() == base


def test_init_std_reopens_a_transferred_skills_exploration(small_run, tmp_path):
    """`--init-std` replaces the std a transfer inherits (the retrieved skill's) before training starts; without it
    the adapter starts from the skill's own std."""
    from safetensors.torch import load_file

    _, out, _ = small_run
    inherited = load_file(str(out / "skill.safetensors"))["std"]
    assert (inherited - 0.3).abs().min() > 0.2  # the base run's std is far from the one asked for below
    for init_std, want in ((None, inherited), (0.3, torch.full_like(inherited, 0.3))):
        cfg = TrainConfig(tasks=(TASK,), mode="adapter", num_envs=4, iterations=1, eval_episodes=0,
                          backbone=str(out / "backbone.safetensors"), init_skill=str(out / "skill.safetensors"),
                          init_std=init_std, mappo=SMALL)
        run = tmp_path / f"std-{init_std}"
        train(cfg, run)
        std = load_file(str(run / "skill.safetensors"))["std"]  # after one iteration: moved by at most a few 1e-3
        assert torch.allclose(std, want, atol=0.02), (init_std, std, want)
    cli(["train", "--task", TASK, "--mode", "adapter", "--backbone", str(out / "backbone.safetensors"), "--init",
         str(out / "skill.safetensors"), "--init-std", "0.3", "--num-envs", "4", "--iterations", "1",
         "--eval-episodes", "0", "--rollout", "8", "--out", str(tmp_path / "cli")])
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["init_std"] == 0.3


def test_wilson_interval():
    lo, hi = wilson_interval(64, 128)
    assert lo < 0.5 < hi and abs((lo + hi) / 2 - 0.5) < 1e-9
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


def test_multitask_batch_pads_team_sizes():
    import copy

    from conquer_rl.modules.critic import TeamCritic
    from conquer_rl.modules.sag import SAGActor
    from conquer_sim.env import PushEnv
    from conquer_sim.rsl import MultiTaskVecEnv

    envs = [PushEnv(t, num_envs=2) for t in ("1d-cube-flat-point-mini", "3d-cuboid-flat-point-mini")]
    view = MultiTaskVecEnv(envs)
    obs = view.get_observations()
    assert view.num_envs == 2 * 1 + 2 * 3 and obs["policy"].shape[0] == 8
    groups = {"actor": ["policy"], "critic": ["critic"]}
    actor = SAGActor(obs, groups, "actor", 3, embodiment="point", ally_slots=view.layout["ally_slots"],
                     distribution_cfg={"class_name": "GaussianDistribution"}).eval()
    critic = TeamCritic(obs, groups, "critic", 1, embodiment="point", robot_slots=view.layout["robot_slots"])
    a = actor(obs)
    assert a.shape == (8, 3) and critic(obs).shape == (8, 1)
    # the padded 1-robot rows give the same actions as the compact layout of that task alone
    net = copy.deepcopy(actor.mlp)
    net.backbone.ally_slots = -1
    fresh = envs[0].reset()
    view.parts[0]._obs = fresh
    padded = view.get_observations()["policy"][:2]
    assert torch.allclose(net(fresh["policy"].reshape(2, -1)), actor.mlp(padded), atol=1e-5)
    obs2, rew, dones, extras = view.step(a)
    assert rew.shape == (8,) and dones.shape == (8,) and "Metrics/success_rate" in extras["log"]


def test_point_policy_learns_on_cpu(tmp_path):
    """A few minutes of MAPPO on 2 cores must beat the untrained policy's held-out return by a clear margin.
    (CPU settings: 256 worlds x 12-step rollouts, lr 1e-3 and initial std 0.5 instead of the paper's 48 steps /
    3e-4 / 1.0, to fit the test budget: a CPU step costs about the same for 128 or 256 worlds, so the same samples
    in half the steps. Measured gains at 80 iterations: 5.5 and 4.8 (seeds 0 and 1, 165-173 s on 2 cores; 128 x 24
    took 225 s for gains of 3.2-4.8); at 60 iterations seed 1 gained only 2.0, too thin for a 1.5 margin.)"""
    cfg = TrainConfig(tasks=(LEARN_TASK,), mode="base", num_envs=256, iterations=80, eval_episodes=32, eval_initial=True,
                      mappo=MappoConfig(num_steps_per_env=12, learning_rate=1e-3, init_std=0.5, save_interval=1000))
    s = train(cfg, tmp_path / "learn")
    before, after = s["evaluations"][0], s["evaluations"][-1]
    r0 = before["per_task"][LEARN_TASK]["mean_return"]
    r1 = after["per_task"][LEARN_TASK]["mean_return"]
    print(f"held-out return {r0:.2f} -> {r1:.2f}; SR {before['sr']:.3f} -> {after['sr']:.3f}")
    assert r1 > r0 + 1.5, (r0, r1)


def test_compiled_networks_train_and_record_it(tmp_path, monkeypatch):
    """`compile=True` (the CUDA default) runs both networks through torch.compile, forward and backward, and the
    summary says so. The eager backend keeps this fast on 2 cores; it runs Dynamo's capture and AOTAutograd's
    backward split, not code generation (checked numerically on the GPU in the run summaries)."""
    import torch._dynamo

    original = torch.nn.Module.compile
    compiled = []

    def eager_compile(module, *args, **kwargs):
        compiled.append(type(module).__name__)
        return original(module, *args, backend="aot_eager", **kwargs)

    monkeypatch.setattr(torch.nn.Module, "compile", eager_compile)
    torch._dynamo.reset()
    cfg = TrainConfig(tasks=(TASK,), mode="base", num_envs=4, iterations=1, eval_episodes=0, mappo=SMALL)
    s = train(cfg, tmp_path / "compiled", compile=True)
    assert compiled == ["SAGNet", "TeamValueNet"]
    assert s["cards"][-1]["compiled"] is True and s["iterations"] == 1


def test_unusable_compiler_falls_back_to_eager(tmp_path, monkeypatch):
    """A machine whose compiler fails (no Triton, no C compiler) trains eager and the summary says so."""
    import torch._dynamo

    def broken_backend(gm, example_inputs):
        raise RuntimeError("no compiler on this machine")

    original = torch.nn.Module.compile
    monkeypatch.setattr(torch.nn.Module, "compile", lambda m, *a, **k: original(m, backend=broken_backend))
    torch._dynamo.reset()
    cfg = TrainConfig(tasks=(TASK,), mode="base", num_envs=4, iterations=1, eval_episodes=0, mappo=SMALL)
    lines = []
    s = train(cfg, tmp_path / "eager", compile=True, log=lines.append)
    assert s["cards"][-1]["compiled"] is False and s["iterations"] == 1
    assert any("training eager" in line for line in lines)


def test_sync_free_episode_statistics_match_rsl_rl(tmp_path):
    """ConquerRunner's logger hook (no host sync per step) yields the finished episodes' mean return and length."""
    from test_policy import SyntheticVecEnv  # noqa: E402  (tests/ is on sys.path under pytest)

    from conquer_rl.mappo import ConquerRunner, train_cfg

    env = SyntheticVecEnv(2, worlds=2)  # 4 rows
    runner = ConquerRunner(env, train_cfg("go2", env.layout, "base", MappoConfig(num_steps_per_env=4)),
                           str(tmp_path), "cpu")
    runner.logger.init_logging_writer()
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0], [0.5, 0.5, 0.5, 0.5]])
    dones = torch.tensor([[0, 1, 0, 0], [1, 0, 0, 1], [0, 0, 0, 0]])
    for r, d in zip(rewards, dones):
        runner.logger.process_env_step(r, d, {"log": {}})
    # ended: row 1 after 1 step (2.0), row 0 after 2 steps (2.0), row 3 after 2 steps (5.0)
    total, length, count = runner._ended.tolist()
    assert (total, length, count) == (9.0, 5.0, 3.0)
    assert runner.logger.cur_reward_sum.tolist() == [0.5, 1.5, 4.5, 0.5]
    runner._ended.copy_(torch.tensor([9.0, 5.0, 3.0]))
    runner.logger.log = lambda *a, **k: None  # only the buffer update is under test
    runner._log = lambda *a, **k: None
    runner._log_iteration()
    assert list(runner.logger.rewbuffer) == [3.0] and list(runner.logger.lenbuffer) == [5.0 / 3.0]


def _rollout(runner) -> None:
    """One rsl-rl collection into the algorithm's storage (the first half of `OnPolicyRunner.learn`)."""
    obs = runner.env.get_observations()
    runner.alg.train_mode()
    with torch.inference_mode():
        for _ in range(runner.cfg["num_steps_per_env"]):
            obs, rew, dones, extras = runner.env.step(runner.alg.act(obs))
            runner.alg.process_env_step(obs, rew, dones, extras)
        runner.alg.compute_returns(obs)


def test_sync_free_ppo_update_matches_rsl_rl(tmp_path):
    """ConquerPPO (device learning rate, fused Adam, one host read) takes the same steps as rsl-rl's PPO on the
    same rollout, adaptive learning rate included; rsl-rl checkpoints load into it and keep training."""
    import copy

    from test_policy import SyntheticVecEnv  # noqa: E402

    from conquer_rl.mappo import ConquerPPO, ConquerRunner, train_cfg

    runners = {}
    for name in ("rsl", "conquer"):
        cfg = train_cfg("go2", SyntheticVecEnv(2).layout, "base", MappoConfig(num_steps_per_env=8, save_interval=1))
        if name == "rsl":
            cfg["algorithm"]["class_name"] = "PPO"
            del cfg["algorithm"]["cuda_graph"]
        torch.manual_seed(0)
        runners[name] = ConquerRunner(SyntheticVecEnv(2), cfg, str(tmp_path / name), "cpu")
    ref, ours = runners["rsl"].alg, runners["conquer"].alg
    assert isinstance(ours, ConquerPPO) and not isinstance(ref, ConquerPPO)
    assert all(torch.equal(a, b) for a, b in zip(ref.actor.state_dict().values(), ours.actor.state_dict().values()))
    torch.manual_seed(1)
    _rollout(runners["rsl"])
    ours.storage = copy.deepcopy(ref.storage)
    losses = {}
    for name, alg in (("rsl", ref), ("conquer", ours)):
        torch.manual_seed(2)  # same minibatch permutation
        losses[name] = alg.update()
    assert ref.learning_rate != 3e-4, "the adaptive schedule should have moved the learning rate"
    assert ours.learning_rate == pytest.approx(ref.learning_rate, rel=1e-5)
    for k in ("value", "surrogate", "entropy"):
        assert losses["conquer"][k] == pytest.approx(losses["rsl"][k], rel=1e-4, abs=1e-6)
    # key biases have a zero gradient in exact math (softmax is shift-invariant), so Adam turns float noise into
    # steps of up to lr there, which differ between two summation orders: they are left out of the comparison
    key_bias = {"actor": ["mlp.backbone.attn_k.base.bias"], "critic": []}
    for net in ("actor", "critic"):
        a, b = getattr(ref, net).state_dict(), getattr(ours, net).state_dict()
        if net == "critic":  # nn.MultiheadAttention packs [q; k; v] biases
            e = a["mlp.attn.in_proj_bias"].numel() // 3
            for d in (a, b):
                d["mlp.attn.in_proj_bias"] = torch.cat([d["mlp.attn.in_proj_bias"][:e], d["mlp.attn.in_proj_bias"][2 * e:]])
        bad = {k: float((a[k] - b[k]).abs().max()) for k in a
               if k not in key_bias[net] and not torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6)}
        assert not bad, (net, bad)

    # an rsl-rl checkpoint (float lr, non-fused Adam state) resumes under ConquerPPO
    runners["rsl"].save(str(tmp_path / "rsl.pt"))
    runners["conquer"].load(str(tmp_path / "rsl.pt"))
    assert ours.optimizer.param_groups[0]["lr"] is ours._lr and ours.optimizer.param_groups[0]["fused"]
    assert float(ours._lr) == pytest.approx(ref.learning_rate, rel=1e-6)
    before = {k: v.clone() for k, v in ours.actor.state_dict().items()}
    runners["conquer"].learn(1)
    assert any(not torch.equal(before[k], v) for k, v in ours.actor.state_dict().items())


def test_buffer_pins_keep_a_rebound_normaliser_buffer_at_its_address():
    """rsl-rl's normaliser rebinds `_std` on update; a captured CUDA graph reads the old tensor unless pinned."""
    from rsl_rl.modules import EmpiricalNormalization

    from conquer_rl.mappo import BufferPins

    norm = EmpiricalNormalization(3).train()
    std_before = norm._std
    pins = BufferPins([norm])
    norm.update(torch.randn(64, 3) * 5.0)
    assert norm._std is not std_before  # rsl-rl rebinds (why the pins exist)
    rebound = norm._std.clone()
    pins.restore()
    assert norm._std is std_before and torch.equal(norm._std, rebound)


def test_graphed_step_gathers_rsl_rl_minibatches(tmp_path, monkeypatch):
    """The graphed step's static inputs, filled by `gather` for one permutation, hold exactly the minibatches that
    rsl-rl's generator yields for it (the input side of the CUDA graph, checked on the CPU)."""
    from test_policy import SyntheticVecEnv  # noqa: E402

    from conquer_rl.mappo import _ROW_FIELDS, ConquerRunner, GraphedMinibatchStep, _flat_batch, train_cfg

    monkeypatch.setattr(torch.cuda, "Stream", lambda device=None: None)  # the side stream is only used by step()
    cfg = train_cfg("go2", SyntheticVecEnv(2).layout, "base", MappoConfig(num_steps_per_env=8))
    runner = ConquerRunner(SyntheticVecEnv(2), cfg, str(tmp_path), "cpu")
    _rollout(runner)
    alg, st = runner.alg, runner.alg.storage
    rows = st.num_envs * st.num_transitions_per_env // alg.num_mini_batches
    flat = _flat_batch(st)
    graphed = GraphedMinibatchStep(alg, flat, rows, signature=None)
    torch.manual_seed(5)
    expected = list(st.mini_batch_generator(alg.num_mini_batches, 1))
    torch.manual_seed(5)
    indices = torch.randperm(alg.num_mini_batches * rows)
    for i, want in enumerate(expected):
        graphed.gather(flat, indices[i * rows:(i + 1) * rows])
        got = graphed.batch
        assert set(got.observations.keys()) == set(want.observations.keys())
        assert all(torch.equal(got.observations[k], want.observations[k]) for k in want.observations.keys())
        assert all(torch.equal(getattr(got, f), getattr(want, f)) for f in _ROW_FIELDS)
        assert all(torch.equal(a, b) for a, b in zip(got.old_distribution_params, want.old_distribution_params))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
def test_cuda_graph_update_takes_the_eager_update_steps(tmp_path):
    """ConquerPPO with its minibatch step captured as a CUDA graph (warm-up, capture, replays) takes the eager
    loop's steps on the same rollouts, over two updates (the second reads normaliser statistics rebound after the
    capture, through the pins)."""
    import copy

    from test_policy import SyntheticVecEnv  # noqa: E402

    from conquer_rl.mappo import ConquerRunner, train_cfg

    class CudaEnv(SyntheticVecEnv):
        def __init__(self, n):
            super().__init__(n)
            self.device = "cuda"
            self.episode_length_buf = self.episode_length_buf.cuda()

        def get_observations(self):
            return self._obs.to("cuda")

        def step(self, actions):
            self.episode_length_buf = self.episode_length_buf.cpu()
            obs, rew, done, extras = super().step(actions.cpu())
            self.episode_length_buf = self.episode_length_buf.cuda()
            return obs.to("cuda"), rew.cuda(), done.cuda(), {"time_outs": extras["time_outs"].cuda()}

    runners = {}
    for graph in (False, True):
        cfg = train_cfg("go2", CudaEnv(2).layout, "base", MappoConfig(num_steps_per_env=8, cuda_graph=graph))
        torch.manual_seed(0)
        runners[graph] = ConquerRunner(CudaEnv(2), cfg, str(tmp_path / str(graph)), "cuda")
    eager, graphed = runners[False].alg, runners[True].alg
    assert graphed.cuda_graph and not eager.cuda_graph
    for update in range(2):
        torch.manual_seed(10 + update)
        _rollout(runners[False])
        graphed.storage = copy.deepcopy(eager.storage)
        losses = {}
        for name, alg in (("eager", eager), ("graphed", graphed)):
            torch.manual_seed(2)  # same minibatch permutation
            losses[name] = alg.update()
        assert graphed._graphed is not None and graphed._graphed.graph is not None, "the step was not captured"
        for k in ("value", "surrogate", "entropy"):
            assert losses["graphed"][k] == pytest.approx(losses["eager"][k], rel=1e-4, abs=1e-6), (update, k)
        assert graphed.learning_rate == pytest.approx(eager.learning_rate, rel=1e-6)
        for net in ("actor", "critic"):
            a, b = getattr(eager, net).state_dict(), getattr(graphed, net).state_dict()
            bad = {k: float((a[k] - b[k]).abs().max()) for k in a
                   if k != "mlp.backbone.attn_k.base.bias" and not torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-5)}
            assert not bad, (update, net, bad)


def test_resume_accepts_a_config_written_before_a_speed_only_setting(tmp_path):
    """A run's config.json from before `MappoConfig.cuda_graph` existed (the committed GPU runs') resumes, also
    with the graphed step switched off; a PPO setting that changes results is still refused."""
    from conquer_rl.train import TrainConfig, _prepare_out

    cfg = TrainConfig(tasks=("1d-cube-flat",), mode="base", num_envs=8, iterations=4)
    old = cfg.to_json()
    del old["mappo"]["cuda_graph"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    _prepare_out(tmp_path, cfg.to_json(), resume=True)
    cfg.mappo = cfg.mappo.replace(cuda_graph=False)
    _prepare_out(tmp_path, cfg.to_json(), resume=True)
    cfg.mappo = cfg.mappo.replace(clip_param=0.3)
    with pytest.raises(ValueError, match="config differs"):
        _prepare_out(tmp_path, cfg.to_json(), resume=True)


def test_summary_names_every_card_a_resumed_run_used():
    from conquer_rl.train import _finish_summary

    s = {"train_s": 1.0, "env_steps": 10, "collect_s": 0.5, "learn_s": 0.5, "evaluations": [], "iterations": 30,
         "cards": [{"from_iteration": 0, "card": "A"}, {"from_iteration": 10, "card": "B"},
                   {"from_iteration": 20, "card": "B", "compiled": True}]}
    _finish_summary(s, 2.0)
    assert s["card"] == "A (iterations 0-9), B (iterations 10-30)"
    s["cards"] = s["cards"][:1]
    _finish_summary(s, 2.0)
    assert s["card"] == "A"
