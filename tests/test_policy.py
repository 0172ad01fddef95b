"""SAG policy, LoRA skills, artifacts and the MAPPO wiring, on synthetic observations (no simulator)."""

import copy

import pytest
import torch
from tensordict import TensorDict

from conquer_rl.mappo import ConquerRunner, MappoConfig, train_cfg
from conquer_rl.modules.lora import LoRALinear, merge_lora
from conquer_rl.modules.sag import SAGActor, lora_layers, parameter_counts
from conquer_rl.skills import (ArtifactError, backbone_hash, load_backbone, load_skill, save_backbone, save_skill)
from conquer_sim.embodiment import GO2, POINT, team_dim

GROUPS = {"actor": ["policy"], "critic": ["critic"]}
GAUSS = {"class_name": "GaussianDistribution", "std_type": "scalar"}


def compact_obs(n, B=6, emb=GO2, seed=0):
    g = torch.Generator().manual_seed(seed)
    policy = torch.randn(B, emb.obs_dim(n), generator=g)
    one_hot = torch.eye(n)[torch.arange(B) % n]
    critic = torch.cat([torch.randn(B, team_dim(emb, n), generator=g), one_hot], -1)
    return TensorDict({"policy": policy, "critic": critic}, batch_size=[B])


def padded_policy(x, n, slots, emb=GO2):
    """Compact (B, D) rows -> the padded layout with `slots` ally slots and a mask."""
    S, A, G = emb.self_dim, emb.ally_dim, emb.goal_dim
    B = x.shape[0]
    allies = x[:, S:S + (n - 1) * A]
    pad = torch.randn(B, (slots - (n - 1)) * A) * 100  # garbage in the empty slots must not matter
    mask = torch.cat([torch.ones(B, n - 1), torch.zeros(B, slots - (n - 1))], -1)
    return torch.cat([x[:, :S], allies, pad, x[:, S + (n - 1) * A:], mask], -1)


def actor_for(obs, mode="adapter", ally_slots=-1, emb="go2", action_dim=12):
    torch.manual_seed(0)
    a = SAGActor(obs, GROUPS, "actor", action_dim, embodiment=emb, ally_slots=ally_slots, mode=mode,
                 distribution_cfg=GAUSS)
    with torch.no_grad():  # non-trivial head and LoRA B so that tests see every path
        for layer in lora_layers(a.mlp).values():
            layer.lora_B.normal_(0, 0.1)
        a.mlp.head.weight.normal_(0, 0.3)
    return a


def test_parameter_counts_match_the_documented_layout():
    c = parameter_counts("go2")
    assert c["trainable_per_skill"] == 9336  # paper: 9,379 (see README for the layout)
    assert c["total"] == 118904 and c["lora"] == 8544 and c["head"] == 780 and c["std"] == 12
    assert parameter_counts("point")["head"] == 64 * 3 + 3


def test_one_backbone_runs_every_team_size_and_padding_never_changes_the_math():
    base = actor_for(compact_obs(3)).eval()  # eval: no LoRA dropout
    for n in (1, 2, 3):
        obs = compact_obs(n, seed=n)
        compact = copy.deepcopy(base.mlp)
        compact.backbone.ally_slots = -1
        out = compact(obs["policy"])
        assert out.shape == (6, 12) and torch.isfinite(out).all()
        padded = copy.deepcopy(base.mlp)
        padded.backbone.ally_slots = 3
        assert torch.allclose(padded(padded_policy(obs["policy"], n, 3)), out, atol=1e-5)
    # allies matter when present: changing an ally token changes the 3-robot action
    x = compact_obs(3)["policy"]
    y = x.clone()
    y[:, GO2.self_dim:GO2.self_dim + 3] += 1.0
    assert not torch.allclose(base.mlp(x), base.mlp(y))


def test_one_query_attention_matches_torch_attention():
    """The actor's and critic's hand-written attention (broadcast sums, cheap for a few keys) equals torch's
    scaled-dot-product attention and nn.MultiheadAttention, masks included."""
    from conquer_rl.modules.critic import TeamValueNet
    from conquer_rl.modules.sag import attend_one_query

    g = torch.Generator().manual_seed(0)
    B, T, H, dh = 7, 4, 4, 16
    q, k, v = (torch.randn(B, *shape, generator=g) for shape in ((H, dh), (T, H, dh), (T, H, dh)))
    present = torch.rand(B, T, generator=g) > 0.4
    present[:, -1] = True  # the goal/object token is always present
    ref = torch.nn.functional.scaled_dot_product_attention(
        q.unsqueeze(2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=present[:, None, None, :])
    assert torch.allclose(attend_one_query(q, k, v, present, dh ** -0.5), ref.reshape(B, H * dh), atol=1e-6)

    net = TeamValueNet(10, 6)
    query, context = torch.randn(B, 64, generator=g), torch.randn(B, T, 64, generator=g)
    ref, _ = net.attn(query.unsqueeze(1), context, context, key_padding_mask=~present, need_weights=False)
    assert torch.allclose(net.attend(query, context, present), ref.squeeze(1), atol=1e-6)


def test_wrong_width_names_the_layout():
    a = actor_for(compact_obs(2))
    with pytest.raises(ValueError, match="does not fit the SAG layout"):
        a.mlp(torch.zeros(2, GO2.obs_dim(2) + 3))


def test_lora_fresh_adapter_equals_base_and_merge_is_exact():
    layer = LoRALinear(20, 7, rank=8, alpha=16, dropout=0.05).eval()
    x = torch.randn(5, 20)
    assert torch.equal(layer(x), layer.base(x))  # B = 0
    with torch.no_grad():
        layer.lora_B.normal_()
    assert not torch.allclose(layer(x), layer.base(x))
    assert torch.allclose(layer.merged()(x), layer(x), atol=1e-5)
    net = torch.nn.Sequential(copy.deepcopy(layer), torch.nn.ELU())
    assert torch.allclose(merge_lora(copy.deepcopy(net))(x), net(x), atol=1e-5)


def test_training_an_adapter_leaves_the_backbone_bit_identical():
    obs = compact_obs(2, B=64)
    a = actor_for(obs, mode="adapter")
    a.train()
    before = {k: v.clone() for k, v in a.mlp.backbone.state_dict().items() if "lora_" not in k}
    lora_before = {k: v.clone() for k, v in a.mlp.backbone.state_dict().items() if "lora_" in k}
    opt = torch.optim.Adam([p for p in a.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(5):
        loss = (a(obs, stochastic_output=True) ** 2).mean() + a.mlp(obs["policy"]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        a.update_normalization(obs)
    after = {k: v for k, v in a.mlp.backbone.state_dict().items() if "lora_" not in k}
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert any(not torch.equal(lora_before[k], v) for k, v in a.mlp.backbone.state_dict().items() if "lora_" in k)
    assert a.trainable_parameters() == 9336


def test_modes_select_the_trainable_parameters():
    obs = compact_obs(1)
    counts = {m: actor_for(obs, mode=m).trainable_parameters() for m in ("base", "adapter", "full", "head")}
    assert counts["head"] == 780 + 12
    assert counts["adapter"] == 9336
    assert counts["base"] == 109568 + 792
    assert counts["full"] == 118904


def test_skill_round_trip_gives_the_same_actions(tmp_path):
    obs = compact_obs(3)
    src = actor_for(obs).eval()
    save_backbone(tmp_path / "backbone.safetensors", src, _critic(obs))
    save_skill(tmp_path / "skill.safetensors", src, _critic(obs))
    torch.manual_seed(123)
    dst = SAGActor(obs, GROUPS, "actor", 12, mode="adapter", distribution_cfg=GAUSS).eval()
    assert not torch.allclose(dst(obs), src(obs))
    load_backbone(tmp_path / "backbone.safetensors", dst)
    fresh = dst(obs)  # fresh adapter on the base: LoRA B = 0, base head
    load_skill(tmp_path / "skill.safetensors", dst)
    assert torch.equal(dst(obs), src(obs))
    assert not torch.allclose(fresh, src(obs))
    assert torch.equal(dst.distribution.std_param, src.distribution.std_param)


def test_a_skill_of_another_backbone_or_embodiment_is_refused(tmp_path):
    obs = compact_obs(1)
    a = actor_for(obs)
    save_skill(tmp_path / "skill.safetensors", a)
    b = actor_for(obs)
    with torch.no_grad():
        b.mlp.backbone.proj_goal.base.bias.add_(1.0)
    assert backbone_hash(a) != backbone_hash(b)
    with pytest.raises(ArtifactError, match="belongs to backbone"):
        load_skill(tmp_path / "skill.safetensors", b)
    p_obs = compact_obs(1, emb=POINT)
    p = actor_for(p_obs, emb="point", action_dim=3)
    with pytest.raises(ArtifactError, match="embodiment"):
        load_skill(tmp_path / "skill.safetensors", p)


def test_a_flipped_byte_is_detected(tmp_path):
    obs = compact_obs(1)
    a = actor_for(obs)
    path = tmp_path / "skill.safetensors"
    save_skill(path, a)
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0x40  # inside the tensor data
    path.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match="checksum"):
        load_skill(path, a)
    path.write_bytes(b"not a safetensors file")
    with pytest.raises(ArtifactError, match="safetensors"):
        load_skill(path, a)


def _critic(obs):
    from conquer_rl.modules.critic import TeamCritic

    return TeamCritic(obs, GROUPS, "critic", 1)


class SyntheticVecEnv:
    """A VecEnv stand-in with the compact SAG/critic layout of an n-robot task and a learnable reward
    (reward = -|action - target(obs)|), so PPO wiring can be tested without a simulator."""

    def __init__(self, n, worlds=16):
        self.n = n
        self.num_envs = worlds * n
        self.num_actions = 12
        self.max_episode_length = 20
        self.device = "cpu"
        self.cfg = {"task": f"synthetic-{n}"}
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long)
        self.layout = {"ally_slots": -1, "robot_slots": -1}
        self._obs = compact_obs(n, B=self.num_envs)

    def get_observations(self):
        return self._obs

    def step(self, actions):
        target = torch.tanh(self._obs["policy"][:, :12])
        rew = -(actions - target).abs().mean(-1)
        self.episode_length_buf += 1
        done = self.episode_length_buf >= self.max_episode_length
        self.episode_length_buf[done] = 0
        self._obs = compact_obs(self.n, B=self.num_envs, seed=int(torch.randint(0, 10**6, ())))
        return self._obs, rew, done.long(), {"time_outs": done, "log": {"Metrics/success_rate": torch.tensor(0.0)}}


def test_mappo_adapter_mode_updates_only_phi_and_the_critic(tmp_path):
    env = SyntheticVecEnv(2)
    cfg = train_cfg("go2", env.layout, "adapter", MappoConfig(num_steps_per_env=8, save_interval=1))
    runner = ConquerRunner(env, cfg, log_dir=str(tmp_path), device="cpu")
    actor, critic = runner.actor, runner.critic
    theta = {k: v.clone() for k, v in actor.mlp.backbone.state_dict().items() if "lora_" not in k}
    phi = {k: v.clone() for k, v in actor.named_parameters() if v.requires_grad}
    value = {k: v.clone() for k, v in critic.state_dict().items()}
    runner.learn(2)
    assert all(torch.equal(theta[k], v) for k, v in actor.mlp.backbone.state_dict().items() if "lora_" not in k)
    assert any(not torch.equal(phi[k], v) for k, v in actor.named_parameters() if v.requires_grad)
    assert any(not torch.equal(value[k], v) for k, v in critic.state_dict().items())
    ckpt = tmp_path / "model_1.pt"
    assert ckpt.is_file()
    # the checkpoint loads with weights_only=True into the same layout ...
    runner2 = ConquerRunner(SyntheticVecEnv(2), cfg, log_dir=None, device="cpu")
    runner2.load(str(ckpt))
    assert torch.equal(runner2.actor.mlp.head.weight, actor.mlp.head.weight)
    # ... and refuses another embodiment's layout with a clear message
    other = ConquerRunner(SyntheticVecEnv(2), train_cfg("go2", env.layout, "adapter", MappoConfig(num_steps_per_env=8)),
                          log_dir=None, device="cpu")
    sd = torch.load(ckpt, weights_only=True)
    sd["actor_state_dict"]["mlp.head.weight"] = torch.zeros(3, 64)
    torch.save(sd, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="another model layout"):
        other.load(str(tmp_path / "bad.pt"))
    (tmp_path / "junk.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupted"):
        other.load(str(tmp_path / "junk.pt"))
