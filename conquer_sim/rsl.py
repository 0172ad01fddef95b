"""rsl-rl `VecEnv` views of `PushEnv`s: the robots are the batch rows, so rsl-rl's PPO is parameter-shared MAPPO
(per-robot ratios, clipping and GAE from the agent-indexed value).

Row r = e * n + i is robot i of world e. Observation groups:
- `policy`: each robot's flat SAG vector, compact [self, n-1 allies, goal] or, with `team_slots=K`, padded
  [self, K-1 ally slots, goal, ally mask K-1];
- `critic`: the world's team state with robot i's one-hot, compact [robots n, object, one-hot n] or padded
  [robots K, object, one-hot K, robot mask K] (agent-indexed V(s, i)).
Team rewards are already per robot; dones and time-outs repeat per robot. `MultiTaskVecEnv` stacks several tasks
(any team sizes, padded to the largest) into one batch for base training of the shared backbone.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from rsl_rl.env import VecEnv

from .embodiment import TEAM_OBJECT_DIM, team_robot_dim
from .env import PushEnv


class RslPushEnv(VecEnv):
    def __init__(self, env: PushEnv, team_slots: int | None = None):
        n = env.num_robots
        if team_slots is not None and team_slots < n:
            raise ValueError(f"team_slots={team_slots} is smaller than the task's {n} robots")
        self.env = env
        self.team_slots = team_slots
        self.num_envs = env.num_envs * n
        self.num_actions = env.action_dim
        self.max_episode_length = env.max_episode_steps
        self.device = env.device
        self.cfg = {"task": env.spec.task_id, "num_worlds": env.num_envs, "num_robots": n}
        slots = team_slots or n
        E = env.num_envs
        self._one_hot = torch.eye(slots, device=env.device)[:n].repeat(E, 1)
        present = torch.zeros(slots, device=env.device)
        present[:n] = 1.0
        self._robot_mask = present.expand(E * n, slots)
        eye_allies = torch.zeros(n, slots - 1, device=env.device)  # robot i's allies occupy the first n-1 slots
        eye_allies[:, : n - 1] = 1.0
        self._ally_mask = eye_allies.repeat(E, 1)
        self._obs = env.reset()

    @property
    def layout(self) -> dict:
        """The actor/critic layout keys matching these observations."""
        if self.team_slots is None:
            return {"ally_slots": -1, "robot_slots": -1}
        return {"ally_slots": self.team_slots - 1, "robot_slots": self.team_slots}

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return self.env.episode_step.repeat_interleave(self.env.num_robots)

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor):
        self.env.episode_step.copy_(value.view(self.env.num_envs, self.env.num_robots)[:, 0])

    def _to_tensordict(self, obs: dict) -> TensorDict:
        E, n, slots = self.env.num_envs, self.env.num_robots, self.team_slots
        team = obs["team"]
        if slots is None:
            policy = obs["policy"].reshape(E * n, -1)
            critic = torch.cat([team.repeat_interleave(n, dim=0), self._one_hot], dim=-1)
        else:
            A = self.env.embodiment.ally_dim
            allies = obs["ally"].reshape(E * n, n - 1, A)
            pad = allies.new_zeros(E * n, slots - n, A)
            policy = torch.cat([obs["self"].reshape(E * n, -1), allies.reshape(E * n, -1), pad.reshape(E * n, -1),
                                obs["goal"].reshape(E * n, -1), self._ally_mask], dim=-1)
            R = team_robot_dim(self.env.embodiment)
            robots, objects = team[:, : n * R], team[:, n * R:]
            team_padded = torch.cat([robots, team.new_zeros(E, (slots - n) * R), objects], dim=-1)
            critic = torch.cat([team_padded.repeat_interleave(n, dim=0), self._one_hot, self._robot_mask], dim=-1)
        assert critic.shape[-1] == (slots or n) * (team_robot_dim(self.env.embodiment) + 1) + TEAM_OBJECT_DIM + (
            slots or 0)
        return TensorDict({"policy": policy, "critic": critic}, batch_size=[E * n], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._to_tensordict(self._obs)

    def step(self, actions: torch.Tensor):
        E, n = self.env.num_envs, self.env.num_robots
        obs, rew, terminated, truncated, info = self.env.step(actions.view(E, n, -1))
        self._obs = obs
        dones = (terminated | truncated).repeat_interleave(n)
        extras = {"time_outs": truncated.repeat_interleave(n), "log": info["log"]}
        return self._to_tensordict(obs), rew.reshape(-1), dones.long(), extras


class MultiTaskVecEnv(VecEnv):
    """Several `PushEnv`s (one embodiment, any team sizes) as one padded batch: rows are task 0's robots, then
    task 1's, ... Logs are prefixed by the task id; `Metrics/success_rate` is the mean over tasks."""

    def __init__(self, envs: list[PushEnv]):
        if len({e.embodiment.name for e in envs}) != 1:
            raise ValueError("MultiTaskVecEnv needs one embodiment for all tasks")
        slots = max(e.num_robots for e in envs)
        self.parts = [RslPushEnv(e, team_slots=slots) for e in envs]
        self.team_slots = slots
        self.rows = [p.num_envs for p in self.parts]
        self.num_envs = sum(self.rows)
        self.num_actions = envs[0].action_dim
        self.max_episode_length = max(e.max_episode_steps for e in envs)
        self.device = envs[0].device
        self.cfg = {"tasks": [e.spec.task_id for e in envs], "rows": self.rows}

    @property
    def layout(self) -> dict:
        return self.parts[0].layout

    @property
    def episode_length_buf(self) -> torch.Tensor:
        return torch.cat([p.episode_length_buf for p in self.parts])

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor):
        for p, v in zip(self.parts, value.split(self.rows)):
            p.episode_length_buf = v

    def get_observations(self) -> TensorDict:
        return torch.cat([p.get_observations() for p in self.parts], dim=0)

    def step(self, actions: torch.Tensor):
        out = [p.step(a) for p, a in zip(self.parts, actions.split(self.rows))]
        log = {}
        for p, (_, _, _, ex) in zip(self.parts, out):
            for k, v in ex["log"].items():
                log[f"{k}/{p.env.spec.task_id}"] = v
        log["Metrics/success_rate"] = torch.stack([ex["log"]["Metrics/success_rate"] for *_, ex in out]).mean()
        extras = {"time_outs": torch.cat([ex["time_outs"] for *_, ex in out]), "log": log}
        return (torch.cat([o[0] for o in out], dim=0), torch.cat([o[1] for o in out]),
                torch.cat([o[2] for o in out]), extras)
