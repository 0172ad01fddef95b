"""MAPPO on rsl-rl-lib: the paper's PPO settings, the SAG actor / team critic plugged in through `class_name`, and a
runner that loads checkpoints with `weights_only=True` and refuses ones of another layout with a clear message.

With the agents-in-batch env views of `conquer_sim.rsl`, rsl-rl's PPO is parameter-shared MAPPO: per-robot ratios
and clipping, per-robot GAE from the agent-indexed V(s, i), advantages normalised over all robots.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from dataclasses import dataclass

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.storage import RolloutStorage
from tensordict import TensorDict

from .modules.critic import TeamCritic
from .modules.sag import LORA_TARGETS, TRAIN_MODES, SAGActor


@dataclass
class MappoConfig:
    """PPO settings: the paper's table where it speaks, Isaac Lab's Go2 rsl-rl defaults where it is silent."""

    num_steps_per_env: int = 48
    """Rollout length per iteration (paper)."""
    num_learning_epochs: int = 4
    """PPO epochs (paper)."""
    num_mini_batches: int = 4
    """Isaac Lab Go2 default."""
    learning_rate: float = 3e-4
    """Paper."""
    clip_param: float = 0.2
    """Paper."""
    value_loss_coef: float = 1.0
    """Paper."""
    entropy_coef: float = 1e-5
    """Paper."""
    gamma: float = 0.99
    lam: float = 0.95
    schedule: str = "adaptive"
    desired_kl: float = 0.01
    max_grad_norm: float = 1.0
    init_std: float = 1.0
    """Initial action std (Isaac Lab Go2 default); a fresh adapter copies the backbone's std instead."""
    save_interval: int = 50
    """Iterations between rsl-rl checkpoints."""
    cuda_graph: bool = True
    """Replay each PPO minibatch step as a CUDA graph (CUDA with one GPU only; see `GraphedMinibatchStep`)."""

    def replace(self, **kw) -> "MappoConfig":
        return dataclasses.replace(self, **kw)


SPEED_ONLY = ("cuda_graph",)
"""`MappoConfig` fields that change speed, not results: a resumed run may change them."""


def comparable_mappo(stored: dict | None) -> dict:
    """A stored `MappoConfig` dict as a resume compares it: fields added after it was written read as their
    defaults, `SPEED_ONLY` fields are left out."""
    c = {**dataclasses.asdict(MappoConfig()), **(stored or {})}
    for k in SPEED_ONLY:
        c.pop(k)
    return c


def train_cfg(embodiment: str, layout: dict, mode: str, cfg: MappoConfig = MappoConfig(),
              lora_targets=LORA_TARGETS, logger: str = "tensorboard") -> dict:
    """The rsl-rl `train_cfg` dict for an `OnPolicyRunner`."""
    if mode not in TRAIN_MODES:
        raise ValueError(f"mode {mode!r}: use one of {TRAIN_MODES}")
    return {
        "num_steps_per_env": cfg.num_steps_per_env, "save_interval": cfg.save_interval, "logger": logger,
        "check_for_nan": False,  # the env resets and counts NaN worlds itself (no host sync per step)
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "actor": {"class_name": SAGActor, "embodiment": embodiment, "ally_slots": layout["ally_slots"],
                  "mode": mode, "lora_targets": tuple(lora_targets),
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": cfg.init_std,
                                       "std_type": "scalar"}},
        "critic": {"class_name": TeamCritic, "embodiment": embodiment, "robot_slots": layout["robot_slots"]},
        "algorithm": {"class_name": ConquerPPO, "num_learning_epochs": cfg.num_learning_epochs,
                      "num_mini_batches": cfg.num_mini_batches, "clip_param": cfg.clip_param, "gamma": cfg.gamma,
                      "lam": cfg.lam, "value_loss_coef": cfg.value_loss_coef, "entropy_coef": cfg.entropy_coef,
                      "learning_rate": cfg.learning_rate, "max_grad_norm": cfg.max_grad_norm,
                      "schedule": cfg.schedule, "desired_kl": cfg.desired_kl, "cuda_graph": cfg.cuda_graph},
    }


class ConquerPPO(PPO):
    """rsl-rl's PPO update with one host read per update instead of four per minibatch (CUDA's sync debugger counts
    39 synchronisations per update against rsl-rl's 119 on an H100, the rest from storage indexing and normalisers),
    and on CUDA each minibatch step (forward, loss, backward, clipping, Adam) replayed as one CUDA graph.

    rsl-rl reads each minibatch's KL on the host to adapt the learning rate (`kl_mean > ...`) and each loss with
    `.item()`; on a GPU every such read drains the launch queue. Here the learning rate is a device tensor shared
    by a fused Adam (one kernel per step instead of a foreach chain), the adaptive rule is evaluated with
    `torch.where`, and the losses are summed on the device and read once. The math is rsl-rl's (same loss, clipping,
    KL rule and bounds; with several GPUs every rank applies the rule to the same all-reduced KL, so no broadcast is
    needed). RND, symmetry and recurrent models, which Conquer does not configure, run rsl-rl's own update.

    `cuda_graph` (algorithm config key; on CUDA with one GPU): a minibatch step of the SAG actor and team critic is
    ~600 small operations, launch-bound at training batch sizes (on 2 CPU cores the same update with 4 worlds, where
    compute is nil, takes 68 ms: 4 ms of dispatch per step). See `GraphedMinibatchStep`."""

    def __init__(self, *args, cuda_graph: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        self._lr = torch.tensor(float(self.learning_rate), device=self.device)
        self.cuda_graph = bool(cuda_graph) and torch.device(self.device).type == "cuda" and not self.is_multi_gpu
        self.optimizer = torch.optim.Adam(params, lr=self._lr, fused=True, capturable=self.cuda_graph)
        self._graphed: GraphedMinibatchStep | None = None

    def update(self) -> dict[str, float]:
        if self.rnd or self.symmetry or self.actor.is_recurrent or self.critic.is_recurrent:
            return super().update()
        sums = torch.zeros(3, device=self.device)  # value loss, surrogate loss, entropy
        if self.cuda_graph:
            self._graphed_update(sums)
        else:
            for batch in self.storage.mini_batch_generator(self.num_mini_batches, self.num_learning_epochs):
                self.optimizer.zero_grad()
                self._minibatch_step(batch, sums)
        obs = self.storage.observations.flatten(0, 1)
        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        if self._graphed is not None:
            self._graphed.pins.restore()  # normalisers reassign their std buffer; the graph reads the old one
        updates = self.num_learning_epochs * self.num_mini_batches
        *means, self.learning_rate = torch.cat([sums / updates, self._lr.reshape(1)]).tolist()  # the one sync
        self.storage.clear()
        return dict(zip(("value", "surrogate", "entropy"), means))

    def _minibatch_step(self, batch, sums: torch.Tensor) -> None:
        """PPO loss on one minibatch, backward, gradient clipping and the Adam step; adds the minibatch's value loss,
        surrogate loss and mean entropy to `sums`. Gradients must be zeroed (or None) before."""
        advantages = torch.squeeze(batch.advantages)
        if self.normalize_advantage_per_mini_batch:  # a new tensor: a graph's static input must not be rebound
            with torch.no_grad():
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        with torch.amp.autocast(device_type=torch.device(self.device).type, enabled=self.use_mixed_precision,
                                dtype=torch.bfloat16, cache_enabled=not self.cuda_graph):
            actor = self.actor
            if self.cuda_graph:  # the distribution without rsl-rl's discarded draw: torch.normal checks a tensor
                # std on the host (a sync, not capturable); same math, another random stream
                actor.distribution.update(actor.mlp(actor.get_latent(batch.observations, batch.masks,
                                                                     batch.hidden_states[0])))
            else:  # rsl-rl's call, its discarded sample included, so eager runs keep rsl-rl's random stream
                actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0],
                      stochastic_output=True)
            log_prob = self.actor.get_output_log_prob(batch.actions)
            values = self.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
            entropy = self.actor.output_entropy
            if self.desired_kl is not None and self.schedule == "adaptive":
                self._adapt_learning_rate(batch.old_distribution_params, self.actor.output_distribution_params)
            ratio = torch.exp(log_prob - torch.squeeze(batch.old_actions_log_prob))
            surrogate_loss = torch.max(-advantages * ratio, -advantages * torch.clamp(
                ratio, 1.0 - self.clip_param, 1.0 + self.clip_param)).mean()
            if self.use_clipped_value_loss:
                clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
                value_loss = torch.max((values - batch.returns).pow(2), (clipped - batch.returns).pow(2)).mean()
            else:
                value_loss = (batch.returns - values).pow(2).mean()
            loss = surrogate_loss + self.value_loss_coef * value_loss - self.entropy_coef * entropy.mean()
        loss.backward()
        if self.is_multi_gpu:
            self.reduce_parameters()
        torch.nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
        torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
        self.optimizer.step()
        sums += torch.stack([value_loss, surrogate_loss, entropy.mean()]).detach()

    def _graphed_update(self, sums: torch.Tensor) -> None:
        """rsl-rl's minibatch order (one permutation shared by all epochs), each minibatch gathered into the graph's
        static inputs and its step replayed. The graph is (re)captured when it does not exist yet, when the
        trainable set or a train/eval flag changed, or after a checkpoint load (new optimizer state)."""
        st, flat = self.storage, _flat_batch(self.storage)
        signature = (tuple(p.requires_grad for p in self.optimizer.param_groups[0]["params"]),
                     tuple(m.training for m in self.actor.modules()), tuple(m.training for m in self.critic.modules()))
        if self._graphed is None or self._graphed.signature != signature:
            rows = st.num_envs * st.num_transitions_per_env // self.num_mini_batches
            self._graphed = GraphedMinibatchStep(self, flat, rows, signature)
        graphed, mb = self._graphed, self._graphed.rows
        indices = torch.randperm(self.num_mini_batches * mb, device=self.device)
        graphed.sums.zero_()
        for _ in range(self.num_learning_epochs):
            for i in range(self.num_mini_batches):
                graphed.gather(flat, indices[i * mb:(i + 1) * mb])
                graphed.step()
        sums += graphed.sums

    @torch.no_grad()
    def _adapt_learning_rate(self, old_params, new_params) -> None:
        """rsl-rl's adaptive schedule on the device: lr / 1.5 (>= 1e-5) if KL > 2 kl*, lr * 1.5 (<= 1e-2) if
        0 < KL < kl* / 2."""
        kl = self.actor.get_kl_divergence(old_params, new_params).mean()
        if self.is_multi_gpu:
            torch.distributed.all_reduce(kl, op=torch.distributed.ReduceOp.SUM)
            kl /= self.gpu_world_size
        lr = self._lr
        lr.copy_(torch.where(kl > self.desired_kl * 2.0, torch.clamp(lr / 1.5, min=1e-5),
                             torch.where((kl < self.desired_kl / 2.0) & (kl > 0.0), torch.clamp(lr * 1.5, max=1e-2),
                                         lr)))

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """rsl-rl's load, then the loaded optimizer groups are pointed back at the device learning rate and the
        fused kernel (a checkpoint stores a float lr and, from rsl-rl's own PPO, non-fused Adam settings)."""
        loaded = super().load(loaded_dict, load_cfg, strict)
        self._graphed = None  # the loaded optimizer state lives in new tensors: capture again
        self._lr.fill_(float(self.optimizer.param_groups[0]["lr"]))
        for group in self.optimizer.param_groups:
            group.update(lr=self._lr, fused=True, foreach=None, capturable=self.cuda_graph)
        for state in self.optimizer.state.values():
            if "step" in state:
                state["step"] = state["step"].to(self._lr.device, torch.float32)
        self.learning_rate = float(self._lr)
        return loaded


_ROW_FIELDS = ("actions", "values", "advantages", "returns", "old_actions_log_prob")
"""The single-tensor fields of a minibatch (besides observations and the old distribution parameters)."""


def _flat_batch(st: RolloutStorage) -> RolloutStorage.Batch:
    """The whole rollout as one batch, (steps, envs) flattened to rows: what rsl-rl's minibatch generator indexes."""
    return RolloutStorage.Batch(
        observations=st.observations.flatten(0, 1), actions=st.actions.flatten(0, 1), values=st.values.flatten(0, 1),
        advantages=st.advantages.flatten(0, 1), returns=st.returns.flatten(0, 1),
        old_actions_log_prob=st.actions_log_prob.flatten(0, 1),
        old_distribution_params=tuple(q.flatten(0, 1) for q in st.distribution_params))


class BufferPins:
    """Keeps every buffer of `modules` at the address it has now. rsl-rl's `EmpiricalNormalization.update`
    reassigns its `_std` buffer (`self._std = torch.sqrt(self._var)`); a CUDA graph captured before would go on
    reading the old tensor. `restore()` copies a reassigned buffer's value into the pinned tensor and puts that back."""

    def __init__(self, modules):
        self.pinned = [(m, name, t) for module in modules for m in module.modules()
                       for name, t in m._buffers.items() if t is not None]

    def restore(self) -> None:
        for m, name, t in self.pinned:
            now = m._buffers[name]
            if now is not t:
                t.copy_(now)
                m._buffers[name] = t


class GraphedMinibatchStep:
    """One minibatch step of a `ConquerPPO` (`_minibatch_step`: loss, backward, clipping, Adam on the device
    learning rate, loss sums) captured as a CUDA graph over static input buffers of `rows` samples.

    The first `WARMUP` steps run eagerly on a side stream (real steps: they create Adam's state and settle cuBLAS
    workspaces and compiled kernels), the next is captured and then replayed, as is every later one, so each call is
    one real optimizer step with the eager step's math. Gradients live in the graph's memory pool and are overwritten
    by each replay. If capture fails (an operation that syncs with the host, a compiler that cannot be captured) the
    algorithm warns once and stays eager."""

    WARMUP = 3

    def __init__(self, alg: "ConquerPPO", flat: RolloutStorage.Batch, rows: int, signature):
        self.alg, self.rows, self.signature = alg, rows, signature

        def rows_like(t: torch.Tensor) -> torch.Tensor:
            return torch.zeros((rows, *t.shape[1:]), dtype=t.dtype, device=t.device)

        obs = TensorDict({k: rows_like(v) for k, v in flat.observations.items()}, batch_size=[rows], device=alg.device)
        self.batch = RolloutStorage.Batch(
            observations=obs, old_distribution_params=tuple(rows_like(q) for q in flat.old_distribution_params),
            **{f: rows_like(getattr(flat, f)) for f in _ROW_FIELDS})
        self.sums = torch.zeros(3, device=alg.device)
        self.pins = BufferPins([alg.actor, alg.critic])
        self.graph: torch.cuda.CUDAGraph | None = None
        self.calls, self.failed = 0, False
        self._side = torch.cuda.Stream(device=alg.device)

    def gather(self, flat: RolloutStorage.Batch, idx: torch.Tensor) -> None:
        """Copy the rollout rows `idx` (of `_flat_batch`) into the static inputs (one index_select per tensor)."""
        b = self.batch
        for k, dst in b.observations.items():
            torch.index_select(flat.observations[k], 0, idx, out=dst)
        for name in _ROW_FIELDS:
            torch.index_select(getattr(flat, name), 0, idx, out=getattr(b, name))
        for src, dst in zip(flat.old_distribution_params, b.old_distribution_params):
            torch.index_select(src, 0, idx, out=dst)

    def step(self) -> None:
        alg = self.alg
        if self.graph is not None:
            self.graph.replay()
            return
        self.calls += 1
        if self.failed:
            alg.optimizer.zero_grad()
            alg._minibatch_step(self.batch, self.sums)
            return
        if self.calls <= self.WARMUP:
            self._side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(self._side):
                alg.optimizer.zero_grad(set_to_none=True)
                alg._minibatch_step(self.batch, self.sums)
            torch.cuda.current_stream().wait_stream(self._side)
            return
        alg.optimizer.zero_grad(set_to_none=True)  # backward then allocates the gradients in the graph's pool
        graph = torch.cuda.CUDAGraph()
        try:
            with torch.cuda.graph(graph):
                alg._minibatch_step(self.batch, self.sums)
        except Exception as err:  # noqa: BLE001 - capture refuses host syncs and some compiled kernels
            torch.cuda.synchronize()
            warnings.warn(f"CUDA graph capture of the PPO minibatch step failed ({type(err).__name__}: "
                          f"{str(err)[:200]}); updating eagerly")
            self.failed, alg.cuda_graph = True, False  # this update ends eagerly, later ones take the eager loop
            alg.optimizer.zero_grad(set_to_none=True)
            alg._minibatch_step(self.batch, self.sums)
            return
        self.graph = graph
        graph.replay()  # capture records without running: this replay is the step


class ConquerRunner(OnPolicyRunner):
    """`OnPolicyRunner` whose checkpoints load with `weights_only=True` and whose layout errors say what differs.
    rsl-rl's per-run git diff of its own install is skipped (`git status` over a site-packages checkout can take
    seconds per run); the run's config.json records what ran."""

    def __init__(self, env, train_cfg: dict, log_dir: str | None = None, device: str = "cpu"):
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        self.logger.git_status_repos = []
        self._ended = torch.zeros(3, device=self.device)  # reward sum, length sum, count of finished episodes
        self._rsl_process_env_step = self.logger.process_env_step
        self.logger.process_env_step = self._process_env_step
        self._log = self.logger.log
        self.logger.log = self._log_iteration

    def _process_env_step(self, rewards, dones, extras, intrinsic_rewards=None) -> None:
        """rsl-rl's `Logger.process_env_step` without its two host syncs per step (`nonzero`, `.cpu()`): finished
        episodes' returns and lengths are summed on the device and enter the logger's buffers once per iteration,
        as one mean per iteration (the printed "Mean reward" is then a mean over the last 100 iterations' means).
        With RND intrinsic rewards (not configured by Conquer) rsl-rl's own bookkeeping runs, syncs included."""
        lg = self.logger
        if lg.writer is None:
            return
        if intrinsic_rewards is not None:
            return self._rsl_process_env_step(rewards, dones, extras, intrinsic_rewards)
        if "log" in extras:
            lg.ep_extras.append(extras["log"])
        lg.cur_reward_sum += rewards
        lg.cur_episode_length += 1
        d = (dones > 0).float()
        self._ended += torch.stack([lg.cur_reward_sum @ d, lg.cur_episode_length @ d, d.sum()])
        keep = 1.0 - d
        lg.cur_reward_sum.mul_(keep)
        lg.cur_episode_length.mul_(keep)

    def _log_iteration(self, *args, **kwargs):
        """Once per iteration (one sync): NaN actions raise, finished-episode means enter the logger's buffers."""
        for part in getattr(self.env, "parts", [self.env]):
            push_env = getattr(part, "env", None)  # the PushEnv under an RslPushEnv view
            if push_env is not None:
                push_env.raise_on_bad_actions()
        total, length, count = self._ended.tolist()
        if count > 0:
            self.logger.rewbuffer.append(total / count)
            self.logger.lenbuffer.append(length / count)
        self._ended.zero_()
        return self._log(*args, **kwargs)

    def _configure_multi_gpu(self) -> None:
        """rsl-rl's torchrun setup (NCCL, one GPU per process); on CPU the same data-parallel path over gloo, so
        the gradient all-reduce can be tested without GPUs."""
        world = int(os.getenv("WORLD_SIZE", "1"))
        if world == 1 or str(self.device).startswith("cuda"):
            return super()._configure_multi_gpu()
        self.gpu_world_size, self.is_distributed = world, True
        self.gpu_local_rank = int(os.getenv("LOCAL_RANK", "0"))
        self.gpu_global_rank = int(os.getenv("RANK", "0"))
        self.cfg["multi_gpu"] = {"global_rank": self.gpu_global_rank, "local_rank": self.gpu_local_rank,
                                 "world_size": world}
        if not torch.distributed.is_initialized():
            torch.distributed.init_process_group(backend="gloo", rank=self.gpu_global_rank, world_size=world)

    @property
    def actor(self) -> SAGActor:
        return self.alg.get_policy()

    @property
    def critic(self) -> TeamCritic:
        return self.alg._raw_critic

    def load(self, path: str, load_cfg: dict | None = None, strict: bool = True, map_location: str | None = None):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        try:
            loaded = torch.load(path, weights_only=True, map_location=map_location or self.device)
        except Exception as e:  # noqa: BLE001 - torch raises several types for a corrupted archive
            raise ValueError(f"checkpoint {path} is corrupted or not an rsl-rl checkpoint ({type(e).__name__}: "
                             f"{str(e)[:200]})") from None
        for key, model in (("actor_state_dict", self.alg._raw_actor), ("critic_state_dict", self.alg._raw_critic)):
            own = model.state_dict()
            theirs = loaded.get(key, {})
            diff = [k for k in own if k not in theirs or theirs[k].shape != own[k].shape]
            if diff:
                k = diff[0]
                got = tuple(theirs[k].shape) if k in theirs else "missing"
                raise ValueError(f"checkpoint {path} has another model layout ({key}: {k} is {got}, this model needs "
                                 f"{tuple(own[k].shape)}); it was made for another task, team size or embodiment")
        if self.alg.load(loaded, load_cfg, strict):
            self.current_learning_iteration = loaded["iter"]
        return loaded.get("infos")
